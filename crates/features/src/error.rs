//! The error type of sfm-features.

/// Errors of feature extraction.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An image the detector cannot work on.
    #[error("cannot detect features: {0}")]
    InvalidImage(String),
    /// A backend library reported an error.
    #[error("{0}")]
    Backend(String),
    /// A backend that this build does not include.
    #[error("feature backend {0} is not built in (enable the cargo feature of the same name)")]
    BackendUnavailable(&'static str),
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
