//! The error type of sfm-fusion.

use std::path::PathBuf;

/// Errors of fusion, meshing and their file formats.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Nothing to fuse (no views, or no valid depth anywhere).
    #[error("nothing to fuse: {0}")]
    Empty(String),
    /// Inputs that do not fit together (sizes, counts).
    #[error("invalid fusion input: {0}")]
    Invalid(String),
    /// Errors from sfm-core (file writes).
    #[error(transparent)]
    Core(#[from] sfm_core::Error),
    /// A point-cloud file that cannot be read.
    #[error("{path}: {reason}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
