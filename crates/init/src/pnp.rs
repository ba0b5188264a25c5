//! Absolute pose from 2D-3D correspondences: a minimal P3P solver (Grunert 1841, in the formulation reviewed
//! by Haralick et al., IJCV 1994: the two depth ratios reduce to a quartic, derived here by polynomial
//! elimination), Kabsch's absolute orientation for the pose from the three camera-frame points, RANSAC over
//! it, and Levenberg-Marquardt refinement of the reprojection error. Observations are normalised camera
//! coordinates; residuals are scaled to pixels by a focal length.

use nalgebra::{Matrix3, Point2, UnitQuaternion, Vector3, Vector6};
use sfm_core::Rigid3;

use crate::ransac::Estimator;

type Poly = Vec<f64>; // coefficients, lowest degree first

fn pmul(a: &[f64], b: &[f64]) -> Poly {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

fn padd(a: &[f64], b: &[f64]) -> Poly {
    let mut out = vec![0.0; a.len().max(b.len())];
    for (i, x) in a.iter().enumerate() {
        out[i] += x;
    }
    for (i, y) in b.iter().enumerate() {
        out[i] += y;
    }
    out
}

fn pscale(a: &[f64], s: f64) -> Poly {
    a.iter().map(|v| v * s).collect()
}

fn peval(a: &[f64], x: f64) -> f64 {
    a.iter().rev().fold(0.0, |acc, c| acc * x + c)
}

/// Real roots of a polynomial of degree <= 4 (companion-matrix eigenvalues, polished by Newton steps).
fn real_roots(p: &[f64]) -> Vec<f64> {
    let mut p = p.to_vec();
    while p.len() > 1
        && p.last().is_some_and(|c| {
            c.abs() < 1e-14 * p.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-300)
        })
    {
        p.pop();
    }
    let deg = p.len() - 1;
    if deg == 0 {
        return Vec::new();
    }
    let lead = p[deg];
    let mut c = nalgebra::DMatrix::<f64>::zeros(deg, deg);
    for i in 0..deg {
        c[(0, i)] = -p[deg - 1 - i] / lead;
        if i + 1 < deg {
            c[(i + 1, i)] = 1.0;
        }
    }
    let dp: Poly = (1..=deg).map(|i| p[i] * i as f64).collect();
    c.complex_eigenvalues()
        .iter()
        .filter(|z| z.im.abs() < 1e-6 * (1.0 + z.re.abs()))
        .map(|z| {
            let mut x = z.re;
            for _ in 0..3 {
                let d = peval(&dp, x);
                if d.abs() > 1e-300 {
                    x -= peval(&p, x) / d;
                }
            }
            x
        })
        .collect()
}

