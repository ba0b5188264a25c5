//! PLY point clouds: our own writer (binary little-endian or ASCII; vertex properties x y z nx ny nz red
//! green blue, the layout COLMAP and MeshLab read — a generic writer was ~50x slower on a million points) and a
//! reader through ply-rs-bw for tests and for importing clouds.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};
use crate::point_cloud::PointCloud;

/// PLY encoding.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PlyFormat {
    /// `binary_little_endian 1.0` (default).
    #[default]
    BinaryLittleEndian,
    /// `ascii 1.0`.
    Ascii,
}

fn header(n: usize, format: PlyFormat) -> String {
    let fmt = match format {
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::Ascii => "ascii",
    };
    format!(
        "ply\nformat {fmt} 1.0\ncomment written by sfm\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
}

/// Writes `cloud` to `path` atomically (temporary file + rename).
///
/// # Errors
/// [`Error::Empty`] for an empty cloud (no empty files are written); [`Error::Invalid`] when the cloud's
/// vectors differ in length; [`Error::Core`] on I/O failure.
pub fn write_ply(path: &Path, cloud: &PointCloud, format: PlyFormat) -> Result<()> {
    if cloud.is_empty() {
        return Err(Error::Empty(format!(
            "refusing to write an empty point cloud to {}",
            path.display()
        )));
    }
    let n = cloud.len();
    if cloud.normals.len() != n || cloud.colors.len() != n {
        return Err(Error::Invalid(format!(
            "{n} positions, {} normals, {} colours",
            cloud.normals.len(),
            cloud.colors.len()
        )));
    }
    sfm_core::io::write_atomic_with(path, |w| {
        w.write_all(header(n, format).as_bytes())?;
        match format {
            PlyFormat::BinaryLittleEndian => {
                let mut buf = Vec::with_capacity(27 * 4096);
                for i in 0..n {
                    for v in cloud.positions[i].iter().chain(&cloud.normals[i]) {
                        buf.extend_from_slice(&v.to_le_bytes());
                    }
                    buf.extend_from_slice(&cloud.colors[i]);
                    if buf.len() >= 27 * 4096 {
                        w.write_all(&buf)?;
                        buf.clear();
                    }
                }
                w.write_all(&buf)
            }
            PlyFormat::Ascii => {
                for i in 0..n {
                    let (p, q, c) = (cloud.positions[i], cloud.normals[i], cloud.colors[i]);
                    writeln!(
                        w,
                        "{} {} {} {} {} {} {} {} {}",
                        p[0], p[1], p[2], q[0], q[1], q[2], c[0], c[1], c[2]
                    )?;
                }
                Ok(())
            }
        }
    })?;
    Ok(())
}

/// Reads the vertices of a PLY file (any encoding ply-rs-bw reads): positions, and normals and colours when
/// present (zeros / grey otherwise).
///
/// # Errors
/// [`Error::Read`] naming the file when it cannot be opened or parsed or has no `x y z` vertices.
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    use ply_rs_bw::parser::Parser;
    use ply_rs_bw::ply::{DefaultElement, Property};
    let bad = |reason: String| Error::Read {
        path: path.to_path_buf(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
    let mut reader = std::io::BufReader::new(file);
    let parser = Parser::<DefaultElement>::new();
    let ply = parser
        .read_ply(&mut reader)
        .map_err(|e| bad(format!("not a readable PLY file: {e}")))?;
    let vertices = ply
        .payload
        .get("vertex")
        .ok_or_else(|| bad("no vertex element".into()))?;
    let get = |e: &DefaultElement, k: &str| -> Option<f32> {
        match e.get(k)? {
            Property::Float(v) => Some(*v),
            Property::Double(v) => Some(*v as f32),
            Property::UChar(v) => Some(f32::from(*v)),
            _ => None,
        }
    };
    let mut cloud = PointCloud::default();
    for e in vertices {
        let (Some(x), Some(y), Some(z)) = (get(e, "x"), get(e, "y"), get(e, "z")) else {
            return Err(bad("vertex without float x, y, z".into()));
        };
        cloud.positions.push([x, y, z]);
        cloud.normals.push([
            get(e, "nx").unwrap_or(0.0),
            get(e, "ny").unwrap_or(0.0),
            get(e, "nz").unwrap_or(0.0),
        ]);
        let c = |k: &str| get(e, k).map_or(128, |v| v.clamp(0.0, 255.0) as u8);
        cloud.colors.push([c("red"), c("green"), c("blue")]);
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            positions: vec![[1.0, -2.5, 3.25], [0.0, 0.0, 1e-3]],
            normals: vec![[0.0, 0.0, 1.0], [0.6, 0.8, 0.0]],
            colors: vec![[255, 0, 7], [1, 2, 3]],
        }
    }

    #[test]
    fn binary_and_ascii_round_trip_through_ply_rs() {
        let dir = tempfile::tempdir().unwrap();
        for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
            let p = dir.path().join("c.ply");
            write_ply(&p, &sample(), format).unwrap();
            let text = std::fs::read(&p).unwrap();
            let head = String::from_utf8_lossy(&text[..200]);
            assert!(head.contains("element vertex 2") && head.contains("property uchar red"));
            if format == PlyFormat::BinaryLittleEndian {
                assert_eq!(text.len(), header(2, format).len() + 2 * 27);
            }
            assert_eq!(read_ply(&p).unwrap(), sample());
        }
    }

    #[test]
    fn empty_clouds_and_bad_files_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.ply");
        assert!(write_ply(&p, &PointCloud::default(), PlyFormat::default()).is_err());
        assert!(!p.exists());
        std::fs::write(&p, b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nend_header\n\x01").unwrap();
        assert!(read_ply(&p).unwrap_err().to_string().contains("e.ply"));
        assert!(read_ply(&dir.path().join("missing.ply")).is_err());
    }
}
