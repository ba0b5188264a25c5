//! Putative descriptor matching: nearest neighbour by descriptor angle with Lowe's ratio test (IJCV 2004,
//! §7.1) and a mutual (cross) check, as in COLMAP's `SiftMatchingOptions`. Similarities are computed as
//! blocked matrix products (nalgebra, which calls matrixmultiply's vectorised sgemm), in parallel over blocks.
//! Guided matching restricts candidates to an epipolar band given a fundamental matrix and computes only
//! their similarities.

use std::collections::HashSet;

use nalgebra::{DMatrix, Matrix3, Vector3};
use rayon::prelude::*;
use sfm_core::{Descriptors, Keypoint, Match};

/// Matching options (COLMAP defaults).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchOptions {
    /// Maximum ratio of the best to the second-best descriptor angle (default 0.8).
    pub max_ratio: f32,
    /// Maximum descriptor angle of a match, radians (default 0.7).
    pub max_distance: f32,
    /// Keep only mutual nearest neighbours (default true).
    pub cross_check: bool,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            max_ratio: 0.8,
            max_distance: 0.7,
            cross_check: true,
        }
    }
}

const BLOCK: usize = 256;

/// Which keypoints of each image describe the same point ([`crate::affine::same_points`]: per keypoint,
/// the index of the one that stands for its point). The ratio test then compares a match with the
/// nearest *other* point, the mutual check compares points, and matches name the standing keypoints
/// (one match per pair of points, the most similar).
#[derive(Clone, Copy, Debug)]
pub struct SamePoints<'a> {
    /// Of the first image.
    pub first: &'a [u32],
    /// Of the second image.
    pub second: &'a [u32],
}

/// Unit-norm f32 copies of the descriptors, row-major.
fn normalized(d: &Descriptors) -> Vec<f32> {
    let mut out = Vec::with_capacity(d.data.len());
    for i in 0..d.len() {
        let row = d.row(i);
        let n = row
            .iter()
            .map(|&v| f32::from(v).powi(2))
            .sum::<f32>()
            .sqrt()
            .max(1e-6);
        out.extend(row.iter().map(|&v| f32::from(v) / n));
    }
    out
}

struct Best {
    /// Per query row: (best index, best similarity, second-best similarity).
    rows: Vec<(u32, f32, f32)>,
    /// Per train row: (best query index, similarity).
    cols: Vec<(u32, f32)>,
}

/// The candidates guided matching allows: keypoint j of image 2 within `max_px` of the epipolar line of
/// keypoint i of image 1 (lines normalised so that `a x + b y + c` is the distance in pixels).
struct EpipolarBand {
    lines: Vec<[f32; 3]>,
    x2: Vec<f32>,
    y2: Vec<f32>,
    max_px: f32,
}

impl EpipolarBand {
    /// Appends to `out` the candidates of query `i`: the keypoints of image 2 within the band.
    fn candidates(&self, i: usize, out: &mut Vec<u32>) {
        let [a, b, c] = self.lines[i];
        out.extend(
            self.x2
                .iter()
                .zip(&self.y2)
                .enumerate()
                .filter(|(_, (&x, &y))| (a * x + b * y + c).abs() <= self.max_px)
                .map(|(j, _)| j as u32),
        );
    }
}

/// The keypoints of each point of image 2 (`same_in_b`), to leave out of the second-best search together;
/// empty without points.
fn point_members(same_in_b: Option<&[u32]>, nb: usize) -> Vec<Vec<u32>> {
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); if same_in_b.is_some() { nb } else { 0 }];
    if let Some(same) = same_in_b {
        for (j, &p) in same.iter().enumerate() {
            members[p as usize].push(j as u32);
        }
    }
    members
}

