//! Binary files for features (`features/NAME.sift`) and matches (`matches/*.bin`) in a workspace.
//!
//! Features: magic `SFMFEAT1`, u32 version (1), u32 count, u32 descriptor length, then `count` keypoints as
//! four little-endian f32 (x, y, scale, orientation) and `count * dim` descriptor bytes.
//! Matches: magic `SFMMTCH1`, u32 version (1), u32 pair count, then per pair u32 view1, u32 view2, u32 n and
//! n pairs of u32 (idx1, idx2). Verified matches: magic `SFMVRFY1`, u32 version (1), u32 pair count, then per
//! pair the same as a matches file followed by u32 1 and the fundamental matrix as nine little-endian f64
//! (row-major), or u32 0 without one. Readers check every length against the file size, so a truncated or corrupt
//! file is an error naming the file, never a panic or a huge allocation.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};
use crate::keypoint::{Descriptors, Features, Keypoint};
use crate::matches::{Match, PairMatches, VerifiedPair};

const FEATURES_MAGIC: &[u8; 8] = b"SFMFEAT1";
const MATCHES_MAGIC: &[u8; 8] = b"SFMMTCH1";
const VERIFIED_MAGIC: &[u8; 8] = b"SFMVRFY1";
const VERSION: u32 = 1;

/// Writes features atomically.
///
/// # Errors
/// [`Error::Invalid`] when descriptors and keypoints disagree in count; [`Error::Io`] on write failure.
pub fn write_features(path: &Path, features: &Features) -> Result<()> {
    let n = features.keypoints.len();
    if features.descriptors.len() != n {
        return Err(Error::invalid(
            "features",
            format!(
                "{n} keypoints but {} descriptors",
                features.descriptors.len()
            ),
        ));
    }
    super::write_atomic_with(path, |w| {
        w.write_all(FEATURES_MAGIC)?;
        for v in [VERSION, n as u32, features.descriptors.dim as u32] {
            w.write_all(&v.to_le_bytes())?;
        }
        for k in &features.keypoints {
            for v in [k.x, k.y, k.scale, k.orientation] {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        w.write_all(&features.descriptors.data)
    })
}

/// Reads features written by [`write_features`].
///
/// # Errors
/// [`Error::Io`] when unreadable, [`Error::Format`] naming the file when it is not a features file, has
/// another version, or is truncated.
pub fn read_features(path: &Path) -> Result<Features> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut r = Reader::new(&bytes, path);
    r.magic(FEATURES_MAGIC, "features")?;
    let n = r.u32()? as usize;
    let dim = r.u32()? as usize;
    let need = n
        .checked_mul(16)
        .and_then(|k| n.checked_mul(dim).and_then(|d| k.checked_add(d)))
        .ok_or_else(|| Error::format(path, "counts overflow"))?;
    if r.remaining() != need {
        return Err(Error::format(
            path,
            format!(
                "{n} features of dimension {dim} need {need} bytes after the header, file has {}",
                r.remaining()
            ),
        ));
    }
    let mut keypoints = Vec::with_capacity(n);
    for _ in 0..n {
        keypoints.push(Keypoint {
            x: r.f32()?,
            y: r.f32()?,
            scale: r.f32()?,
            orientation: r.f32()?,
        });
    }
    let data = r.take(n * dim)?.to_vec();
    let descriptors = if dim == 0 {
        Descriptors { dim: 0, data }
    } else {
        Descriptors::new(dim, data)?
    };
    Ok(Features {
        keypoints,
        descriptors,
    })
}

/// Writes the matches of many pairs atomically.
///
/// # Errors
/// [`Error::Io`] on write failure.
pub fn write_matches(path: &Path, pairs: &[PairMatches]) -> Result<()> {
    super::write_atomic_with(path, |w| {
        w.write_all(MATCHES_MAGIC)?;
        w.write_all(&VERSION.to_le_bytes())?;
        w.write_all(&(pairs.len() as u32).to_le_bytes())?;
        pairs.iter().try_for_each(|p| write_pair(w, p))
    })
}

/// Reads matches written by [`write_matches`].
///
/// # Errors
/// [`Error::Io`] or [`Error::Format`] naming the file.
pub fn read_matches(path: &Path) -> Result<Vec<PairMatches>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut r = Reader::new(&bytes, path);
    r.magic(MATCHES_MAGIC, "matches")?;
    let count = r.u32()? as usize;
    let mut pairs = Vec::with_capacity(count.min(r.remaining() / 12));
    for _ in 0..count {
        pairs.push(r.pair()?);
    }
    r.end()?;
    Ok(pairs)
}

