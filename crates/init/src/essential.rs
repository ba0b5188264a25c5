//! The normalized eight-point algorithm (Hartley, "In defense of the eight-point algorithm", PAMI 1997) for
//! the fundamental matrix, and for the essential matrix from calibrated (normalised) coordinates with its
//! singular values forced to (1, 1, 0) (Hartley and Zisserman, *Multiple View Geometry*, 2nd ed., §11.1 and
//! §9.6). Residuals are Sampson distances (H&Z eq. 11.9), in pixels for F and in normalised units for E.

use nalgebra::{Matrix3, Point2, Vector3};

use crate::dlt::{normalization, null_vector_9};
use crate::ransac::{ransac, Estimator, RansacOptions, RansacReport};

/// Fits a matrix M with x2^T M x1 = 0 to >= 8 correspondences, after Hartley normalisation; with
/// `rank2`, the normalised estimate's smallest singular value is set to zero (F; E gets its constraint
/// after denormalisation).
fn eight_point(
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
    weights: Option<&[f64]>,
    rank2: bool,
) -> Option<Matrix3<f64>> {
    if x1.len() < 8 || x1.len() != x2.len() {
        return None;
    }
    let (t1, t2) = (normalization(x1), normalization(x2));
    let rows: Vec<[f64; 9]> = x1
        .iter()
        .zip(x2)
        .enumerate()
        .map(|(i, (a, b))| {
            let p = t1 * Vector3::new(a.x, a.y, 1.0);
            let q = t2 * Vector3::new(b.x, b.y, 1.0);
            let w = weights.map_or(1.0, |w| w[i]);
            [
                q.x * p.x,
                q.x * p.y,
                q.x,
                q.y * p.x,
                q.y * p.y,
                q.y,
                p.x,
                p.y,
                1.0,
            ]
            .map(|v| v * w)
        })
        .collect();
    let f = null_vector_9(&rows)?;
    let m = Matrix3::new(f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8]);
    let constrained = if rank2 {
        let svd = m.svd(true, true);
        let (u, vt) = (svd.u?, svd.v_t?);
        let mut sv = svd.singular_values;
        let smallest = (0..3).min_by(|&a, &b| sv[a].total_cmp(&sv[b]))?;
        sv[smallest] = 0.0;
        u * Matrix3::from_diagonal(&sv) * vt
    } else {
        m
    };
    let out = t2.transpose() * constrained * t1;
    let norm = out.norm();
    (norm > 1e-15 && out.iter().all(|v| v.is_finite())).then(|| out / norm)
}

/// Fundamental matrix from >= 8 pixel correspondences (`x2^T F x1 = 0`), rank 2 enforced.
pub fn estimate_fundamental_matrix(x1: &[Point2<f64>], x2: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    let f = eight_point(x1, x2, None, true)?;
    Some(reweight(x1, x2, f, |w| eight_point(x1, x2, Some(w), true)))
}

/// Iteratively reweighted least squares: rows weighted by the inverse Sampson denominator of the current
/// estimate, so the algebraic fit approaches the Sampson-error minimum (Torr and Murray, IJCV 1997, §4).
/// Applied when there are more points than the minimal sample; keeps the estimate if a step fails.
fn reweight(
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
    mut m: Matrix3<f64>,
    fit: impl Fn(&[f64]) -> Option<Matrix3<f64>>,
) -> Matrix3<f64> {
    if x1.len() <= 8 {
        return m;
    }
    for _ in 0..4 {
        let w: Vec<f64> = x1
            .iter()
            .zip(x2)
            .map(|(a, b)| {
                let p = Vector3::new(a.x, a.y, 1.0);
                let q = Vector3::new(b.x, b.y, 1.0);
                let (mp, mtq) = (m * p, m.transpose() * q);
                let den = mp.x * mp.x + mp.y * mp.y + mtq.x * mtq.x + mtq.y * mtq.y;
                1.0 / den.max(1e-24).sqrt()
            })
            .collect();
        // Scale weights to mean 1 so the normalised system stays well conditioned.
        let mean = w.iter().sum::<f64>() / w.len() as f64;
        let w: Vec<f64> = w.iter().map(|v| v / mean).collect();
        match fit(&w) {
            Some(next) => m = next,
            None => break,
        }
    }
    m
}

/// Essential matrix from >= 8 correspondences in normalised camera coordinates (`x2^T E x1 = 0`), singular
/// values forced to (1, 1, 0) after denormalisation (the constraint holds in camera coordinates, not in
/// Hartley's normalised ones).
pub fn estimate_essential_matrix(x1: &[Point2<f64>], x2: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    essential_from(eight_point(x1, x2, None, false)?)
}

/// The nearest essential matrix: singular values (1, 1, 0).
fn essential_from(m: Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let sv = svd.singular_values;
    let smallest = (0..3).min_by(|&a, &b| sv[a].total_cmp(&sv[b]))?;
    let mut d = Vector3::new(1.0, 1.0, 1.0);
    d[smallest] = 0.0;
    Some(u * Matrix3::from_diagonal(&d) * vt)
}

