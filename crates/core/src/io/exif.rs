//! The EXIF fields SfM uses: camera make and model (to group images by camera), the focal length (as the
//! 35 mm-equivalent value, or in millimetres with the sensor's size from the focal-plane resolution or a
//! table of common cameras), and the GPS position. kamadak-exif reads them. A file without EXIF, or with
//! broken EXIF, simply has none: this never fails.

use std::io::BufReader;
use std::path::Path;

use exif::{In, Tag, Value};

/// Camera facts from EXIF.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExifCamera {
    /// "Make Model", trimmed; empty when absent.
    pub make_model: String,
    /// The model alone (EXIF `Model`), trimmed; the key of the sensor table.
    pub model: String,
    /// 35 mm-equivalent focal length, millimetres.
    pub focal_35mm: Option<f64>,
    /// Focal length in millimetres (needs the sensor size to be useful).
    pub focal_mm: Option<f64>,
    /// Sensor pixels per millimetre along the image's x axis (`FocalPlaneXResolution` over its unit).
    pub focal_plane_px_per_mm: Option<f64>,
    /// The full image's width and height in pixels as EXIF records them (`PixelXDimension`,
    /// `PixelYDimension`), the grid the focal-plane resolution refers to.
    pub pixel_dimensions: Option<(f64, f64)>,
    /// Where the photo was taken.
    pub gps: Option<GpsPosition>,
}

/// A GPS position from EXIF: WGS84 latitude and longitude in degrees (north and east positive), altitude
/// in metres above sea level when recorded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GpsPosition {
    /// Latitude, degrees.
    pub latitude_deg: f64,
    /// Longitude, degrees.
    pub longitude_deg: f64,
    /// Altitude, metres.
    pub altitude_m: Option<f64>,
}

/// Sensor widths (the long side, millimetres) of common cameras whose EXIF has a focal length in
/// millimetres but neither a 35 mm equivalent nor a focal-plane resolution, keyed by EXIF `Model`
/// (compared without case). Manufacturers' published sensor sizes.
pub const SENSOR_WIDTHS_MM: [(&str, f64); 16] = [
    ("Canon EOS 5D Mark III", 36.0),
    ("Canon EOS 5D Mark IV", 36.0),
    ("Canon EOS 6D", 35.8),
    ("Canon EOS 80D", 22.5),
    ("Canon EOS R5", 36.0),
    ("NIKON D750", 35.9),
    ("NIKON D810", 35.9),
    ("NIKON D850", 35.9),
    ("NIKON D7500", 23.5),
    ("ILCE-7M3", 35.6),
    ("ILCE-7RM4", 35.7),
    ("ILCE-6000", 23.5),
    ("DSC-RX100M3", 13.2),
    ("FC6310", 13.2),
    ("FC330", 6.17),
    ("FC220", 6.17),
];

