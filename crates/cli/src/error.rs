//! The error type of the `sfm` library: stage errors from the crates below, and bad input at the top.

use std::path::PathBuf;

/// Errors of the `sfm` library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// From sfm-core (I/O, formats, invalid values).
    #[error(transparent)]
    Core(#[from] sfm_core::Error),
    /// An output path that cannot be written.
    #[error("cannot write {path}: {reason}")]
    Output {
        /// The path.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

impl Error {
    /// Process exit code (see product.md): 2 bad arguments or input, 3 a stage could not succeed,
    /// 1 anything else.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Core(
                sfm_core::Error::Invalid { .. }
                | sfm_core::Error::Format { .. }
                | sfm_core::Error::Image { .. },
            ) => 2,
            Error::Output { .. } => 2,
            Error::Core(_) => 1,
        }
    }
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