/// Squared Sampson distance of a correspondence to the epipolar geometry `m` (F or E).
pub fn sampson_error_sq(m: &Matrix3<f64>, x1: &Point2<f64>, x2: &Point2<f64>) -> f64 {
    let p = Vector3::new(x1.x, x1.y, 1.0);
    let q = Vector3::new(x2.x, x2.y, 1.0);
    let mp = m * p;
    let mtq = m.transpose() * q;
    let num = q.dot(&mp);
    let den = mp.x * mp.x + mp.y * mp.y + mtq.x * mtq.x + mtq.y * mtq.y;
    if den <= 1e-300 {
        return f64::INFINITY;
    }
    num * num / den
}

/// RANSAC estimator of the fundamental matrix on pixel correspondences (residual: Sampson distance, px).
pub struct FundamentalEstimator<'a> {
    /// Points in image 1.
    pub x1: &'a [Point2<f64>],
    /// Corresponding points in image 2.
    pub x2: &'a [Point2<f64>],
}

impl Estimator for FundamentalEstimator<'_> {
    type Model = Matrix3<f64>;
    const MIN_SAMPLE_SIZE: usize = 8;
    fn len(&self) -> usize {
        self.x1.len()
    }
    fn fit(&self, sample: &[usize]) -> Vec<Matrix3<f64>> {
        let a: Vec<_> = sample.iter().map(|&i| self.x1[i]).collect();
        let b: Vec<_> = sample.iter().map(|&i| self.x2[i]).collect();
        estimate_fundamental_matrix(&a, &b).into_iter().collect()
    }
    fn residual_sq(&self, m: &Matrix3<f64>, i: usize) -> f64 {
        sampson_error_sq(m, &self.x1[i], &self.x2[i])
    }
}

/// RANSAC estimator of the essential matrix on normalised correspondences. `pixel_scale` (a focal length)
/// converts residuals to pixels so [`crate::ransac::RansacOptions::max_error`] stays in pixels.
pub struct EssentialEstimator<'a> {
    /// Normalised points in image 1.
    pub x1: &'a [Point2<f64>],
    /// Corresponding normalised points in image 2.
    pub x2: &'a [Point2<f64>],
    /// Focal length (px) that scales residuals to pixels.
    pub pixel_scale: f64,
}

impl Estimator for EssentialEstimator<'_> {
    type Model = Matrix3<f64>;
    const MIN_SAMPLE_SIZE: usize = 8;
    fn len(&self) -> usize {
        self.x1.len()
    }
    /// Minimal samples: the 8-point estimate. Larger (local optimisation): the 8-point estimate refined by
    /// Levenberg-Marquardt on the Sampson error ([`crate::relative_pose::refine_essential_matrix`]).
    fn fit(&self, sample: &[usize]) -> Vec<Matrix3<f64>> {
        let a: Vec<_> = sample.iter().map(|&i| self.x1[i]).collect();
        let b: Vec<_> = sample.iter().map(|&i| self.x2[i]).collect();
        let Some(e) = estimate_essential_matrix(&a, &b) else {
            return Vec::new();
        };
        if sample.len() > Self::MIN_SAMPLE_SIZE {
            vec![crate::relative_pose::refine_essential_matrix(
                &e, &a, &b, 20,
            )]
        } else {
            vec![e]
        }
    }
    fn residual_sq(&self, m: &Matrix3<f64>, i: usize) -> f64 {
        sampson_error_sq(m, &self.x1[i], &self.x2[i]) * self.pixel_scale * self.pixel_scale
    }
    fn refine(&self, model: &Matrix3<f64>, inliers: &[usize]) -> Vec<Matrix3<f64>> {
        let a: Vec<_> = inliers.iter().map(|&i| self.x1[i]).collect();
        let b: Vec<_> = inliers.iter().map(|&i| self.x2[i]).collect();
        vec![crate::relative_pose::refine_essential_matrix(
            model, &a, &b, 20,
        )]
    }
}

/// The minimal solver that samples the essential matrix in RANSAC.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum EssentialSolver {
    /// Five correspondences, up to ten solutions ([`crate::five_point`]).
    #[default]
    FivePoint,
    /// Eight correspondences, one linear solution.
    EightPoint,
}

/// [`EssentialEstimator`] with the five-point solver on minimal samples (and, as that one, the
/// eight-point estimate refined by Levenberg-Marquardt on larger ones).
pub struct FivePointEstimator<'a>(pub EssentialEstimator<'a>);