/// [`Best`] over `na` queries and `nb` train rows, from `block(start, m)` (the `m` queries from `start`)
/// run in parallel over blocks of [`BLOCK`] queries; rows in query order, column bests merged.
fn in_blocks(na: usize, nb: usize, block: impl Fn(usize, usize) -> Best + Sync) -> Best {
    let blocks: Vec<Best> = (0..na.div_ceil(BLOCK))
        .into_par_iter()
        .map(|blk| {
            let start = blk * BLOCK;
            block(start, BLOCK.min(na - start))
        })
        .collect();
    let mut rows = Vec::with_capacity(na);
    let mut cols = vec![(u32::MAX, f32::NEG_INFINITY); nb];
    for b in blocks {
        rows.extend(b.rows);
        for (c, x) in cols.iter_mut().zip(b.cols) {
            if x.1 > c.1 {
                *c = x;
            }
        }
    }
    Best { rows, cols }
}

/// Like [`best_neighbours`], but among the candidates in the epipolar band only, whose similarities are
/// the only ones computed (a few per cent of all in a guided pair, so a plain dot product per candidate
/// beats the full matrix product).
fn banded_neighbours(
    a: &[f32],
    b: &[f32],
    dim: usize,
    band: &EpipolarBand,
    same_in_b: Option<&[u32]>,
) -> Best {
    let (na, nb) = (a.len() / dim, b.len() / dim);
    let members = point_members(same_in_b, nb);
    in_blocks(na, nb, |start, m| {
        let mut rows = Vec::with_capacity(m);
        let mut cols = vec![(u32::MAX, f32::NEG_INFINITY); nb];
        let mut cand = Vec::new();
        let mut sims: Vec<f32> = Vec::new();
        for i in start..start + m {
            cand.clear();
            band.candidates(i, &mut cand);
            let q = &a[i * dim..(i + 1) * dim];
            sims.clear();
            sims.extend(cand.iter().map(|&j| {
                let t = &b[j as usize * dim..(j as usize + 1) * dim];
                q.iter().zip(t).map(|(x, y)| x * y).sum::<f32>()
            }));
            // Best (first of equals, as the dense search), then the best of another point.
            let mut best = (u32::MAX, f32::NEG_INFINITY);
            for (&j, &s) in cand.iter().zip(&sims) {
                if s > best.1 {
                    best = (j, s);
                }
            }
            let mut second = f32::NEG_INFINITY;
            if best.0 != u32::MAX {
                let point: &[u32] = match same_in_b {
                    Some(same) => &members[same[best.0 as usize] as usize],
                    None => &[],
                };
                for (&j, &s) in cand.iter().zip(&sims) {
                    if j != best.0 && !point.contains(&j) && s > second {
                        second = s;
                    }
                }
            }
            for (&j, &s) in cand.iter().zip(&sims) {
                let c = &mut cols[j as usize];
                if s > c.1 {
                    *c = (i as u32, s);
                }
            }
            rows.push((best.0, best.1, second));
        }
        Best { rows, cols }
    })
}

/// For every row of `a`, the best and second-best similarities in `b` (the second-best of another point
/// with `same_in_b`), and for every row of `b` its best row of `a`.
fn best_neighbours(a: &[f32], b: &[f32], dim: usize, same_in_b: Option<&[u32]>) -> Best {
    let (na, nb) = (a.len() / dim, b.len() / dim);
    let bt = DMatrix::from_row_slice(nb, dim, b);
    let members = point_members(same_in_b, nb);
    in_blocks(na, nb, |start, m| {
        let ablk = DMatrix::from_column_slice(dim, m, &a[start * dim..(start + m) * dim]);
        let mut sim = &bt * &ablk; // nb x m, column i = similarities of query start + i
        let mut rows = Vec::with_capacity(m);
        let mut col_best = vec![f32::NEG_INFINITY; nb];
        let mut col_arg = vec![u32::MAX; nb];
        for i in 0..m {
            let mut col = sim.column_mut(i);
            let col = col.as_mut_slice();
            let best = max_of(col);
            let bi = col.iter().position(|&s| s == best);
            let second = match bi {
                Some(k) if best > f32::NEG_INFINITY => {
                    // The best point's keypoints (just the best without `same_in_b`) set aside.
                    let point: &[u32] = match same_in_b {
                        Some(same) => &members[same[k] as usize],
                        None => &[],
                    };
                    let kept: Vec<f32> = point.iter().map(|&j| col[j as usize]).collect();
                    let best_kept = col[k];
                    col[k] = f32::NEG_INFINITY;
                    for &j in point {
                        col[j as usize] = f32::NEG_INFINITY;
                    }
                    let second = max_of(col);
                    for (&j, &v) in point.iter().zip(&kept) {
                        col[j as usize] = v;
                    }
                    col[k] = best_kept;
                    second
                }
                _ => f32::NEG_INFINITY,
            };
            let q = (start + i) as u32;
            for ((cb, ca), &s) in col_best.iter_mut().zip(col_arg.iter_mut()).zip(col.iter()) {
                let better = s > *cb;
                *cb = if better { s } else { *cb };
                *ca = if better { q } else { *ca };
            }
            let bi = if best > f32::NEG_INFINITY {
                bi.map_or(u32::MAX, |k| k as u32)
            } else {
                u32::MAX
            };
            rows.push((bi, best, second));
        }
        let cols = col_arg.into_iter().zip(col_best).collect();
        Best { rows, cols }
    })
}

