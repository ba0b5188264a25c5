//! Image masks in COLMAP's convention: a greyscale image the size of its photo, 0 where the photo is to be
//! ignored (no features, no depth, nothing fused), anything else where it is used.

use std::path::Path;

use crate::error::{Error, Result};

/// Which pixels of a photo are used.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mask {
    /// Width in pixels (the photo's, after EXIF orientation).
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major, `true` where the photo is used.
    pub keep: Vec<bool>,
}

impl Mask {
    /// Reads a mask file (PNG, or any format the `image` crate decodes; colour is converted to grey).
    ///
    /// # Errors
    /// [`Error::Io`] for a missing file, [`Error::Format`] naming it for one that does not decode.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::decode(&bytes, path)
    }

    /// Decodes a mask file's bytes (`path` names it in errors).
    ///
    /// # Errors
    /// [`Error::Format`] naming `path` for bytes that do not decode.
    pub fn decode(bytes: &[u8], path: &Path) -> Result<Self> {
        let grey = image::load_from_memory(bytes)
            .map_err(|e| Error::format(path, format!("not a readable mask image ({e})")))?
            .into_luma8();
        Ok(Self {
            width: grey.width(),
            height: grey.height(),
            keep: grey.pixels().map(|p| p.0[0] != 0).collect(),
        })
    }

    /// Whether the pixel at continuous coordinates (`x`, `y`) of an image of `width` x `height` — the
    /// photo or a resized copy of it, COLMAP's pixel convention — is kept (nearest mask pixel; outside the
    /// image: not kept).
    pub fn keeps(&self, x: f64, y: f64, width: u32, height: u32) -> bool {
        if width == 0 || height == 0 || !(x >= 0.0 && y >= 0.0) {
            return false;
        }
        let mx = (x * f64::from(self.width) / f64::from(width)) as u64;
        let my = (y * f64::from(self.height) / f64::from(height)) as u64;
        if mx >= u64::from(self.width) || my >= u64::from(self.height) {
            return false;
        }
        self.keep[(my * u64::from(self.width) + mx) as usize]
    }

    /// The fraction of pixels kept.
    pub fn kept_fraction(&self) -> f64 {
        if self.keep.is_empty() {
            return 0.0;
        }
        self.keep.iter().filter(|&&k| k).count() as f64 / self.keep.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_read_zero_as_ignored_and_scale_to_resized_images() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.jpg.png");
        // 8x4: the left half ignored.
        let img =
            image::GrayImage::from_fn(8, 4, |x, _| image::Luma([if x < 4 { 0 } else { 255 }]));
        img.save(&path).unwrap();
        let m = Mask::read(&path).unwrap();
        assert_eq!((m.width, m.height), (8, 4));
        assert!((m.kept_fraction() - 0.5).abs() < 1e-12);
        assert!(!m.keeps(1.5, 1.5, 8, 4) && m.keeps(6.5, 1.5, 8, 4));
        // The same pixels of a half-size copy.
        assert!(!m.keeps(1.9, 0.5, 4, 2) && m.keeps(2.1, 0.5, 4, 2));
        assert!(!m.keeps(-0.1, 0.5, 4, 2) && !m.keeps(4.0, 0.5, 4, 2));
        std::fs::write(&path, b"not a png").unwrap();
        let e = Mask::read(&path).unwrap_err().to_string();
        assert!(e.contains("a.jpg.png") && e.contains("mask"), "{e}");
        assert!(Mask::read(&dir.path().join("none.png")).is_err());
    }
}
