//! One interface over the feature backends. Our SIFT is the default and always built; OpenCV's SIFT (for
//! comparison, and for users who already have OpenCV) is behind the `opencv` cargo feature, kornia-imgproc's
//! pure-Rust port of it behind `kornia`.

use sfm_core::{Features, ImageF32};

use crate::error::{Error, Result};
use crate::sift::{sift, SiftOptions};

/// Which detector/descriptor implementation to use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backend {
    /// sfm's own SIFT ([`crate::sift`]).
    #[default]
    Sift,
    /// OpenCV's SIFT (cargo feature `opencv`).
    OpenCv,
    /// kornia-imgproc's SIFT (cargo feature `kornia`).
    Kornia,
}

impl Backend {
    /// The backend's name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Sift => "sift",
            Backend::OpenCv => "opencv",
            Backend::Kornia => "kornia",
        }
    }
}

/// Feature extraction options.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FeatureOptions {
    /// The backend (default: our SIFT).
    pub backend: Backend,
    /// SIFT settings, shared by all backends where they apply.
    pub sift: SiftOptions,
}

/// Detects keypoints and computes descriptors on one image (grey or RGB in [0, 1]); keypoints are in the
/// image's pixel coordinates (centres at +0.5).
///
/// # Errors
/// [`Error::InvalidImage`] for an empty image or non-finite pixel values; [`Error::BackendUnavailable`] for a
/// backend this build lacks; [`Error::Backend`] when a backend library fails.
pub fn detect_and_describe(image: &ImageF32, options: &FeatureOptions) -> Result<Features> {
    if image.width == 0 || image.height == 0 || image.data.is_empty() {
        return Err(Error::InvalidImage(format!(
            "empty image {}x{}",
            image.width, image.height
        )));
    }
    if image.data.iter().any(|v| !v.is_finite()) {
        return Err(Error::InvalidImage("non-finite pixel values".into()));
    }
    match options.backend {
        Backend::Sift => Ok(sift(image, &options.sift)),
        #[cfg(feature = "opencv")]
        Backend::OpenCv => crate::opencv_backend::opencv_sift(image, &options.sift),
        #[cfg(not(feature = "opencv"))]
        Backend::OpenCv => Err(Error::BackendUnavailable("opencv")),
        #[cfg(feature = "kornia")]
        Backend::Kornia => crate::kornia_backend::kornia_sift(image, &options.sift),
        #[cfg(not(feature = "kornia"))]
        Backend::Kornia => Err(Error::BackendUnavailable("kornia")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_empty_and_nan_images() {
        let o = FeatureOptions::default();
        assert!(detect_and_describe(&ImageF32::filled(0, 0, 1, 0.0), &o).is_err());
        let mut img = ImageF32::filled(64, 64, 1, 0.5);
        img.data[5] = f32::NAN;
        assert!(detect_and_describe(&img, &o)
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
    }
}
