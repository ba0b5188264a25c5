//! Shared pieces of the normalized direct linear transforms (the eight-point algorithm for F and E, the
//! homography DLT; Hartley and Zisserman, *Multiple View Geometry*, 2nd ed., §4.4 and §11.1): Hartley's
//! normalisation and the null vector of a system with nine unknowns. A minimal system (eight equations) is
//! solved by Gaussian elimination with full pivoting, which RANSAC calls tens of thousands of times per
//! pair; a larger one, a least-squares fit, by the singular vector of the smallest singular value.

use nalgebra::{DMatrix, Matrix3, Point2};

/// Hartley normalisation: translate to the centroid, scale so the mean distance is sqrt(2).
pub(crate) fn normalization(points: &[Point2<f64>]) -> Matrix3<f64> {
    let n = points.len().max(1) as f64;
    let (cx, cy) = points
        .iter()
        .fold((0.0, 0.0), |a, p| (a.0 + p.x, a.1 + p.y));
    let (cx, cy) = (cx / n, cy / n);
    let mean_dist = points
        .iter()
        .map(|p| (p.x - cx).hypot(p.y - cy))
        .sum::<f64>()
        / n;
    let s = if mean_dist > 1e-12 {
        std::f64::consts::SQRT_2 / mean_dist
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0)
}

/// A unit vector `x` with `A x = 0` for the rows of `A` (nine columns): for eight independent rows the
/// exact null vector, otherwise the least-squares one (for a rank-deficient minimal system, such as eight
/// exact correspondences of a pure rotation, one vector of its null space).
pub(crate) fn null_vector_9(rows: &[[f64; 9]]) -> Option<[f64; 9]> {
    <&[[f64; 9]; 8]>::try_from(rows)
        .ok()
        .and_then(null_vector_8x9)
        .or_else(|| least_squares_null_vector(rows))
}

/// The null vector of eight equations in nine unknowns, by Gaussian elimination with full pivoting; `None`
/// when they have rank below eight or are not finite.
fn null_vector_8x9(rows: &[[f64; 9]; 8]) -> Option<[f64; 9]> {
    let mut a = *rows;
    let largest = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    if !largest.is_finite() || largest == 0.0 {
        return None;
    }
    // cols[k] is the pivot column of row k; cols[8] is left free.
    let mut cols = [0usize, 1, 2, 3, 4, 5, 6, 7, 8];
    for k in 0..8 {
        let (mut pr, mut pc, mut pv) = (k, k, 0.0);
        for (r, row) in a.iter().enumerate().skip(k) {
            for (ci, &c) in cols.iter().enumerate().skip(k) {
                if row[c].abs() > pv {
                    (pr, pc, pv) = (r, ci, row[c].abs());
                }
            }
        }
        if pv <= 1e-12 * largest {
            return None;
        }
        a.swap(k, pr);
        cols.swap(k, pc);
        let (pivot_row, below) = a.split_at_mut(k + 1);
        let pivot = &pivot_row[k];
        let p = cols[k];
        for row in below {
            let f = row[p] / pivot[p];
            if f != 0.0 {
                for (v, &pv) in row.iter_mut().zip(pivot.iter()) {
                    *v -= f * pv;
                }
            }
        }
    }
    let mut x = [0.0; 9];
    x[cols[8]] = 1.0;
    for k in (0..8).rev() {
        let row = &a[k];
        let s: f64 = cols[k + 1..].iter().map(|&c| row[c] * x[c]).sum();
        x[cols[k]] = -s / row[cols[k]];
    }
    let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    (norm.is_finite() && norm > 0.0).then(|| x.map(|v| v / norm))
}

/// The right singular vector of the smallest singular value (the matrix padded to nine rows so the SVD
/// is full).
fn least_squares_null_vector(rows: &[[f64; 9]]) -> Option<[f64; 9]> {
    let m = rows.len().max(9);
    let mut a = DMatrix::<f64>::zeros(m, 9);
    for (i, r) in rows.iter().enumerate() {
        for (j, v) in r.iter().enumerate() {
            a[(i, j)] = *v;
        }
    }
    let svd = a.svd(false, true);
    let vt = svd.v_t?;
    let (k, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut out = [0.0; 9];
    for (j, o) in out.iter_mut().enumerate() {
        *o = vt[(k, j)];
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::rng::Rng;

    fn random_rows(rng: &mut Rng, n: usize) -> Vec<[f64; 9]> {
        (0..n)
            .map(|_| std::array::from_fn(|_| rng.range(-1.0, 1.0)))
            .collect()
    }

    fn residual(rows: &[[f64; 9]], x: &[f64; 9]) -> f64 {
        rows.iter()
            .map(|r| r.iter().zip(x).map(|(a, b)| a * b).sum::<f64>().abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn the_minimal_null_vector_is_exact_and_agrees_with_the_svd() {
        let mut rng = Rng::new(3);
        for _ in 0..200 {
            let rows = random_rows(&mut rng, 8);
            let x = null_vector_9(&rows).unwrap();
            assert!(residual(&rows, &x) < 1e-12, "{}", residual(&rows, &x));
            let y = least_squares_null_vector(&rows).unwrap();
            // The same line: |x . y| = 1 for unit vectors.
            let dot: f64 = x.iter().zip(&y).map(|(a, b)| a * b).sum();
            assert!((dot.abs() - 1.0).abs() < 1e-9, "{dot}");
        }
    }

    #[test]
    fn a_rank_deficient_minimal_system_falls_back_to_the_svd() {
        let mut rng = Rng::new(4);
        let mut rows = random_rows(&mut rng, 8);
        rows[7] = rows[2].map(|v| 2.0 * v);
        assert!(null_vector_8x9(rows.as_slice().try_into().unwrap()).is_none());
        let x = null_vector_9(&rows).unwrap();
        assert!(
            residual(&rows, &x) < 1e-12,
            "a vector of the 2-D null space"
        );
        assert!(null_vector_8x9(&[[0.0; 9]; 8]).is_none());
        let mut nan = random_rows(&mut rng, 8);
        nan[0][0] = f64::NAN;
        assert!(null_vector_8x9(nan.as_slice().try_into().unwrap()).is_none());
    }

    #[test]
    fn more_rows_give_the_least_squares_null_vector() {
        let mut rng = Rng::new(5);
        let truth: [f64; 9] = std::array::from_fn(|i| (i as f64 - 4.0) / 7.0);
        let norm = truth.iter().map(|v| v * v).sum::<f64>().sqrt();
        // Rows orthogonal to `truth` plus a little noise.
        let rows: Vec<[f64; 9]> = random_rows(&mut rng, 30)
            .into_iter()
            .map(|r| {
                let d: f64 = r.iter().zip(&truth).map(|(a, b)| a * b).sum::<f64>() / (norm * norm);
                std::array::from_fn(|i| r[i] - d * truth[i] + rng.range(-1e-6, 1e-6))
            })
            .collect();
        let x = null_vector_9(&rows).unwrap();
        let dot: f64 = x.iter().zip(&truth).map(|(a, b)| a * b).sum::<f64>() / norm;
        assert!((dot.abs() - 1.0).abs() < 1e-9, "{dot}");
    }
}