impl Estimator for FivePointEstimator<'_> {
    type Model = Matrix3<f64>;
    const MIN_SAMPLE_SIZE: usize = 5;
    fn len(&self) -> usize {
        self.0.len()
    }
    fn fit(&self, sample: &[usize]) -> Vec<Matrix3<f64>> {
        if sample.len() == Self::MIN_SAMPLE_SIZE {
            let a: Vec<_> = sample.iter().map(|&i| self.0.x1[i]).collect();
            let b: Vec<_> = sample.iter().map(|&i| self.0.x2[i]).collect();
            crate::five_point::essential_five_point(&a, &b)
        } else if sample.len() >= EssentialEstimator::MIN_SAMPLE_SIZE {
            self.0.fit(sample)
        } else {
            Vec::new()
        }
    }
    fn residual_sq(&self, m: &Matrix3<f64>, i: usize) -> f64 {
        self.0.residual_sq(m, i)
    }
    fn refine(&self, model: &Matrix3<f64>, inliers: &[usize]) -> Vec<Matrix3<f64>> {
        self.0.refine(model, inliers)
    }
}

/// RANSAC of the essential matrix on normalised correspondences with `solver`'s minimal samples.
pub fn ransac_essential(
    estimator: EssentialEstimator<'_>,
    solver: EssentialSolver,
    options: &RansacOptions,
) -> RansacReport<Matrix3<f64>> {
    match solver {
        EssentialSolver::FivePoint => ransac(&FivePointEstimator(estimator), options),
        EssentialSolver::EightPoint => ransac(&estimator, options),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;
    use sfm_core::rng::Rng;
    use sfm_core::Rigid3;

    /// Random points seen by two cameras: (normalised x1, x2, cam2_from_cam1).
    pub(crate) fn two_view(
        n: usize,
        noise: f64,
        seed: u64,
    ) -> (Vec<Point2<f64>>, Vec<Point2<f64>>, Rigid3) {
        let mut rng = Rng::new(seed);
        let pose = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.05, -0.2, 0.1),
            Vector3::new(-1.0, 0.1, 0.2),
        );
        let mut x1 = Vec::new();
        let mut x2 = Vec::new();
        while x1.len() < n {
            let p = Vector3::new(
                rng.range(-2.0, 2.0),
                rng.range(-2.0, 2.0),
                rng.range(4.0, 8.0),
            );
            let q = pose.transform_vector_point(&p);
            if q.z <= 0.1 {
                continue;
            }
            x1.push(Point2::new(
                p.x / p.z + noise * rng.normal(),
                p.y / p.z + noise * rng.normal(),
            ));
            x2.push(Point2::new(
                q.x / q.z + noise * rng.normal(),
                q.y / q.z + noise * rng.normal(),
            ));
        }
        (x1, x2, pose)
    }

    pub(crate) fn skew(t: &Vector3<f64>) -> Matrix3<f64> {
        Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0)
    }

    #[test]
    fn eight_point_on_exact_and_noisy_correspondences() {
        let (x1, x2, pose) = two_view(8, 0.0, 1);
        let e = estimate_essential_matrix(&x1, &x2).unwrap();
        let truth = skew(&pose.translation) * pose.rotation_matrix();
        let truth = truth / truth.norm() * std::f64::consts::SQRT_2;
        let err = (e - truth).norm().min((e + truth).norm());
        assert!(err < 1e-8, "{err}");
        let sv = e.svd(false, false).singular_values;
        let mut s: Vec<f64> = sv.iter().copied().collect();
        s.sort_by(f64::total_cmp);
        assert!(s[0].abs() < 1e-9 && (s[1] - 1.0).abs() < 1e-9 && (s[2] - 1.0).abs() < 1e-9);
        // With 1 px noise (f = 500) the linear estimate's Sampson error stays within 2x that of the true E
        // (0.98 px here; the algebraic least squares is not the maximum-likelihood fit).
        let f = 500.0;
        let (y1, y2, truth_pose) = two_view(200, 1.0 / f, 2);
        let e = estimate_essential_matrix(&y1, &y2).unwrap();
        let te = skew(&truth_pose.translation) * truth_pose.rotation_matrix();
        let trms = (y1
            .iter()
            .zip(&y2)
            .map(|(a, b)| sampson_error_sq(&te, a, b))
            .sum::<f64>()
            / 200.0)
            .sqrt()
            * f;

        let rms = (y1
            .iter()
            .zip(&y2)
            .map(|(a, b)| sampson_error_sq(&e, a, b))
            .sum::<f64>()
            / 200.0)
            .sqrt()
            * f;
        assert!(rms < 2.0 * trms, "{rms} px vs {trms} px for the true E");
        // Fundamental in pixels with K.
        let k = Matrix3::new(f, 0.0, 320.0, 0.0, f, 240.0, 0.0, 0.0, 1.0);
        let px = |p: &Point2<f64>| {
            let v = k * Vector3::new(p.x, p.y, 1.0);
            Point2::new(v.x, v.y)
        };
        let (p1, p2): (Vec<_>, Vec<_>) = (y1.iter().map(px).collect(), y2.iter().map(px).collect());
        let fm = estimate_fundamental_matrix(&p1, &p2).unwrap();
        let rms = (p1
            .iter()
            .zip(&p2)
            .map(|(a, b)| sampson_error_sq(&fm, a, b))
            .sum::<f64>()
            / 200.0)
            .sqrt();
        assert!(rms < 2.0, "{rms} px");
        assert!(fm.determinant().abs() < 1e-9);
    }
}
