//! Images: loading (EXIF orientation applied), conversion to f32 grey/RGB in [0, 1], resizing.
//! The `image` crate does decoding and resampling underneath.

use std::path::Path;

use image::{
    imageops::FilterType, DynamicImage, ImageBuffer, ImageDecoder, ImageReader, Luma, Rgb,
};

use crate::error::{Error, Result};

/// An 8-bit RGB image (the `image` crate's type).
pub type RgbImage8 = image::RgbImage;

/// A floating-point image, row-major, channels interleaved, values nominally in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct ImageF32 {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Channels per pixel (1 = grey, 3 = RGB).
    pub channels: u32,
    /// `width * height * channels` values.
    pub data: Vec<f32>,
}

impl ImageF32 {
    /// An image filled with `value`.
    pub fn filled(width: u32, height: u32, channels: u32, value: f32) -> Self {
        Self {
            width,
            height,
            channels,
            data: vec![value; (width * height * channels) as usize],
        }
    }

    /// From raw parts.
    ///
    /// # Errors
    /// [`Error::Invalid`] when `data.len()` does not match the size.
    pub fn from_vec(width: u32, height: u32, channels: u32, data: Vec<f32>) -> Result<Self> {
        let want = width as usize * height as usize * channels as usize;
        if data.len() != want {
            return Err(Error::invalid(
                "image buffer",
                format!(
                    "{width}x{height}x{channels} needs {want} values, got {}",
                    data.len()
                ),
            ));
        }
        Ok(Self {
            width,
            height,
            channels,
            data,
        })
    }

    /// Converts an 8-bit RGB image.
    pub fn from_rgb8(img: &RgbImage8) -> Self {
        Self {
            width: img.width(),
            height: img.height(),
            channels: 3,
            data: img.as_raw().iter().map(|&v| f32::from(v) / 255.0).collect(),
        }
    }

    /// Converts any decoded image to f32 RGB.
    pub fn rgb_from_dynamic(img: &DynamicImage) -> Self {
        Self::from_rgb8(&img.to_rgb8())
    }

    /// Value of channel `c` at pixel (x, y). Panics out of range: a low-level accessor for loops that index
    /// inside the image.
    #[inline]
    pub fn at(&self, x: u32, y: u32, c: u32) -> f32 {
        self.data[((y * self.width + x) * self.channels + c) as usize]
    }

    /// Bilinear sample of channel `c` at continuous pixel coordinates (COLMAP convention: pixel centres at
    /// +0.5). `None` outside the image.
    pub fn sample_bilinear(&self, x: f64, y: f64, c: u32) -> Option<f32> {
        let size = (self.width as usize, self.height as usize);
        sample_bilinear(&self.data, size, self.channels as usize, c as usize, x, y)
    }

    /// Luma (ITU-R BT.601 weights) of an RGB image; a grey image is returned unchanged.
    pub fn to_gray(&self) -> ImageF32 {
        if self.channels == 1 {
            return self.clone();
        }
        let data = self
            .data
            .chunks_exact(self.channels as usize)
            .map(|p| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2])
            .collect();
        ImageF32 {
            width: self.width,
            height: self.height,
            channels: 1,
            data,
        }
    }

    /// To 8-bit RGB (grey is replicated), clamping to [0, 1].
    pub fn to_rgb8(&self) -> RgbImage8 {
        let mut out = RgbImage8::new(self.width, self.height);
        for (i, px) in out.pixels_mut().enumerate() {
            let base = i * self.channels as usize;
            for c in 0..3 {
                let src = if self.channels == 1 { 0 } else { c };
                let v = self.data[base + src];
                px.0[c] = (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            }
        }
        out
    }

    /// Resized to `width` x `height` with a triangle (bilinear) filter whose support widens when
    /// down-sampling, so reductions are anti-aliased.
    pub fn resized(&self, width: u32, height: u32) -> ImageF32 {
        if width == self.width && height == self.height {
            return self.clone();
        }
        let (w, h) = (self.width, self.height);
        let data = match self.channels {
            1 => ImageBuffer::<Luma<f32>, Vec<f32>>::from_raw(w, h, self.data.clone()).map(|b| {
                image::imageops::resize(&b, width, height, FilterType::Triangle).into_raw()
            }),
            3 => ImageBuffer::<Rgb<f32>, Vec<f32>>::from_raw(w, h, self.data.clone()).map(|b| {
                image::imageops::resize(&b, width, height, FilterType::Triangle).into_raw()
            }),
            _ => None,
        };
        match data {
            Some(data) => ImageF32 {
                width,
                height,
                channels: self.channels,
                data,
            },
            // Other channel counts: resize each plane separately.
            None => self.resized_per_channel(width, height),
        }
    }

    fn resized_per_channel(&self, width: u32, height: u32) -> ImageF32 {
        let mut out = ImageF32::filled(width, height, self.channels, 0.0);
        for c in 0..self.channels {
            let plane: Vec<f32> = (0..(self.width * self.height) as usize)
                .map(|i| self.data[i * self.channels as usize + c as usize])
                .collect();
            if let Some(buf) =
                ImageBuffer::<Luma<f32>, Vec<f32>>::from_raw(self.width, self.height, plane)
            {
                let r =
                    image::imageops::resize(&buf, width, height, FilterType::Triangle).into_raw();
                for (i, v) in r.into_iter().enumerate() {
                    out.data[i * self.channels as usize + c as usize] = v;
                }
            }
        }
        out
    }
}

