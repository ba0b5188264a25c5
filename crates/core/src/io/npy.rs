//! NumPy `.npy` files for 2-D float arrays (format 1.0 written: little-endian `<f4`, C order; versions 1-3
//! and `<f4`/`<f8`, C or Fortran order read). Specification: numpy/lib/format.py (NEP 1).

use std::path::Path;

use crate::error::{Error, Result};

const MAGIC: &[u8] = b"\x93NUMPY";

/// A 2-D f32 array, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Array2F32 {
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// `rows * cols` values, row-major.
    pub data: Vec<f32>,
}

/// Encodes a row-major `rows x cols` f32 array as `.npy` (format 1.0, header padded to 64 bytes).
pub fn encode_npy_f32(rows: usize, cols: usize, data: &[f32]) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    let unpadded = MAGIC.len() + 2 + 2 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(MAGIC.len() + 4 + header.len() + data.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes a 2-D f32 array atomically.
///
/// # Errors
/// [`Error::Invalid`] when `data.len() != rows * cols`; [`Error::Io`] on write failure.
pub fn write_npy_f32(path: &Path, rows: usize, cols: usize, data: &[f32]) -> Result<()> {
    if data.len() != rows * cols {
        return Err(Error::invalid(
            "npy array",
            format!(
                "{rows}x{cols} needs {} values, got {}",
                rows * cols,
                data.len()
            ),
        ));
    }
    super::write_atomic(path, &encode_npy_f32(rows, cols, data))
}

/// Reads a 2-D float array.
///
/// # Errors
/// [`Error::Io`] when unreadable; [`Error::Format`] naming the file for anything but a 2-D `<f4`/`<f8` array
/// or a truncated file.
pub fn read_npy_f32(path: &Path) -> Result<Array2F32> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_npy_f32(&bytes).map_err(|reason| Error::format(path, reason))
}

/// Reads a depth map stored as a 2-D `.npy` array (rows x cols, 0 = invalid).
///
/// # Errors
/// As [`read_npy_f32`].
pub fn read_depth_npy(path: &Path) -> Result<crate::depth_map::DepthMap> {
    let a = read_npy_f32(path)?;
    crate::depth_map::DepthMap::from_vec(a.cols as u32, a.rows as u32, a.data)
}

/// Decodes `.npy` bytes (see [`read_npy_f32`]); the error is a reason in words.
pub fn decode_npy_f32(bytes: &[u8]) -> std::result::Result<Array2F32, String> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err("not a .npy file (bad magic)".into());
    }
    let (header_len, header_start): (usize, usize) = match bytes[6] {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated header".into());
            }
            let n = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
            (n as usize, 12)
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let data_start = header_start
        .checked_add(header_len)
        .filter(|&e| e <= bytes.len())
        .ok_or("truncated header")?;
    let header = std::str::from_utf8(&bytes[header_start..data_start])
        .map_err(|_| "header is not text".to_string())?;
    let descr = dict_value(header, "descr").ok_or("header has no 'descr'")?;
    let fortran = dict_value(header, "fortran_order").ok_or("header has no 'fortran_order'")?;
    let shape = dict_value(header, "shape").ok_or("header has no 'shape'")?;
    let dims: Vec<usize> = shape
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape {shape}")))
        .collect::<std::result::Result<_, _>>()?;
    let [rows, cols] = dims[..] else {
        return Err(format!("expected a 2-D array, got shape {shape}"));
    };
    let fortran_order = match fortran {
        "False" => false,
        "True" => true,
        other => return Err(format!("bad fortran_order {other}")),
    };
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let width = match descr {
        "<f4" => 4,
        "<f8" => 8,
        other => return Err(format!("unsupported dtype {other} (expected <f4 or <f8)")),
    };
    let n = rows.checked_mul(cols).ok_or("shape overflows")?;
    let payload = &bytes[data_start..];
    if payload.len() < n.saturating_mul(width) {
        return Err(format!(
            "truncated data: {rows}x{cols} needs {} bytes, file has {}",
            n * width,
            payload.len()
        ));
    }
    let values: Vec<f32> = if width == 4 {
        payload[..n * 4]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        payload[..n * 8]
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect()
    };
    let data = if fortran_order {
        let mut d = vec![0.0; n];
        for r in 0..rows {
            for c in 0..cols {
                d[r * cols + c] = values[c * rows + r];
            }
        }
        d
    } else {
        values
    };
    Ok(Array2F32 { rows, cols, data })
}

/// The raw text of `key`'s value in a Python dict literal (enough for NumPy's headers).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat_single = format!("'{key}':");
    let pat_double = format!("\"{key}\":");
    let start = header
        .find(&pat_single)
        .map(|i| i + pat_single.len())
        .or_else(|| header.find(&pat_double).map(|i| i + pat_double.len()))?;
    let rest = header[start..].trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    Some(rest[..end].trim())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_alignment() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.npy");
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        write_npy_f32(&p, 3, 4, &data).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        let a = read_npy_f32(&p).unwrap();
        assert_eq!((a.rows, a.cols), (3, 4));
        assert_eq!(a.data, data);
    }

    /// `tests/fixtures/numpy_f4_2x3.npy` and `numpy_f8_fortran_2x3.npy` were written by NumPy 2.x:
    /// `np.save(p, np.array([[0, 1.5, -2], [3.25, 1e-3, 7]], dtype='<f4'))` and the same as `<f8` in
    /// Fortran order (`np.asfortranarray`).
    #[test]
    fn reads_files_written_by_numpy() {
        let want = [0.0, 1.5, -2.0, 3.25, 1e-3, 7.0];
        for name in ["numpy_f4_2x3.npy", "numpy_f8_fortran_2x3.npy"] {
            let p = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fixtures")
                .join(name);
            let a = read_npy_f32(&p).unwrap();
            assert_eq!((a.rows, a.cols), (2, 3), "{name}");
            for (x, y) in a.data.iter().zip(want) {
                assert!((x - y).abs() < 1e-7, "{name}: {x} vs {y}");
            }
        }
    }

    #[test]
    fn bad_files_give_reasons_not_panics() {
        let good = encode_npy_f32(2, 2, &[1.0, 2.0, 3.0, 4.0]);
        assert!(decode_npy_f32(&good[..good.len() - 1])
            .unwrap_err()
            .contains("truncated"));
        assert!(decode_npy_f32(b"hello").is_err());
        for cut in 0..good.len() {
            let _ = decode_npy_f32(&good[..cut]);
        }
        let mut bad = good.clone();
        bad[9] = 0xff; // header length beyond the file
        assert!(decode_npy_f32(&bad).is_err());
        let pos = good.windows(6).position(|w| w == b"(2, 2)").unwrap();
        let mut three_d = good.clone();
        three_d[pos..pos + 6].copy_from_slice(b"(2,2,)");
        assert!(
            decode_npy_f32(&three_d).is_ok(),
            "a trailing comma is still 2-D"
        );
        three_d[pos..pos + 6].copy_from_slice(b"(2,2,1");
        assert!(decode_npy_f32(&three_d).is_err());
        three_d[pos..pos + 6].copy_from_slice(b"(4,)  ");
        assert!(decode_npy_f32(&three_d).unwrap_err().contains("2-D"));
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npy");
        std::fs::write(&p, b"junk").unwrap();
        assert!(read_npy_f32(&p).unwrap_err().to_string().contains("x.npy"));
    }
}