impl ExifCamera {
    /// Focal length in pixels for an image of `width` x `height` (the photo as decoded, after
    /// orientation), as COLMAP derives it: from the 35 mm equivalent (the 36 mm side of the full frame is
    /// the image's long side); else from the focal length in millimetres and the sensor's pixels per
    /// millimetre (`FocalPlaneXResolution`, on the grid of `PixelXDimension`); else from the focal length in
    /// millimetres and the sensor width of [`SENSOR_WIDTHS_MM`].
    pub fn focal_px(&self, width: u32, height: u32) -> Option<f64> {
        let long = f64::from(width.max(height));
        if let Some(f35) = self.focal_35mm.filter(|f| *f > 1.0 && *f < 2000.0) {
            return Some(f35 / 36.0 * long);
        }
        let f_mm = self.focal_mm.filter(|f| *f > 0.5 && *f < 2000.0)?;
        if let Some(px_per_mm) = self.focal_plane_px_per_mm {
            // The resolution is per pixel of the recorded grid; the decoded photo may be smaller.
            let scale = self.pixel_dimensions.map_or(1.0, |(w, h)| long / w.max(h));
            let f = f_mm * px_per_mm * scale;
            // A plausible field of view only (5-170 degrees): some cameras write nonsense here.
            if f > 0.04 * long && f < 11.5 * long {
                return Some(f);
            }
        }
        let sensor = SENSOR_WIDTHS_MM
            .iter()
            .find(|(m, _)| m.eq_ignore_ascii_case(&self.model))?
            .1;
        Some(f_mm / sensor * long)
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

/// Degrees from EXIF's (degrees, minutes, seconds) rationals.
fn degrees(value: &Value) -> Option<f64> {
    let Value::Rational(v) = value else {
        return None;
    };
    let part = |i: usize| v.get(i).map_or(0.0, |r| r.to_f64());
    let d = part(0) + part(1) / 60.0 + part(2) / 3600.0;
    d.is_finite().then_some(d)
}

fn gps(exif: &exif::Exif) -> Option<GpsPosition> {
    let field = |tag| exif.get_field(tag, In::PRIMARY);
    let reference = |tag| {
        field(tag).and_then(|f| match &f.value {
            Value::Ascii(v) => v.first().and_then(|s| s.first().copied()),
            _ => None,
        })
    };
    let lat = degrees(&field(Tag::GPSLatitude)?.value)?;
    let lon = degrees(&field(Tag::GPSLongitude)?.value)?;
    let lat = if reference(Tag::GPSLatitudeRef) == Some(b'S') {
        -lat
    } else {
        lat
    };
    let lon = if reference(Tag::GPSLongitudeRef) == Some(b'W') {
        -lon
    } else {
        lon
    };
    if !(lat.abs() <= 90.0 && lon.abs() <= 180.0) {
        return None;
    }
    let altitude_m = field(Tag::GPSAltitude).and_then(|f| match &f.value {
        Value::Rational(v) => v.first().map(|r| r.to_f64()).filter(|a| a.is_finite()),
        _ => None,
    });
    let below_sea = field(Tag::GPSAltitudeRef).is_some_and(|f| f.value.get_uint(0) == Some(1));
    Some(GpsPosition {
        latitude_deg: lat,
        longitude_deg: lon,
        altitude_m: altitude_m.map(|a| if below_sea { -a } else { a }),
    })
}

/// Millimetres per unit of `FocalPlaneResolutionUnit` (2 inch, the default; 3 cm; 4 mm; 5 µm).
fn resolution_unit_mm(exif: &exif::Exif) -> Option<f64> {
    let unit = exif
        .get_field(Tag::FocalPlaneResolutionUnit, In::PRIMARY)
        .and_then(|f| f.value.get_uint(0))
        .unwrap_or(2);
    match unit {
        2 => Some(25.4),
        3 => Some(10.0),
        4 => Some(1.0),
        5 => Some(0.001),
        _ => None,
    }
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
    let focal_plane_px_per_mm = field(Tag::FocalPlaneXResolution)
        .zip(resolution_unit_mm(&exif))
        .map(|(r, unit)| r / unit);
    Some(ExifCamera {
        make_model,
        model: text(Tag::Model),
        focal_35mm: field(Tag::FocalLengthIn35mmFilm),
        focal_mm: field(Tag::FocalLength),
        focal_plane_px_per_mm,
        pixel_dimensions: field(Tag::PixelXDimension).zip(field(Tag::PixelYDimension)),
        gps: gps(&exif),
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

    /// A JPEG carrying these EXIF fields (kamadak-exif's writer, spliced in as the APP1 segment).
    fn jpeg_with_exif(path: &Path, fields: &[exif::Field]) {
        let mut writer = exif::experimental::Writer::new();
        for f in fields {
            writer.push_field(f);
        }
        let mut tiff = std::io::Cursor::new(Vec::new());
        writer.write(&mut tiff, true).unwrap();
        let tiff = tiff.into_inner();
        let mut jpeg = std::io::Cursor::new(Vec::new());
        image::RgbImage::new(8, 6)
            .write_to(&mut jpeg, image::ImageFormat::Jpeg)
            .unwrap();
        let jpeg = jpeg.into_inner();
        let len = u16::try_from(tiff.len() + 8).unwrap();
        let mut out = jpeg[..2].to_vec(); // SOI
        out.extend_from_slice(&[0xff, 0xe1]);
        out.extend_from_slice(&len.to_be_bytes());
        out.extend_from_slice(b"Exif\0\0");
        out.extend_from_slice(&tiff);
        out.extend_from_slice(&jpeg[2..]);
        std::fs::write(path, out).unwrap();
    }

    fn field(tag: Tag, value: Value) -> exif::Field {
        exif::Field {
            tag,
            ifd_num: In::PRIMARY,
            value,
        }
    }

    fn rational(v: &[(u32, u32)]) -> Value {
        Value::Rational(
            v.iter()
                .map(|&(num, denom)| exif::Rational { num, denom })
                .collect(),
        )
    }

    #[test]
    fn focal_length_from_millimetres_and_the_focal_plane_or_the_sensor_table_and_gps_are_read() {
        let dir = tempfile::tempdir().unwrap();
        // A 6000x4000 photo, 24 mm on a sensor of 6000 px over 23.5 mm: 255.3 px/mm, f = 6127.7 px.
        let p = dir.path().join("focal_plane.jpg");
        jpeg_with_exif(
            &p,
            &[
                field(Tag::Model, Value::Ascii(vec![b"Some Camera".to_vec()])),
                field(Tag::FocalLength, rational(&[(24, 1)])),
                field(Tag::FocalPlaneXResolution, rational(&[(60000, 235)])),
                field(Tag::FocalPlaneResolutionUnit, Value::Short(vec![4])),
                field(Tag::PixelXDimension, Value::Long(vec![6000])),
                field(Tag::PixelYDimension, Value::Long(vec![4000])),
                field(Tag::GPSLatitudeRef, Value::Ascii(vec![b"S".to_vec()])),
                field(Tag::GPSLatitude, rational(&[(33, 1), (51, 1), (3540, 100)])),
                field(Tag::GPSLongitudeRef, Value::Ascii(vec![b"E".to_vec()])),
                field(
                    Tag::GPSLongitude,
                    rational(&[(151, 1), (12, 1), (3000, 100)]),
                ),
                field(Tag::GPSAltitude, rational(&[(5825, 100)])),
            ],
        );
        let c = read_exif_camera(&p).unwrap();
        let want = 24.0 * 6000.0 / 23.5;
        assert!(
            (c.focal_px(6000, 4000).unwrap() - want).abs() < 1e-6,
            "{c:?}"
        );
        // The decoded photo at half size: half the focal length.
        assert!((c.focal_px(3000, 2000).unwrap() - want / 2.0).abs() < 1e-6);
        let g = c.gps.unwrap();
        assert!((g.latitude_deg + (33.0 + 51.0 / 60.0 + 35.4 / 3600.0)).abs() < 1e-12);
        assert!((g.longitude_deg - (151.0 + 12.0 / 60.0 + 30.0 / 3600.0)).abs() < 1e-12);
        assert_eq!(g.altitude_m, Some(58.25));
        // Only a model the table knows and millimetres: the table's sensor width.
        let p = dir.path().join("table.jpg");
        jpeg_with_exif(
            &p,
            &[
                field(Tag::Model, Value::Ascii(vec![b"FC6310".to_vec()])),
                field(Tag::FocalLength, rational(&[(88, 10)])),
            ],
        );
        let c = read_exif_camera(&p).unwrap();
        assert!((c.focal_px(5472, 3648).unwrap() - 8.8 / 13.2 * 5472.0).abs() < 1e-6);
        assert_eq!(c.gps, None);
        // Millimetres alone, for a camera the table does not know: no focal length.
        let unknown = ExifCamera {
            model: "Unknown".into(),
            focal_mm: Some(8.8),
            ..c
        };
        assert_eq!(unknown.focal_px(5472, 3648), None);
    }
}
