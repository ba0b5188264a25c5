//! sfm-fusion: depth maps to a consistency-filtered, coloured point cloud with normals (PLY), outlier
//! filtering and down-sampling, and the accuracy/completeness metric used to score clouds.
#![deny(missing_docs)]

pub mod decimate;
pub mod error;
pub mod filter;
pub mod fusion;
pub mod gltf;
pub mod grid;
pub mod mesh;
pub mod metrics;
pub mod ply;
pub mod point_cloud;
pub mod tsdf;

pub use decimate::decimate_by_clustering;
pub use error::{Error, Result};
pub use filter::{remove_statistical_outliers, voxel_downsample};
pub use fusion::{fuse_depth_maps, FusionOptions, FusionView};
pub use gltf::{write_gltf_mesh, write_gltf_points};
pub use mesh::TriangleMesh;
pub use metrics::{score_cloud, CloudScore};
pub use ply::{read_ply, write_ply, PlyFormat};
pub use point_cloud::PointCloud;
pub use tsdf::{mesh_depth_maps, TsdfOptions, TsdfVolume};
