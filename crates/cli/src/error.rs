//! The error type of the `sfm` library: stage errors from the crates below, and bad input at the top.

use std::path::PathBuf;

/// Errors of the `sfm` library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// From sfm-core (I/O, formats, invalid values).
    #[error(transparent)]
    Core(#[from] sfm_core::Error),
    /// From sfm-fusion.
    #[error(transparent)]
    Fusion(#[from] sfm_fusion::Error),
    /// From sfm-deepsfm.
    #[error(transparent)]
    DeepSfm(#[from] sfm_deepsfm::Error),
    /// Bad input: a photo folder, image, intrinsics, poses or weights file that cannot be used.
    #[error("{path}: {reason}")]
    Input {
        /// The offending file or folder.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A stage that could not succeed on this input (e.g. no two images overlap).
    #[error("stage {stage} failed: {reason}")]
    Stage {
        /// The stage.
        stage: &'static str,
        /// Why.
        reason: String,
    },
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
            Error::Output { .. } | Error::Input { .. } => 2,
            Error::Stage { .. } => 3,
            Error::Core(_) | Error::Fusion(_) => 1,
            Error::DeepSfm(e) => e.exit_code(),
        }
    }
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
