//! Identifiers shared by all crates. COLMAP numbers cameras, images and points from 1; so do we in files.

/// Identifies a camera (intrinsics shared by one or more views).
pub type CameraId = u32;
/// Identifies a view (one image with its pose).
pub type ViewId = u32;
/// Identifies a 3D point of a reconstruction.
pub type PointId = u64;
