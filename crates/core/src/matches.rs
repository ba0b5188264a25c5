//! Matches between the keypoints of two views.

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use crate::ids::ViewId;

/// A correspondence: keypoint `idx1` of the first view and `idx2` of the second.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Match {
    /// Keypoint index in the first view.
    pub idx1: u32,
    /// Keypoint index in the second view.
    pub idx2: u32,
}

/// All matches of one view pair (`view1 < view2` by convention).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PairMatches {
    /// First view.
    pub view1: ViewId,
    /// Second view.
    pub view2: ViewId,
    /// The correspondences.
    pub matches: Vec<Match>,
}

/// The verified matches of a pair and the fundamental matrix they were verified with (pixels,
/// `x2ᵀ F x1 = 0`; `None` when no epipolar model explains the pair, e.g. a planar one), as COLMAP keeps
/// both in its `two_view_geometries` table. Guided matching re-matches along that F later without
/// verifying the pair again.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VerifiedPair {
    /// The inlier matches.
    pub matches: PairMatches,
    /// The fundamental matrix.
    pub fundamental: Option<Matrix3<f64>>,
}
