//! The five-point essential matrix (Nistér, "An efficient solution to the five-point relative pose
//! problem", PAMI 2004, in the Gröbner-basis form of Stewénius, Engels and Nistér, "Recent developments
//! on direct relative orientation", ISPRS 2006): the essential matrices consistent with five
//! correspondences, up to ten. RANSAC then needs ~150 samples at 50 % inliers against ~1,200 for the
//! eight-point algorithm's eight.
//!
//! The five epipolar constraints leave E in a 4-dimensional null space, E = xX + yY + zZ + W. The cubic
//! constraints det E = 0 and 2EEᵀE − tr(EEᵀ)E = 0 are ten equations in the twenty monomials of degree ≤ 3
//! in (x, y, z); eliminating the ten cubic ones leaves each as a combination of the ten others, which
//! gives the matrix of multiplication by x on that basis. Its real eigenvectors are the solutions.

use nalgebra::{Matrix3, Point2, SMatrix, SVector};

/// The twenty monomials xᵃyᵇzᶜ of degree ≤ 3: the ten cubic ones first, then the basis of the quotient
/// ring (x², xy, xz, y², yz, z², x, y, z, 1).
const MONOMIALS: [(u8, u8, u8); 20] = [
    (3, 0, 0),
    (2, 1, 0),
    (2, 0, 1),
    (1, 2, 0),
    (1, 1, 1),
    (1, 0, 2),
    (0, 3, 0),
    (0, 2, 1),
    (0, 1, 2),
    (0, 0, 3),
    (2, 0, 0),
    (1, 1, 0),
    (1, 0, 1),
    (0, 2, 0),
    (0, 1, 1),
    (0, 0, 2),
    (1, 0, 0),
    (0, 1, 0),
    (0, 0, 1),
    (0, 0, 0),
];

/// `PRODUCT[i][j]`: the index of monomial i times monomial j, or [`NONE`] above degree 3.
const PRODUCT: [[u8; 20]; 20] = product_table();
const NONE: u8 = u8::MAX;

const fn product_table() -> [[u8; 20]; 20] {
    let mut table = [[NONE; 20]; 20];
    let mut i = 0;
    while i < 20 {
        let mut j = 0;
        while j < 20 {
            let (a, b) = (MONOMIALS[i], MONOMIALS[j]);
            let e = (a.0 + b.0, a.1 + b.1, a.2 + b.2);
            let mut k = 0;
            while k < 20 {
                let m = MONOMIALS[k];
                if m.0 == e.0 && m.1 == e.1 && m.2 == e.2 {
                    table[i][j] = k as u8;
                }
                k += 1;
            }
            j += 1;
        }
        i += 1;
    }
    table
}

/// A polynomial of degree ≤ 3 in (x, y, z), by [`MONOMIALS`].
#[derive(Clone, Copy, Debug)]
struct Poly([f64; 20]);

impl Poly {
    fn zero() -> Self {
        Self([0.0; 20])
    }

    /// `a x + b y + c z + d`.
    fn linear(a: f64, b: f64, c: f64, d: f64) -> Self {
        let mut p = Self::zero();
        p.0[16] = a;
        p.0[17] = b;
        p.0[18] = c;
        p.0[19] = d;
        p
    }

    /// The product, terms above degree 3 dropped (the constraints never form them).
    fn mul(&self, other: &Self) -> Self {
        let mut out = Self::zero();
        for (i, &a) in self.0.iter().enumerate() {
            if a == 0.0 {
                continue;
            }
            for (j, &b) in other.0.iter().enumerate() {
                if b == 0.0 {
                    continue;
                }
                let k = PRODUCT[i][j];
                if k != NONE {
                    out.0[usize::from(k)] += a * b;
                }
            }
        }
        out
    }

    fn add(&self, other: &Self) -> Self {
        let mut out = *self;
        out.0.iter_mut().zip(&other.0).for_each(|(a, b)| *a += b);
        out
    }

