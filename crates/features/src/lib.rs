//! sfm-features: SIFT keypoints and descriptors in pure Rust, putative descriptor matching, and the choice of
//! which image pairs to match. Geometric verification lives in sfm-init.
//!
//! ```
//! use sfm_core::ImageF32;
//! use sfm_features::{detect_and_describe, match_descriptors, FeatureOptions, MatchOptions};
//!
//! let flat = ImageF32::filled(64, 64, 1, 0.5);
//! let features = detect_and_describe(&flat, &FeatureOptions::default())?;
//! assert!(features.keypoints.is_empty()); // nothing to detect on a flat image
//! let matches = match_descriptors(&features.descriptors, &features.descriptors, None, &MatchOptions::default());
//! assert!(matches.is_empty());
//! # Ok::<(), sfm_features::Error>(())
//! ```
#![deny(missing_docs)]

pub mod affine;
pub mod backend;
pub mod detect;
pub mod error;
#[cfg(feature = "kornia")]
pub mod kornia_backend;
pub mod matcher;
#[cfg(feature = "opencv")]
pub mod opencv_backend;
#[cfg(any(feature = "opencv", feature = "kornia"))]
mod opencv_conventions;
pub mod pairs;
pub mod scale_space;
pub mod sift;
#[cfg(test)]
mod test_support;

pub use affine::{append, same_points, simulate_tilt};
pub use backend::{Backend, FeatureOptions};
pub use detect::detect_and_describe;
pub use error::{Error, Result};
pub use matcher::{match_descriptors, match_guided, MatchOptions, SamePoints};
pub use pairs::{
    automatic_pairs, exhaustive_pairs, sequential_pairs, spatial_pairs, AutomaticPairsOptions,
    PairSelection,
};
pub use sift::{sift, SiftOptions, DESCRIPTOR_DIM};