/// Writes verified pairs (matches and fundamental matrices) atomically.
///
/// # Errors
/// [`Error::Io`] on write failure.
pub fn write_verified(path: &Path, pairs: &[VerifiedPair]) -> Result<()> {
    super::write_atomic_with(path, |w| {
        w.write_all(VERIFIED_MAGIC)?;
        w.write_all(&VERSION.to_le_bytes())?;
        w.write_all(&(pairs.len() as u32).to_le_bytes())?;
        for p in pairs {
            write_pair(w, &p.matches)?;
            match &p.fundamental {
                Some(f) => {
                    w.write_all(&1u32.to_le_bytes())?;
                    for r in 0..3 {
                        for c in 0..3 {
                            w.write_all(&f[(r, c)].to_le_bytes())?;
                        }
                    }
                }
                None => w.write_all(&0u32.to_le_bytes())?,
            }
        }
        Ok(())
    })
}

/// Reads verified pairs written by [`write_verified`].
///
/// # Errors
/// [`Error::Io`] or [`Error::Format`] naming the file.
pub fn read_verified(path: &Path) -> Result<Vec<VerifiedPair>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut r = Reader::new(&bytes, path);
    r.magic(VERIFIED_MAGIC, "verified matches")?;
    let count = r.u32()? as usize;
    let mut pairs = Vec::with_capacity(count.min(r.remaining() / 16));
    for _ in 0..count {
        let matches = r.pair()?;
        let fundamental = match r.u32()? {
            0 => None,
            1 => {
                let mut f = nalgebra::Matrix3::zeros();
                for row in 0..3 {
                    for col in 0..3 {
                        f[(row, col)] = r.f64()?;
                    }
                }
                Some(f)
            }
            k => {
                return Err(Error::format(
                    path,
                    format!(
                        "pair ({}, {}): fundamental-matrix flag {k}, expected 0 or 1",
                        matches.view1, matches.view2
                    ),
                ))
            }
        };
        pairs.push(VerifiedPair {
            matches,
            fundamental,
        });
    }
    r.end()?;
    Ok(pairs)
}

