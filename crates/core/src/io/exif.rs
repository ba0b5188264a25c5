//! The EXIF fields SfM uses: camera make and model (to group images by camera) and the focal length, as the
//! 35 mm-equivalent value or in millimetres (kamadak-exif reads them). A file without EXIF, or with broken
//! EXIF, simply has none: this never fails.

use std::io::BufReader;
use std::path::Path;

use exif::{In, Tag, Value};

/// Camera facts from EXIF.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExifCamera {
    /// "Make Model", trimmed; empty when absent.
    pub make_model: String,
    /// 35 mm-equivalent focal length, millimetres.
    pub focal_35mm: Option<f64>,
    /// Focal length in millimetres (needs the sensor size to be useful).
    pub focal_mm: Option<f64>,
}

impl ExifCamera {
    /// Focal length in pixels for an image of `width` x `height` (after orientation), from the 35 mm
    /// equivalent: the 36 mm side of the full frame corresponds to the image's long side.
    pub fn focal_px(&self, width: u32, height: u32) -> Option<f64> {
        let f35 = self.focal_35mm.filter(|f| *f > 1.0 && *f < 2000.0)?;
        Some(f35 / 36.0 * f64::from(width.max(height)))
    }
}

fn number(value: &Value) -> Option<f64> {
    match value {
        Value::Rational(v) => v.first().map(|r| r.to_f64()),
        Value::Short(v) => v.first().map(|&s| f64::from(s)),
        Value::Long(v) => v.first().map(|&s| f64::from(s)),
        _ => None,
    }
    .filter(|f| f.is_finite() && *f > 0.0)
}

/// Reads the EXIF camera facts of an image file; `None` when it has no readable EXIF.
pub fn read_exif_camera(path: &Path) -> Option<ExifCamera> {
    let file = std::fs::File::open(path).ok()?;
    let exif = exif::Reader::new()
        .read_from_container(&mut BufReader::new(file))
        .ok()?;
    let text = |tag| {
        exif.get_field(tag, In::PRIMARY)
            .map(|f| {
                f.display_value()
                    .to_string()
                    .trim_matches('"')
                    .trim()
                    .to_string()
            })
            .unwrap_or_default()
    };
    let make_model = format!("{} {}", text(Tag::Make), text(Tag::Model))
        .trim()
        .to_string();
    let field = |tag| {
        exif.get_field(tag, In::PRIMARY)
            .and_then(|f| number(&f.value))
    };
    Some(ExifCamera {
        make_model,
        focal_35mm: field(Tag::FocalLengthIn35mmFilm),
        focal_mm: field(Tag::FocalLength),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_without_exif_have_none_and_focal_px_uses_the_long_side() {
        let dir = std::env::temp_dir().join(format!("sfm-exif-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("plain.png");
        crate::image::save_png(&image::RgbImage::new(4, 3), &p).unwrap();
        assert_eq!(read_exif_camera(&p), None);
        assert_eq!(read_exif_camera(&dir.join("missing.jpg")), None);
        let c = ExifCamera {
            focal_35mm: Some(28.0),
            ..Default::default()
        };
        assert!((c.focal_px(4000, 3000).unwrap() - 28.0 / 36.0 * 4000.0).abs() < 1e-9);
        assert_eq!(ExifCamera::default().focal_px(10, 10), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
