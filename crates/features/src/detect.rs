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
    /// Also describe the image squeezed horizontally by 1/t ([`crate::affine`]; default none). The
    /// keypoints of the simulated view follow the image's own; match with [`crate::affine::same_points`].
    pub horizontal_tilt: Option<f32>,
}

/// Detects keypoints and computes descriptors on one image (grey or RGB in [0, 1]); keypoints are in the
/// image's pixel coordinates (centres at +0.5).
///
/// # Errors
/// [`Error::InvalidImage`] for an empty image or non-finite pixel values; [`Error::BackendUnavailable`] for a
/// backend this build lacks; [`Error::Backend`] when a backend library fails.
pub fn detect_and_describe(image: &ImageF32, options: &FeatureOptions) -> Result<Features> {
    check(image)?;
    let mut features = describe(image, options)?;
    if let Some(t) = options.horizontal_tilt {
        crate::affine::append(&mut features, crate::affine::simulated(image, t, options)?);
    }
    Ok(features)
}

/// An error for an empty image or non-finite pixel values.
pub(crate) fn check(image: &ImageF32) -> Result<()> {
    if image.width == 0 || image.height == 0 || image.data.is_empty() {
        return Err(Error::InvalidImage(format!(
            "empty image {}x{}",
            image.width, image.height
        )));
    }
    if image.data.iter().any(|v| !v.is_finite()) {
        return Err(Error::InvalidImage("non-finite pixel values".into()));
    }
    Ok(())
}

/// The image's own features, without simulated views.
pub(crate) fn describe(image: &ImageF32, options: &FeatureOptions) -> Result<Features> {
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

/// Byte descriptors from OpenCV-scaled float SIFT descriptors (L2-normalised, x512, clipped): kept as
/// they are, or turned into RootSIFT quantised like ours.
#[cfg(any(feature = "opencv", feature = "kornia"))]
pub(crate) fn bytes_from_opencv_scale(values: &[f32], root_sift: bool) -> Vec<u8> {
    let mut data = Vec::with_capacity(values.len());
    for row in values.chunks_exact(crate::sift::DESCRIPTOR_DIM) {
        if root_sift {
            let l1: f32 = row.iter().sum::<f32>().max(f32::EPSILON);
            data.extend(
                row.iter()
                    .map(|v| (512.0 * (v / l1).sqrt()).round().clamp(0.0, 255.0) as u8),
            );
        } else {
            data.extend(row.iter().map(|v| v.round().clamp(0.0, 255.0) as u8));
        }
    }
    data
}

/// A keypoint from OpenCV's conventions (pixel centres at integers, diameter, degrees) to ours.
#[cfg(any(feature = "opencv", feature = "kornia"))]
pub(crate) fn keypoint_from_opencv(
    x: f32,
    y: f32,
    size: f32,
    angle_deg: f32,
) -> sfm_core::Keypoint {
    sfm_core::Keypoint {
        x: x + 0.5,
        y: y + 0.5,
        scale: size / 2.0,
        orientation: angle_deg.to_radians(),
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
