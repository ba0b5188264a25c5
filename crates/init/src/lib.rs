//! sfm-init: the initializer of the refinement stage — robust estimation (RANSAC), two-view geometry
//! (normalized 8-point fundamental and essential matrices, the five-point essential matrix, relative pose
//! with the cheirality test) and triangulation. Registration, bundle adjustment (with position priors)
//! and the incremental mapper build on these.
#![deny(missing_docs)]

pub mod bundle_adjustment;
mod dlt;
pub mod error;
pub mod essential;
pub mod five_point;
pub mod focal;
pub mod global_mapper;
pub mod global_positioning;
pub mod homography;
pub mod homography_pose;
mod lm;
pub mod mapper;
pub mod model_adjustment;
pub mod pnp;
pub mod position_prior;
pub mod ransac;
pub mod relative_pose;
pub mod rotation_averaging;
pub mod tracks;
pub mod translation_averaging;
pub mod triangulation;
pub mod verify;
mod view_system;

pub use bundle_adjustment::{
    bundle_adjust, BaObservation, BundleConfig, BundleOptions, BundleProblem, BundleReport,
    IntrinsicsRefinement,
};
pub use error::{Error, Result};
pub use essential::{
    estimate_essential_matrix, estimate_fundamental_matrix, ransac_essential, sampson_error_sq,
    EssentialEstimator, EssentialSolver, FivePointEstimator, FundamentalEstimator,
};
pub use focal::{estimate_focal_length, FocalEstimate, FocalEstimateOptions, PairFundamental};
pub use global_mapper::{reconstruct_global, MapperKind};
pub use homography::{estimate_homography, HomographyEstimator, HomographyModel};
pub use homography_pose::{decompose_homography, poses_from_homography, PlanePose};
pub use mapper::{
    reconstruct_sparse, triangulate_known_poses, MapperInput, MapperOptions, MapperView,
    SparseReport,
};
pub use model_adjustment::adjust_with_position_priors;
pub use pnp::{p3p, refine_pose, AbsolutePoseEstimator};
pub use position_prior::PositionPrior;
pub use ransac::{ransac, Estimator, RansacOptions, RansacReport};
pub use relative_pose::{decompose_essential_matrix, estimate_relative_pose, pose_from_essential};
pub use tracks::build_tracks;
pub use triangulation::{triangulate_dlt, triangulate_midpoint, triangulation_angle_deg};
pub use verify::{verify_pair, TwoViewGeometry, TwoViewModel, VerifyOptions};