/// Size of an image scaled so that its longer side is at most `max_size` pixels (never up-scaled).
pub fn size_within(width: u32, height: u32, max_size: u32) -> (u32, u32) {
    let long = width.max(height);
    if max_size == 0 || long <= max_size {
        return (width, height);
    }
    let s = f64::from(max_size) / f64::from(long);
    (
        ((f64::from(width) * s).round() as u32).max(1),
        ((f64::from(height) * s).round() as u32).max(1),
    )
}

/// Decodes an image file, applying its EXIF orientation so the pixels are upright.
///
/// # Errors
/// [`Error::Io`] when the file cannot be opened, [`Error::Image`] when it is not a decodable image
/// (unknown format, truncated, corrupt).
pub fn load_image(path: &Path) -> Result<DynamicImage> {
    let (mut decoder, image_err) = (open_decoder(path)?, image_error(path));
    let orientation = decoder.orientation().map_err(image_err)?;
    let mut img = DynamicImage::from_decoder(decoder).map_err(image_err)?;
    img.apply_orientation(orientation);
    Ok(img)
}

/// The decoder of an image file (format guessed from its bytes).
fn open_decoder(path: &Path) -> Result<impl image::ImageDecoder> {
    ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?
        .into_decoder()
        .map_err(image_error(path))
}

/// The error a decoding failure of `path` maps to.
fn image_error(path: &Path) -> impl Fn(image::ImageError) -> Error + Copy + '_ {
    move |source| Error::Image {
        path: path.to_path_buf(),
        source,
    }
}

/// The size of an image file after its EXIF orientation, from its header alone (no pixels decoded).
///
/// # Errors
/// [`Error::Io`] or [`Error::Image`] naming the file.
pub fn oriented_dimensions(path: &Path) -> Result<(u32, u32)> {
    use image::metadata::Orientation;
    use image::ImageDecoder;
    let (mut decoder, image_err) = (open_decoder(path)?, image_error(path));
    let (w, h) = decoder.dimensions();
    let turned = matches!(
        decoder.orientation().map_err(image_err)?,
        Orientation::Rotate90
            | Orientation::Rotate270
            | Orientation::Rotate90FlipH
            | Orientation::Rotate270FlipH
    );
    Ok(if turned { (h, w) } else { (w, h) })
}

/// Loads an image as f32 RGB (see [`load_image`]).
///
/// # Errors
/// As [`load_image`].
pub fn load_rgb_f32(path: &Path) -> Result<ImageF32> {
    Ok(ImageF32::rgb_from_dynamic(&load_image(path)?))
}

/// Encodes an 8-bit RGB image to PNG bytes.
///
/// # Errors
/// [`Error::Image`] if encoding fails.
pub fn encode_png(img: &RgbImage8, path_for_errors: &Path) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|source| Error::Image {
        path: path_for_errors.to_path_buf(),
        source,
    })?;
    Ok(bytes)
}

/// Writes an 8-bit RGB image as PNG atomically (temporary file + rename).
///
/// # Errors
/// [`Error::Image`] or [`Error::Io`].
pub fn save_png(img: &RgbImage8, path: &Path) -> Result<()> {
    let bytes = encode_png(img, path)?;
    crate::io::write_atomic(path, &bytes)
}

/// Bilinear sample of channel `c` of an interleaved `width x height` plane with `channels` values per
/// pixel, at continuous pixel coordinates (COLMAP convention: pixel centres at +0.5). `None` outside the
/// centres' span (or for an empty plane). The one bilinear sampler of the workspace: [`ImageF32`] and the
/// grey planes of the dense stages use it.
#[inline]
pub fn sample_bilinear(
    data: &[f32],
    (width, height): (usize, usize),
    channels: usize,
    c: usize,
    x: f64,
    y: f64,
) -> Option<f32> {
    let u = x - 0.5;
    let v = y - 0.5;
    if width == 0 || height == 0 || !(u >= 0.0 && v >= 0.0) {
        return None;
    }
    if u > (width - 1) as f64 || v > (height - 1) as f64 {
        return None;
    }
    let x0 = (u as usize).min(width.saturating_sub(2));
    let y0 = (v as usize).min(height.saturating_sub(2));
    let x1 = (x0 + 1).min(width - 1);
    let y1 = (y0 + 1).min(height - 1);
    let (fx, fy) = ((u - x0 as f64) as f32, (v - y0 as f64) as f32);
    let at = |x: usize, y: usize| data[(y * width + x) * channels + c];
    let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
    let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
    Some(top * (1.0 - fy) + bottom * fy)
}