/// Maximum of a slice, in 16 independent lanes so the loop vectorises.
fn max_of(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let mut chunks = v.chunks_exact(16);
    for c in &mut chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a = if x > *a { x } else { *a };
        }
    }
    let mut m = acc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for &x in chunks.remainder() {
        m = if x > m { x } else { m };
    }
    m
}

fn angle(similarity: f32) -> f32 {
    similarity.clamp(-1.0, 1.0).acos()
}

fn select(best: &Best, o: &MatchOptions, same: Option<SamePoints>) -> Vec<Match> {
    let point1 = |i: u32| same.map_or(i, |s| s.first[i as usize]);
    let point2 = |j: u32| same.map_or(j, |s| s.second[j as usize]);
    let matches = best
        .rows
        .iter()
        .enumerate()
        .filter_map(|(i, &(j, s1, s2))| {
            if j == u32::MAX {
                return None;
            }
            let (d1, d2) = (angle(s1), angle(s2));
            if d1 > o.max_distance || d1 >= o.max_ratio * d2 {
                return None;
            }
            let back = best.cols[j as usize].0;
            if o.cross_check && (back == u32::MAX || point1(back) != point1(i as u32)) {
                return None;
            }
            Some((point1(i as u32), point2(j), s1))
        });
    if same.is_none() {
        return matches
            .map(|(idx1, idx2, _)| Match { idx1, idx2 })
            .collect();
    }
    // One match per point of either image: the most similar.
    let mut all: Vec<(u32, u32, f32)> = matches.collect();
    all.sort_by(|a, b| b.2.total_cmp(&a.2).then((a.0, a.1).cmp(&(b.0, b.1))));
    let (mut used1, mut used2) = (HashSet::new(), HashSet::new());
    let mut out: Vec<Match> = all
        .into_iter()
        .filter(|&(p, q, _)| {
            let free = !used1.contains(&p) && !used2.contains(&q);
            if free {
                used1.insert(p);
                used2.insert(q);
            }
            free
        })
        .map(|(idx1, idx2, _)| Match { idx1, idx2 })
        .collect();
    out.sort_by_key(|m| (m.idx1, m.idx2));
    out
}

/// Putative matches between two descriptor sets.
pub fn match_descriptors(
    a: &Descriptors,
    b: &Descriptors,
    same: Option<SamePoints>,
    options: &MatchOptions,
) -> Vec<Match> {
    if a.is_empty() || b.is_empty() || a.dim != b.dim || !same_fits(same, a, b) {
        return Vec::new();
    }
    let (na, nb) = (normalized(a), normalized(b));
    let best = best_neighbours(&na, &nb, a.dim, same.map(|s| s.second));
    select(&best, options, same)
}

