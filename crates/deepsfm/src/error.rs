//! The error type of sfm-deepsfm.

use std::path::PathBuf;

/// Errors of the refinement stage.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Inputs that do not fit together (a view without pose or image, sizes that disagree).
    #[error("invalid refinement input: {0}")]
    Invalid(String),
    /// A weights file that is missing, corrupt or of the wrong shape.
    #[error("{path}: {reason}")]
    Weights {
        /// The file.
        path: PathBuf,
        /// What is wrong (missing keys, mismatched shapes, unreadable).
        reason: String,
    },
    /// From sfm-core.
    #[error(transparent)]
    Core(#[from] sfm_core::Error),
}

impl Error {
    /// Process exit code per product.md: a bad weights file is bad input (2), anything else 1.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Weights { .. } => 2,
            Error::Core(_) | Error::Invalid(_) => 1,
        }
    }
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
