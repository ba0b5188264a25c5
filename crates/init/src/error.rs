//! The error type of sfm-init: bad input. Geometric failure (no model, too few inliers) is a value.

/// Errors of sfm-init.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Inputs that do not fit together (lengths, ids, cameras).
    #[error("invalid input: {0}")]
    Invalid(String),
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