/// Whether `same` has one entry per descriptor, each naming a keypoint of its image.
fn same_fits(same: Option<SamePoints>, a: &Descriptors, b: &Descriptors) -> bool {
    let fits = |s: &[u32], n: usize| s.len() == n && s.iter().all(|&p| (p as usize) < n);
    same.is_none_or(|s| fits(s.first, a.len()) && fits(s.second, b.len()))
}

/// Guided matching: like [`match_descriptors`], but a candidate pair is considered only if keypoint 2 lies
/// within `max_epipolar_error_px` of the epipolar line `F x1` (F maps image-1 pixels to image-2 lines).
pub fn match_guided(
    keypoints1: &[Keypoint],
    a: &Descriptors,
    keypoints2: &[Keypoint],
    b: &Descriptors,
    (fundamental, max_epipolar_error_px): (&Matrix3<f64>, f64),
    same: Option<SamePoints>,
    options: &MatchOptions,
) -> Vec<Match> {
    if a.is_empty() || b.is_empty() || a.dim != b.dim || !same_fits(same, a, b) {
        return Vec::new();
    }
    let lines: Vec<Vector3<f64>> = keypoints1
        .iter()
        .map(|k| {
            let l = fundamental * Vector3::new(f64::from(k.x), f64::from(k.y), 1.0);
            l / l.x.hypot(l.y).max(1e-12)
        })
        .collect();
    let band = EpipolarBand {
        lines: lines
            .iter()
            .map(|l| [l.x as f32, l.y as f32, l.z as f32])
            .collect(),
        x2: keypoints2.iter().map(|k| k.x).collect(),
        y2: keypoints2.iter().map(|k| k.y).collect(),
        max_px: max_epipolar_error_px as f32,
    };
    let (na, nb) = (normalized(a), normalized(b));
    let best = banded_neighbours(&na, &nb, a.dim, &band, same.map(|s| s.second));
    select(&best, options, same)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::rng::Rng;

    fn random_descriptors(n: usize, rng: &mut Rng) -> Descriptors {
        Descriptors::new(128, (0..n * 128).map(|_| rng.below(256) as u8).collect()).unwrap()
    }

    fn perturbed(d: &Descriptors, order: &[usize], noise: i32, rng: &mut Rng) -> Descriptors {
        let mut data = Vec::new();
        for &i in order {
            data.extend(d.row(i).iter().map(|&v| {
                (i32::from(v) + rng.below((2 * noise + 1) as usize) as i32 - noise).clamp(0, 255)
                    as u8
            }));
        }
        Descriptors::new(128, data).unwrap()
    }

    #[test]
    fn recovers_a_permutation_and_rejects_unrelated() {
        let mut rng = Rng::new(1);
        let a = random_descriptors(3000, &mut rng);
        let order = rng.sample_indices(3000, 3000);
        let b = perturbed(&a, &order, 20, &mut rng);
        let m = match_descriptors(&a, &b, None, &MatchOptions::default());
        let correct = m
            .iter()
            .filter(|m| order[m.idx2 as usize] == m.idx1 as usize)
            .count();
        assert!(
            correct > 2900 && correct == m.len(),
            "{correct} of {}",
            m.len()
        );
        let unrelated = random_descriptors(500, &mut rng);
        // Random descriptors are all about equally far: the ratio test rejects almost everything.
        let m2 = match_descriptors(&a, &unrelated, None, &MatchOptions::default());
        assert!(m2.len() < 15, "{}", m2.len());
    }

    #[test]
    fn a_point_described_twice_is_matched_once_by_its_first_keypoint() {
        // Image 2 describes every point twice (as the simulated tilt does: originals, then a near copy).
        let mut rng = Rng::new(3);
        let a = random_descriptors(400, &mut rng);
        let order = rng.sample_indices(400, 400);
        let b1 = perturbed(&a, &order, 20, &mut rng);
        let b2 = perturbed(&b1, &(0..400).collect::<Vec<_>>(), 3, &mut rng);
        let b = Descriptors::new(128, [b1.data.clone(), b2.data].concat()).unwrap();
        let same_a: Vec<u32> = (0..400).collect();
        let same_b: Vec<u32> = (0..800).map(|j| j % 400).collect();
        let correct = |m: &[Match]| {
            m.iter()
                .filter(|m| order[m.idx2 as usize % 400] == m.idx1 as usize)
                .count()
        };
        // Without knowing, the copy is the second-nearest neighbour and the ratio test drops nearly all.
        let plain = match_descriptors(&a, &b, None, &MatchOptions::default());
        assert!(plain.len() < 40, "{}", plain.len());
        let same = SamePoints {
            first: &same_a,
            second: &same_b,
        };
        let m = match_descriptors(&a, &b, Some(same), &MatchOptions::default());
        assert!(
            m.len() > 390 && correct(&m) == m.len(),
            "{} of {}",
            correct(&m),
            m.len()
        );
        assert!(
            m.iter().all(|m| m.idx2 < 400),
            "matches name the first keypoint"
        );
        // Swapped, the duplicates are on the query side: still one match per point.
        let swapped = SamePoints {
            first: &same_b,
            second: &same_a,
        };
        let m = match_descriptors(&b, &a, Some(swapped), &MatchOptions::default());
        assert!(
            m.len() > 390 && m.iter().all(|m| m.idx1 < 400),
            "{}",
            m.len()
        );
        let mut firsts: Vec<u32> = m.iter().map(|m| m.idx1).collect();
        firsts.dedup();
        assert_eq!(firsts.len(), m.len());
        // A mismatched length or an index out of range is no match rather than a panic.
        let short = SamePoints {
            first: &same_a[..10],
            second: &same_b,
        };
        assert!(match_descriptors(&a, &b, Some(short), &MatchOptions::default()).is_empty());
        let out_of_range: Vec<u32> = (0..800).map(|j| j + 1).collect();
        let bad = SamePoints {
            first: &same_a,
            second: &out_of_range,
        };
        assert!(match_descriptors(&a, &b, Some(bad), &MatchOptions::default()).is_empty());
    }

    #[test]
    fn guided_matching_respects_the_epipolar_band() {
        let mut rng = Rng::new(2);
        let a = random_descriptors(50, &mut rng);
        let order: Vec<usize> = (0..50).collect();
        let b = perturbed(&a, &order, 5, &mut rng);
        let kp = |x: f32, y: f32| Keypoint {
            x,
            y,
            scale: 1.0,
            orientation: 0.0,
        };
        let k1: Vec<Keypoint> = (0..50).map(|i| kp(10.0 + i as f32, 5.0)).collect();
        // Pure horizontal translation: epipolar lines are rows (F = [t]x with t = (1, 0, 0)).
        let f = Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        let mut k2: Vec<Keypoint> = (0..50).map(|i| kp(30.0 + i as f32, 5.0)).collect();
        for k in k2.iter_mut().skip(25) {
            k.y = 50.0; // off the epipolar line
        }
        let m = match_guided(&k1, &a, &k2, &b, (&f, 2.0), None, &MatchOptions::default());
        assert_eq!(m.len(), 25);
        assert!(m.iter().all(|m| m.idx1 == m.idx2 && m.idx2 < 25));
    }
}

#[cfg(test)]
mod rendered_tests {
    use crate::sift::{sift, SiftOptions};
    use crate::test_support::{pair_quality, rendered_room_pair};

    #[test]
    fn matching_a_rendered_pair_recovers_true_correspondences() {
        let (a, b) = rendered_room_pair();
        let (fa, fb) = (
            sift(&a.image, &SiftOptions::default()),
            sift(&b.image, &SiftOptions::default()),
        );
        let q = pair_quality(&a, &b, &fa, &fb, None);
        let precision = q.correct as f64 / q.known.max(1) as f64;
        assert!(
            q.correct > 300,
            "{} correct of {} matches",
            q.correct,
            q.matches
        );
        assert!(
            precision > 0.9,
            "precision {precision} ({}/{})",
            q.correct,
            q.known
        );
    }
}
