//! sfm-features: SIFT keypoints and descriptors in pure Rust, putative descriptor matching, and the choice of
//! which image pairs to match. Geometric verification lives in sfm-init.
#![deny(missing_docs)]

pub mod matcher;
pub mod pairs;
pub mod scale_space;
pub mod sift;

pub use matcher::{match_descriptors, match_guided, MatchOptions};
pub use pairs::{automatic_pairs, exhaustive_pairs, sequential_pairs, AutomaticPairsOptions};
pub use sift::{sift, SiftOptions, DESCRIPTOR_DIM};