    fn scale(&self, s: f64) -> Self {
        let mut out = *self;
        out.0.iter_mut().for_each(|a| *a *= s);
        out
    }
}

/// The essential matrices (`x2ᵀ E x1 = 0`, unit Frobenius norm) consistent with five correspondences of
/// normalised image points; empty for a degenerate sample.
pub fn essential_five_point(x1: &[Point2<f64>], x2: &[Point2<f64>]) -> Vec<Matrix3<f64>> {
    if x1.len() != 5 || x2.len() != 5 {
        return Vec::new();
    }
    let Some(basis) = null_space(x1, x2) else {
        return Vec::new();
    };
    let e = |i: usize, j: usize| {
        let k = 3 * i + j;
        Poly::linear(basis[0][k], basis[1][k], basis[2][k], basis[3][k])
    };
    let m: [[Poly; 3]; 3] = [0, 1, 2].map(|i| [0, 1, 2].map(|j| e(i, j)));
    let Some(action) = action_matrix(&constraints(&m)) else {
        return Vec::new();
    };
    solutions(&action)
        .into_iter()
        .map(|(x, y, z)| {
            let v = basis[0] * x + basis[1] * y + basis[2] * z + basis[3];
            let e = Matrix3::from_row_slice(v.as_slice());
            e / e.norm()
        })
        .collect()
}

/// X, Y, Z, W: a basis of the vectors (E row-major) that the five epipolar constraints leave, by
/// Gauss-Jordan elimination with full pivoting; `None` when the constraints are not independent.
fn null_space(x1: &[Point2<f64>], x2: &[Point2<f64>]) -> Option<[SVector<f64, 9>; 4]> {
    let mut q = SMatrix::<f64, 5, 9>::zeros();
    for (r, (a, b)) in x1.iter().zip(x2).enumerate() {
        let (p, s) = ([a.x, a.y, 1.0], [b.x, b.y, 1.0]);
        for i in 0..3 {
            for j in 0..3 {
                q[(r, 3 * i + j)] = s[i] * p[j];
            }
        }
    }
    let scale = q.amax();
    let mut cols: [usize; 9] = [0, 1, 2, 3, 4, 5, 6, 7, 8];
    for k in 0..5 {
        let (mut pr, mut pc, mut best) = (k, k, 0.0);
        for r in k..5 {
            for c in k..9 {
                if q[(r, c)].abs() > best {
                    (pr, pc, best) = (r, c, q[(r, c)].abs());
                }
            }
        }
        // (NaN entries fail this too.)
        if best.is_nan() || best <= 1e-9 * scale {
            return None;
        }
        q.swap_rows(k, pr);
        q.swap_columns(k, pc);
        cols.swap(k, pc);
        let pivot = q[(k, k)];
        for c in 0..9 {
            q[(k, c)] /= pivot;
        }
        for r in 0..5 {
            if r != k {
                let f = q[(r, k)];
                if f != 0.0 {
                    for c in 0..9 {
                        q[(r, c)] -= f * q[(k, c)];
                    }
                }
            }
        }
    }
    // [I | A] in the permuted columns: the free column f gives the vector −A[:, f] on the pivots, 1 at f.
    Some([0, 1, 2, 3].map(|f| {
        let mut v = SVector::<f64, 9>::zeros();
        for r in 0..5 {
            v[cols[r]] = -q[(r, 5 + f)];
        }
        v[cols[5 + f]] = 1.0;
        v
    }))
}