/// The rigid transform mapping `a[i]` onto `b[i]` in the least-squares sense (Kabsch 1976).
pub fn absolute_orientation(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Option<Rigid3> {
    let n = a.len() as f64;
    if a.len() < 3 || a.len() != b.len() {
        return None;
    }
    let ca = a.iter().sum::<Vector3<f64>>() / n;
    let cb = b.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (p, q) in a.iter().zip(b) {
        h += (p - ca) * (q - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    let q = UnitQuaternion::from_matrix(&r);
    Some(Rigid3::new(q, cb - q * ca))
}

/// All `cam_from_world` poses consistent with three world points and their normalised observations.
pub fn p3p(points: &[Vector3<f64>; 3], observations: &[Point2<f64>; 3]) -> Vec<Rigid3> {
    let f: Vec<Vector3<f64>> = observations
        .iter()
        .map(|x| Vector3::new(x.x, x.y, 1.0).normalize())
        .collect();
    let (p1, p2, p3) = (points[0], points[1], points[2]);
    let (a2, b2, c2) = (
        (p2 - p3).norm_squared(),
        (p1 - p3).norm_squared(),
        (p1 - p2).norm_squared(),
    );
    if a2 < 1e-20 || b2 < 1e-20 || c2 < 1e-20 {
        return Vec::new();
    }
    let (ca, cb, cg) = (f[1].dot(&f[2]), f[0].dot(&f[2]), f[0].dot(&f[1]));
    // With s2 = u s1, s3 = v s1:  K(v) = 1 + v^2 - 2 v cb,  b2 (1 + u^2 - 2 u cg) = c2 K(v),
    // and u = N(v) / D(v) with N = b2 (1 - v^2) + (a2 - c2) K(v), D = 2 b2 (cg - ca v).
    let k: Poly = vec![1.0, -2.0 * cb, 1.0];
    let n = padd(&[b2, 0.0, -b2], &pscale(&k, a2 - c2));
    let d: Poly = vec![2.0 * b2 * cg, -2.0 * b2 * ca];
    // b2 N^2 - 2 b2 cg N D + (b2 - c2 K) D^2 = 0
    let quartic = padd(
        &padd(
            &pscale(&pmul(&n, &n), b2),
            &pscale(&pmul(&n, &d), -2.0 * b2 * cg),
        ),
        &pmul(&padd(&[b2], &pscale(&k, -c2)), &pmul(&d, &d)),
    );
    let mut out = Vec::new();
    for v in real_roots(&quartic) {
        let (kv, dv) = (peval(&k, v), peval(&d, v));
        if kv <= 1e-12 || dv.abs() < 1e-12 {
            continue;
        }
        let u = peval(&n, v) / dv;
        let s1 = (b2 / kv).sqrt();
        let (s2, s3) = (u * s1, v * s1);
        if s2 <= 0.0 || s3 <= 0.0 || !s1.is_finite() {
            continue;
        }
        let cam = [f[0] * s1, f[1] * s2, f[2] * s3];
        if let Some(pose) = absolute_orientation(points, &cam) {
            out.push(pose);
        }
    }
    out
}

/// Levenberg-Marquardt on the reprojection error (normalised units) of `cam_from_world` over
/// correspondences `points[i] <-> observations[i]`.
pub fn refine_pose(
    pose: &Rigid3,
    points: &[Vector3<f64>],
    observations: &[Point2<f64>],
    iterations: usize,
) -> Rigid3 {
    let residuals = |p: &Rigid3| -> Vec<f64> {
        points
            .iter()
            .zip(observations)
            .flat_map(|(x, o)| {
                let c = p.transform_vector_point(x);
                if c.z <= 1e-9 {
                    [1e3, 1e3]
                } else {
                    [c.x / c.z - o.x, c.y / c.z - o.y]
                }
            })
            .collect()
    };
    let step = |p: &Rigid3, d: &[f64]| Rigid3::exp(&Vector6::from_column_slice(d)) * *p;
    crate::lm::minimize(*pose, 6, iterations, residuals, step)
}

/// RANSAC estimator of an absolute pose from 2D-3D correspondences (P3P minimal, LM refinement).
pub struct AbsolutePoseEstimator<'a> {
    /// World points.
    pub points: &'a [Vector3<f64>],
    /// Their normalised observations.
    pub observations: &'a [Point2<f64>],
    /// Focal length (px) that scales residuals to pixels.
    pub pixel_scale: f64,
}

impl Estimator for AbsolutePoseEstimator<'_> {
    type Model = Rigid3;
    const MIN_SAMPLE_SIZE: usize = 3;
    fn len(&self) -> usize {
        self.points.len()
    }
    fn fit(&self, sample: &[usize]) -> Vec<Rigid3> {
        if sample.len() < 3 {
            return Vec::new();
        }
        let pts = [
            self.points[sample[0]],
            self.points[sample[1]],
            self.points[sample[2]],
        ];
        let obs = [
            self.observations[sample[0]],
            self.observations[sample[1]],
            self.observations[sample[2]],
        ];
        let poses = p3p(&pts, &obs);
        if sample.len() == 3 {
            return poses;
        }
        // Non-minimal: the minimal solution that fits the sample best, refined on all of it.
        let p: Vec<_> = sample.iter().map(|&i| self.points[i]).collect();
        let o: Vec<_> = sample.iter().map(|&i| self.observations[i]).collect();
        let err = |pose: &Rigid3| {
            p.iter()
                .zip(&o)
                .map(|(x, y)| crate::triangulation::reprojection_error(pose, y, x).min(1.0))
                .sum::<f64>()
        };
        poses
            .into_iter()
            .min_by(|a, b| err(a).total_cmp(&err(b)))
            .map(|best| vec![refine_pose(&best, &p, &o, 20)])
            .unwrap_or_default()
    }
    fn residual_sq(&self, pose: &Rigid3, i: usize) -> f64 {
        let e =
            crate::triangulation::reprojection_error(pose, &self.observations[i], &self.points[i])
                * self.pixel_scale;
        e * e
    }
    fn refine(&self, model: &Rigid3, inliers: &[usize]) -> Vec<Rigid3> {
        let p: Vec<_> = inliers.iter().map(|&i| self.points[i]).collect();
        let o: Vec<_> = inliers.iter().map(|&i| self.observations[i]).collect();
        vec![refine_pose(model, &p, &o, 20)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ransac::{ransac, RansacOptions};
    use sfm_core::rng::Rng;

    fn scene(n: usize, seed: u64) -> (Rigid3, Vec<Vector3<f64>>, Vec<Point2<f64>>) {
        let mut rng = Rng::new(seed);
        let pose = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.3, -0.5, 1.2),
            Vector3::new(0.5, -0.3, 6.0),
        );
        let pts: Vec<Vector3<f64>> = (0..n)
            .map(|_| {
                Vector3::new(
                    rng.range(-2.0, 2.0),
                    rng.range(-2.0, 2.0),
                    rng.range(-2.0, 2.0),
                )
            })
            .collect();
        let obs = pts
            .iter()
            .map(|p| {
                let c = pose.transform_vector_point(p);
                Point2::new(c.x / c.z, c.y / c.z)
            })
            .collect();
        (pose, pts, obs)
    }

    #[test]
    fn p3p_returns_the_true_pose_among_its_solutions() {
        for seed in 0..20 {
            let (truth, pts, obs) = scene(3, seed);
            let sols = p3p(&[pts[0], pts[1], pts[2]], &[obs[0], obs[1], obs[2]]);
            assert!(
                !sols.is_empty() && sols.len() <= 4,
                "seed {seed}: {} solutions",
                sols.len()
            );
            let best = sols
                .iter()
                .map(|s| {
                    s.rotation_angle_deg_to(&truth) + (s.translation - truth.translation).norm()
                })
                .fold(f64::INFINITY, f64::min);
            assert!(best < 1e-6, "seed {seed}: closest solution off by {best}");
        }
    }

    #[test]
    fn pnp_ransac_with_half_outliers() {
        let (truth, pts, mut obs) = scene(200, 7);
        let mut rng = Rng::new(8);
        let f = 500.0;
        for (i, o) in obs.iter_mut().enumerate() {
            if i % 2 == 0 {
                *o = Point2::new(rng.range(-0.6, 0.6), rng.range(-0.45, 0.45));
            } else {
                *o += nalgebra::Vector2::new(rng.normal(), rng.normal()) * (0.5 / f);
            }
        }
        let est = AbsolutePoseEstimator {
            points: &pts,
            observations: &obs,
            pixel_scale: f,
        };
        let r = ransac(
            &est,
            &RansacOptions {
                max_error: 2.0,
                ..Default::default()
            },
        );
        let pose = r.model.unwrap();
        assert!(
            pose.rotation_angle_deg_to(&truth) < 0.05,
            "{}",
            pose.rotation_angle_deg_to(&truth)
        );
        assert!((pose.camera_center() - truth.camera_center()).norm() < 0.01);
        assert!((95..=102).contains(&r.num_inliers), "{}", r.num_inliers);
    }
}
