//! sfm-core: the types every sfm crate shares — cameras, `Rigid3` poses, images, keypoints, matches,
//! depth maps and the reconstruction — their file formats (COLMAP text model, `.npy`, depth previews,
//! atomic writes), and, behind the `synthetic` feature, the synthetic multi-view renderer and the
//! point-level scene generator that test every stage against exact ground truth.
//!
//! ```
//! use sfm_core::{Camera, PinholeCamera, Rigid3};
//! use nalgebra::{UnitQuaternion, Vector3};
//!
//! let camera = Camera::Pinhole(PinholeCamera::centered(640, 480, 525.0));
//! let cam_from_world = Rigid3::new(UnitQuaternion::identity(), Vector3::new(0.0, 0.0, 2.0));
//! let pixel = camera.project(&cam_from_world.transform_vector_point(&Vector3::zeros())).unwrap();
//! assert_eq!((pixel.x, pixel.y), (320.0, 240.0));
//! ```
#![deny(missing_docs)]

pub mod alignment;
pub mod camera;
pub mod depth_map;
pub mod error;
pub mod geo;
pub mod hash;
pub mod ids;
pub mod image;
pub mod io;
pub mod keypoint;
pub mod mask;
pub mod matches;
pub mod reconstruction;
pub mod rigid3;
pub mod rng;
#[cfg(feature = "synthetic")]
pub mod synthetic;

pub use camera::{
    default_focal_length_px, Camera, LensCamera, LensModel, PinholeCamera, SimpleRadialCamera,
};
pub use depth_map::DepthMap;
pub use error::{Error, Result};
pub use ids::{CameraId, PointId, ViewId};
pub use image::{ImageF32, RgbImage8};
pub use keypoint::{Descriptors, Features, Keypoint};
pub use mask::Mask;
pub use matches::{Match, PairMatches, VerifiedPair};
pub use reconstruction::{Observation, Point3D, Reconstruction, TrackElement, View};
pub use rigid3::Rigid3;