/// The ten cubic constraints: det E, then the nine entries of 2EEᵀE − tr(EEᵀ)E.
fn constraints(e: &[[Poly; 3]; 3]) -> [Poly; 10] {
    let det = e[0][0]
        .mul(
            &e[1][1]
                .mul(&e[2][2])
                .add(&e[1][2].mul(&e[2][1]).scale(-1.0)),
        )
        .add(
            &e[0][1]
                .mul(
                    &e[1][0]
                        .mul(&e[2][2])
                        .add(&e[1][2].mul(&e[2][0]).scale(-1.0)),
                )
                .scale(-1.0),
        )
        .add(
            &e[0][2].mul(
                &e[1][0]
                    .mul(&e[2][1])
                    .add(&e[1][1].mul(&e[2][0]).scale(-1.0)),
            ),
        );
    let mut eet = [[Poly::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            eet[i][j] = (0..3).fold(Poly::zero(), |acc, k| acc.add(&e[i][k].mul(&e[j][k])));
        }
    }
    let trace = eet[0][0].add(&eet[1][1]).add(&eet[2][2]);
    let mut out = [Poly::zero(); 10];
    out[0] = det;
    for i in 0..3 {
        for j in 0..3 {
            let mut eete = Poly::zero();
            for k in 0..3 {
                eete = eete.add(&eet[i][k].mul(&e[k][j]));
            }
            out[1 + 3 * i + j] = eete.scale(2.0).add(&trace.mul(&e[i][j]).scale(-1.0));
        }
    }
    out
}

/// The matrix of multiplication by x on the basis (x², xy, xz, y², yz, z², x, y, z, 1): each cubic
/// monomial is eliminated into the basis (the constraints' cubic block inverted); `None` when that block
/// is singular.
fn action_matrix(constraints: &[Poly; 10]) -> Option<SMatrix<f64, 10, 10>> {
    let cubic = SMatrix::<f64, 10, 10>::from_fn(|r, c| constraints[r].0[c]);
    let rest = SMatrix::<f64, 10, 10>::from_fn(|r, c| constraints[r].0[10 + c]);
    // cubic · m + rest · b = 0 for the cubic monomials m and the basis b: m = −G b.
    let g = cubic.lu().solve(&rest)?;
    if !g.iter().all(|v| v.is_finite()) {
        return None;
    }
    let mut action = SMatrix::<f64, 10, 10>::zeros();
    // x times each basis monomial: a cubic one (by its index among the cubic monomials), or a basis one.
    let times_x: [Result<usize, usize>; 10] = [
        Ok(0),  // x·x² = x³
        Ok(1),  // x·xy = x²y
        Ok(2),  // x·xz = x²z
        Ok(3),  // x·y² = xy²
        Ok(4),  // x·yz = xyz
        Ok(5),  // x·z² = xz²
        Err(0), // x·x = x²
        Err(1), // x·y = xy
        Err(2), // x·z = xz
        Err(6), // x·1 = x
    ];
    for (row, t) in times_x.iter().enumerate() {
        match *t {
            Ok(c) => action.set_row(row, &(-g.row(c))),
            Err(b) => action[(row, b)] = 1.0,
        }
    }
    Some(action)
}