fn write_pair(w: &mut dyn Write, p: &PairMatches) -> std::io::Result<()> {
    for v in [p.view1, p.view2, p.matches.len() as u32] {
        w.write_all(&v.to_le_bytes())?;
    }
    for m in &p.matches {
        w.write_all(&m.idx1.to_le_bytes())?;
        w.write_all(&m.idx2.to_le_bytes())?;
    }
    Ok(())
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8], path: &'a Path) -> Self {
        Self {
            bytes,
            pos: 0,
            path,
        }
    }

    fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if n > self.remaining() {
            return Err(Error::format(self.path, "truncated file"));
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_bits(self.u32()?))
    }

    fn f64(&mut self) -> Result<f64> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(f64::from_le_bytes(a))
    }

    /// One pair's matches: u32 view1, view2, n, then n (idx1, idx2).
    fn pair(&mut self) -> Result<PairMatches> {
        let view1 = self.u32()?;
        let view2 = self.u32()?;
        let n = self.u32()? as usize;
        if n.saturating_mul(8) > self.remaining() {
            return Err(Error::format(
                self.path,
                format!("pair ({view1}, {view2}) claims {n} matches; file is truncated"),
            ));
        }
        let mut matches = Vec::with_capacity(n);
        for _ in 0..n {
            matches.push(Match {
                idx1: self.u32()?,
                idx2: self.u32()?,
            });
        }
        Ok(PairMatches {
            view1,
            view2,
            matches,
        })
    }

    fn end(&self) -> Result<()> {
        if self.remaining() != 0 {
            return Err(Error::format(
                self.path,
                "trailing bytes after the last pair",
            ));
        }
        Ok(())
    }

    fn magic(&mut self, magic: &[u8; 8], what: &str) -> Result<()> {
        if self.bytes.len() < 12 || &self.bytes[..8] != magic {
            return Err(Error::format(self.path, format!("not an sfm {what} file")));
        }
        self.pos = 8;
        let v = self.u32()?;
        if v != VERSION {
            return Err(Error::format(
                self.path,
                format!("{what} file version {v}, this build reads {VERSION}"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Features {
        Features {
            keypoints: vec![
                Keypoint {
                    x: 1.5,
                    y: 2.5,
                    scale: 3.0,
                    orientation: -0.5,
                },
                Keypoint {
                    x: 10.0,
                    y: 20.0,
                    scale: 1.2,
                    orientation: 3.0,
                },
            ],
            descriptors: Descriptors::new(4, vec![1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
        }
    }

    #[test]
    fn round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.sift");
        write_features(&p, &sample()).unwrap();
        assert_eq!(read_features(&p).unwrap(), sample());
        let m = vec![
            PairMatches {
                view1: 1,
                view2: 2,
                matches: vec![Match { idx1: 0, idx2: 1 }],
            },
            PairMatches {
                view1: 1,
                view2: 3,
                matches: vec![],
            },
        ];
        let q = dir.path().join("m.bin");
        write_matches(&q, &m).unwrap();
        assert_eq!(read_matches(&q).unwrap(), m);
    }

    #[test]
    fn corrupt_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.sift");
        write_features(&p, &sample()).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        for cut in 0..bytes.len() {
            std::fs::write(&p, &bytes[..cut]).unwrap();
            let err = read_features(&p).unwrap_err().to_string();
            assert!(err.contains("a.sift"), "{err}");
        }
        let mut huge = bytes.clone();
        huge[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        std::fs::write(&p, &huge).unwrap();
        assert!(read_features(&p).is_err());
        let mut v2 = bytes;
        v2[8] = 2;
        std::fs::write(&p, &v2).unwrap();
        assert!(read_features(&p)
            .unwrap_err()
            .to_string()
            .contains("version 2"));
        let q = dir.path().join("m.bin");
        write_matches(
            &q,
            &[PairMatches {
                view1: 1,
                view2: 2,
                matches: vec![Match { idx1: 3, idx2: 4 }],
            }],
        )
        .unwrap();
        let mb = std::fs::read(&q).unwrap();
        for cut in 0..mb.len() {
            std::fs::write(&q, &mb[..cut]).unwrap();
            assert!(read_matches(&q).is_err());
        }
    }

    #[test]
    fn verified_pairs_round_trip_exactly_and_corrupt_ones_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let q = dir.path().join("verified.bin");
        let f = nalgebra::Matrix3::new(
            1e-7,
            -2.5e-5,
            0.013,
            3.1e-5,
            1.0 / 3.0,
            -0.7,
            -0.011,
            0.69,
            1.0,
        );
        let pairs = vec![
            VerifiedPair {
                matches: PairMatches {
                    view1: 1,
                    view2: 2,
                    matches: vec![Match { idx1: 3, idx2: 4 }, Match { idx1: 5, idx2: 0 }],
                },
                fundamental: Some(f),
            },
            VerifiedPair {
                matches: PairMatches {
                    view1: 2,
                    view2: 3,
                    matches: vec![],
                },
                fundamental: None,
            },
        ];
        write_verified(&q, &pairs).unwrap();
        assert_eq!(read_verified(&q).unwrap(), pairs, "bit-exact");
        // A matches file is not a verified-matches file.
        let m = dir.path().join("m.bin");
        write_matches(&m, &[pairs[0].matches.clone()]).unwrap();
        assert!(read_verified(&m)
            .unwrap_err()
            .to_string()
            .contains("not an sfm verified matches file"));
        let bytes = std::fs::read(&q).unwrap();
        for cut in 0..bytes.len() {
            std::fs::write(&q, &bytes[..cut]).unwrap();
            let err = read_verified(&q).unwrap_err().to_string();
            assert!(err.contains("verified.bin"), "{err}");
        }
        // The flag after the first pair's two matches: header 16, pair header 12, matches 16.
        let mut flag = bytes.clone();
        flag[44..48].copy_from_slice(&7u32.to_le_bytes());
        std::fs::write(&q, &flag).unwrap();
        let err = read_verified(&q).unwrap_err().to_string();
        assert!(
            err.contains("pair (1, 2)") && err.contains("flag 7"),
            "{err}"
        );
        let mut trailing = bytes;
        trailing.push(0);
        std::fs::write(&q, &trailing).unwrap();
        assert!(read_verified(&q)
            .unwrap_err()
            .to_string()
            .contains("trailing"));
    }
}
