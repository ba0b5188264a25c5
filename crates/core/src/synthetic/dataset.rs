//! Writes a rendered synthetic capture to disk in the layout of an sfm workspace (see `shared/product.md`):
//! `images/NAME.png`, `depth/NAME.npy` (+ `depth/NAME.png` preview), `sparse/` (COLMAP text model with the
//! true camera and poses) and `surface.npy` (points sampled on the true surface, N x 3, for scoring clouds).

use std::path::Path;

use rayon::prelude::*;

use super::presets::SyntheticScene;
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::image::save_png;
use crate::io::{colmap, depth_png, npy};
use crate::reconstruction::{Reconstruction, View};

/// Number of true-surface samples written to `surface.npy`.
pub const SURFACE_SAMPLES: usize = 100_000;

/// The ground-truth model of a synthetic scene: one camera (id 1), views 1..=n named `NAME.png`, no points.
pub fn ground_truth_model(scene: &SyntheticScene) -> Reconstruction {
    let mut r = Reconstruction::default();
    r.cameras.insert(1, Camera::Pinhole(scene.camera));
    for (i, (pose, name)) in scene.cam_from_world.iter().zip(&scene.names).enumerate() {
        r.views.insert(
            i as u32 + 1,
            View {
                name: format!("{name}.png"),
                camera_id: 1,
                cam_from_world: Some(*pose),
                observations: Vec::new(),
            },
        );
    }
    r
}

/// Renders every view of `scene` and writes the data set into `dir` (created if needed). Views are rendered
/// and written in parallel, one at a time per thread, so memory stays bounded.
///
/// # Errors
/// Rendering errors, or [`Error::Io`] naming the file that could not be written.
pub fn write_dataset(scene: &SyntheticScene, dir: &Path) -> Result<()> {
    for sub in ["images", "depth", "sparse"] {
        let p = dir.join(sub);
        std::fs::create_dir_all(&p).map_err(|e| Error::io(&p, e))?;
    }
    (0..scene.cam_from_world.len())
        .into_par_iter()
        .try_for_each(|i| -> Result<()> {
            let view = scene.render(i)?;
            let name = &scene.names[i];
            save_png(
                &view.image.to_rgb8(),
                &dir.join("images").join(format!("{name}.png")),
            )?;
            let d = &view.depth;
            npy::write_npy_f32(
                &dir.join("depth").join(format!("{name}.npy")),
                d.height as usize,
                d.width as usize,
                &d.depth,
            )?;
            depth_png::write_depth_preview(d, &dir.join("depth").join(format!("{name}.png")))
        })?;
    colmap::write_text_model(&ground_truth_model(scene), &dir.join("sparse"))?;
    let surface: Vec<f32> = scene
        .scene
        .sample_surface(SURFACE_SAMPLES, scene.options.seed)
        .into_iter()
        .flat_map(|(p, _)| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    npy::write_npy_f32(&dir.join("surface.npy"), surface.len() / 3, 3, &surface)
}