/// (x, y, z) of every real eigenvector of the action matrix, read from its x, y, z and 1 entries.
fn solutions(action: &SMatrix<f64, 10, 10>) -> Vec<(f64, f64, f64)> {
    let mut out = Vec::new();
    if !action.iter().all(|v| v.is_finite()) {
        return out;
    }
    // Bounded: an ill-conditioned action matrix can keep the QR iteration from converging.
    let Some(schur) = nalgebra::Schur::try_new(*action, 1e-12, 500) else {
        return out;
    };
    for lambda in schur.complex_eigenvalues().iter() {
        if lambda.im.abs() > 1e-8 * (1.0 + lambda.re.abs()) {
            continue;
        }
        // Inverse iteration from a shift just off the eigenvalue: two solves give the eigenvector.
        let shift = lambda.re + 1e-9 * (1.0 + lambda.re.abs());
        let lu = (action - SMatrix::<f64, 10, 10>::identity() * shift).lu();
        let mut v = SVector::<f64, 10>::repeat(1.0);
        for _ in 0..2 {
            let Some(w) = lu.solve(&v) else { break };
            let norm = w.norm();
            if !(norm.is_finite() && norm > 0.0) {
                break;
            }
            v = w / norm;
        }
        if v[9].abs() < 1e-12 {
            continue;
        }
        let (x, y, z) = (v[6] / v[9], v[7] / v[9], v[8] / v[9]);
        if x.is_finite() && y.is_finite() && z.is_finite() {
            out.push((x, y, z));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::essential::tests::two_view;

    fn essential_of(pose: &sfm_core::Rigid3) -> Matrix3<f64> {
        let e = pose.translation.cross_matrix() * pose.rotation_matrix();
        e / e.norm()
    }

    #[test]
    fn one_of_the_solutions_is_the_true_essential_matrix() {
        for seed in 0..20 {
            let (x1, x2, pose) = two_view(5, 0.0, seed);
            let truth = essential_of(&pose);
            let all = essential_five_point(&x1, &x2);
            assert!(
                !all.is_empty() && all.len() <= 10,
                "seed {seed}: {}",
                all.len()
            );
            let best = all
                .iter()
                .map(|e| (e - truth).norm().min((e + truth).norm()))
                .fold(f64::INFINITY, f64::min);
            assert!(best < 1e-6, "seed {seed}: closest solution {best} off");
            for e in &all {
                // Every solution fits the five points and is an essential matrix.
                for (a, b) in x1.iter().zip(&x2) {
                    let r = b.to_homogeneous().dot(&(e * a.to_homogeneous()));
                    assert!(r.abs() < 1e-8, "seed {seed}: epipolar residual {r}");
                }
                let s = e.singular_values();
                let mut s: Vec<f64> = s.iter().copied().collect();
                s.sort_by(f64::total_cmp);
                assert!(
                    s[0] < 1e-7 && (s[2] - s[1]).abs() < 1e-6,
                    "seed {seed}: {s:?}"
                );
            }
        }
    }

    #[test]
    fn ransac_with_five_points_needs_far_fewer_samples_than_with_eight() {
        use crate::essential::{ransac_essential, EssentialEstimator, EssentialSolver};
        use crate::ransac::RansacOptions;
        // 300 matches, 55 % of them random (f = 500 px, 0.5 px noise).
        let f = 500.0;
        let (x1, mut x2, pose) = two_view(300, 0.5 / f, 7);
        let mut rng = sfm_core::rng::Rng::new(8);
        for x in x2.iter_mut().take(165) {
            *x = Point2::new(rng.range(-0.6, 0.6), rng.range(-0.5, 0.5));
        }
        let truth = essential_of(&pose);
        let run = |solver| {
            ransac_essential(
                EssentialEstimator {
                    x1: &x1,
                    x2: &x2,
                    pixel_scale: f,
                },
                solver,
                &RansacOptions::default(),
            )
        };
        let (five, eight) = (
            run(EssentialSolver::FivePoint),
            run(EssentialSolver::EightPoint),
        );
        for r in [&five, &eight] {
            let e = r.model.unwrap();
            let e = e / e.norm();
            assert!((e - truth).norm().min((e + truth).norm()) < 0.02);
            assert!(r.num_inliers >= 130, "{}", r.num_inliers);
        }
        // At 45 % inliers: ~370 samples of five, ~7,500 of eight, for 99.9 % confidence.
        assert!(
            5 * five.iterations < eight.iterations,
            "{} vs {} iterations",
            five.iterations,
            eight.iterations
        );
    }

    #[test]
    fn a_degenerate_sample_gives_nothing() {
        let (mut x1, x2, _) = two_view(5, 0.0, 1);
        x1[1] = x1[0];
        x1[2] = x1[0];
        let mut x2 = x2;
        x2[1] = x2[0];
        x2[2] = x2[0];
        assert!(essential_five_point(&x1, &x2).is_empty());
        assert!(essential_five_point(&x1[..4], &x2[..4]).is_empty());
    }
}
