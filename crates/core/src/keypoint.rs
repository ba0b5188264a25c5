//! Keypoints and descriptors: what a feature detector returns for one image.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A detected keypoint in pixel coordinates (COLMAP convention: pixel centres at +0.5).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Keypoint {
    /// Column, pixels.
    pub x: f32,
    /// Row, pixels.
    pub y: f32,
    /// Scale (the detector's sigma), pixels.
    pub scale: f32,
    /// Orientation, radians.
    pub orientation: f32,
}

/// Descriptors of one image: `len` rows of `dim` bytes, row-major (SIFT: 128 bytes each).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Descriptors {
    /// Length of one descriptor.
    pub dim: usize,
    /// `len * dim` values.
    pub data: Vec<u8>,
}

impl Descriptors {
    /// From raw parts.
    ///
    /// # Errors
    /// [`Error::Invalid`] when the data length is not a multiple of `dim`.
    pub fn new(dim: usize, data: Vec<u8>) -> Result<Self> {
        if dim == 0 || data.len() % dim != 0 {
            return Err(Error::invalid(
                "descriptors",
                format!(
                    "{} bytes is not a whole number of {dim}-byte rows",
                    data.len()
                ),
            ));
        }
        Ok(Self { dim, data })
    }

    /// Number of descriptors.
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Descriptor `i`.
    pub fn row(&self, i: usize) -> &[u8] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// Keypoints with their descriptors (`descriptors.len() == keypoints.len()`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Features {
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
    /// One descriptor per keypoint.
    pub descriptors: Descriptors,
}