/// Below this product of the two windows' intensity variances a ZNCC is undefined (a blank window);
/// [`zncc`] divides by it instead, and callers that must tell such windows apart compare with it.
pub const ZNCC_MIN_VARIANCE_PRODUCT: f32 = 1e-10;

/// Zero-mean normalised cross-correlation of two windows from their moments: the covariance and the two
/// variances (any common scale: sums over the window work as well as means), clamped to [-1, 1]. The one
/// ZNCC of the workspace: the dense stages gather the moments their own way (box filters, slanted windows,
/// patches) and score them here.
#[inline]
pub fn zncc(covariance: f32, variance_a: f32, variance_b: f32) -> f32 {
    (covariance
        / (variance_a * variance_b)
            .max(ZNCC_MIN_VARIANCE_PRODUCT)
            .sqrt())
    .clamp(-1.0, 1.0)
}

#[cfg(test)]
mod tests {
    #[test]
    fn zncc_of_moments_is_one_for_an_affine_copy_and_bounded_for_blank_windows() {
        let a = [0.1f32, 0.4, 0.2, 0.9, 0.5];
        let b: Vec<f32> = a.iter().map(|v| 0.3 + 2.0 * v).collect();
        let moments = |x: &[f32], y: &[f32]| {
            let n = x.len() as f32;
            let (mx, my) = (x.iter().sum::<f32>() / n, y.iter().sum::<f32>() / n);
            let cov = x
                .iter()
                .zip(y)
                .map(|(p, q)| (p - mx) * (q - my))
                .sum::<f32>()
                / n;
            let vx = x.iter().map(|p| (p - mx) * (p - mx)).sum::<f32>() / n;
            let vy = y.iter().map(|q| (q - my) * (q - my)).sum::<f32>() / n;
            (cov, vx, vy)
        };
        let (cov, va, vb) = moments(&a, &b);
        assert!((zncc(cov, va, vb) - 1.0).abs() < 1e-6);
        let inverted: Vec<f32> = a.iter().map(|v| 1.0 - v).collect();
        let (cov, va, vb) = moments(&a, &inverted);
        assert!((zncc(cov, va, vb) + 1.0).abs() < 1e-6);
        // Sums instead of means: the same score.
        let (cov, va, vb) = moments(&a, &b);
        assert!((zncc(5.0 * cov, 5.0 * va, 5.0 * vb) - 1.0).abs() < 1e-6);
        // A blank window: zero, not NaN; a nearly blank one stays in range.
        assert_eq!(zncc(0.0, 0.04, 0.0), 0.0);
        assert!((-1.0..=1.0).contains(&zncc(1e-6, 0.04, 1e-12)));
    }

    use super::*;

    #[test]
    fn gray_and_rgb8_round_trip() {
        let img = ImageF32::from_vec(2, 1, 3, vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
        let g = img.to_gray();
        assert!((g.data[0] - 0.299).abs() < 1e-6 && (g.data[1] - 0.114).abs() < 1e-6);
        let back = ImageF32::from_rgb8(&img.to_rgb8());
        assert_eq!(back, img);
    }

    #[test]
    fn resize_preserves_mean_of_constant_image() {
        let img = ImageF32::filled(64, 48, 3, 0.25);
        let r = img.resized(20, 15);
        assert_eq!((r.width, r.height, r.data.len()), (20, 15, 20 * 15 * 3));
        assert!(r.data.iter().all(|v| (v - 0.25).abs() < 1e-5));
        let g = ImageF32::filled(10, 10, 2, 0.5).resized(5, 5);
        assert!(g.data.iter().all(|v| (v - 0.5).abs() < 1e-5));
    }

    #[test]
    fn bilinear_sampling_uses_pixel_centres() {
        let img = ImageF32::from_vec(2, 1, 1, vec![0.0, 1.0]).unwrap();
        assert_eq!(img.sample_bilinear(0.5, 0.5, 0), Some(0.0));
        assert_eq!(img.sample_bilinear(1.0, 0.5, 0), Some(0.5));
        assert_eq!(img.sample_bilinear(1.5, 0.5, 0), Some(1.0));
        assert_eq!(img.sample_bilinear(1.6, 0.5, 0), None);
    }

    #[test]
    fn size_within_keeps_aspect_and_never_upscales() {
        assert_eq!(size_within(4000, 3000, 1000), (1000, 750));
        assert_eq!(size_within(640, 480, 1000), (640, 480));
    }

    #[test]
    fn corrupt_and_missing_images_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.jpg");
        std::fs::write(&bad, b"\xFF\xD8\xFF\xE0 definitely not a jpeg").unwrap();
        let err = load_image(&bad).unwrap_err().to_string();
        assert!(err.contains("bad.jpg"), "{err}");
        assert!(load_image(&dir.path().join("missing.png")).is_err());
        // A truncated PNG.
        let png = dir.path().join("t.png");
        let bytes = encode_png(&RgbImage8::new(32, 32), &png).unwrap();
        std::fs::write(&png, &bytes[..bytes.len() / 2]).unwrap();
        assert!(load_image(&png).is_err());
    }
}
