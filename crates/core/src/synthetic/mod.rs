//! The synthetic test bed: textured scenes, camera paths, an exact-depth renderer, named scene presets,
//! dataset writing, and a point-level generator for geometry tests without images.

pub mod camera_path;
pub mod dataset;
pub mod points;
pub mod presets;
pub mod render;
pub mod scene;
pub mod texture;
pub mod truth;

pub use dataset::write_dataset;
pub use presets::{SceneKind, SceneOptions, SyntheticScene};
pub use render::{render_view, RenderOptions, RenderedView};
pub use scene::{Light, Mesh, Scene, Vertex};
pub use texture::{Photo, Texture, TextureKind};
