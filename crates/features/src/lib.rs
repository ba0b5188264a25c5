//! sfm-features: SIFT keypoints and descriptors in pure Rust, putative descriptor matching, and the choice of
//! which image pairs to match. Geometric verification lives in sfm-init.
#![deny(missing_docs)]

pub mod scale_space;
pub mod sift;

pub use sift::{sift, SiftOptions, DESCRIPTOR_DIM};
