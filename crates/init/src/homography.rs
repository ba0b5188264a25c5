//! Homography from >= 4 point correspondences by the normalized DLT (Hartley and Zisserman, *Multiple View
//! Geometry*, Algorithm 4.2), with the symmetric transfer error as residual. Used by two-view verification to
//! detect planar scenes and pure rotations, where the epipolar geometry is degenerate.

use nalgebra::{Matrix3, Point2, Vector3};

use crate::dlt::{normalization, null_vector_9};
use crate::ransac::Estimator;

/// The homography H with `x2 ~ H x1`, or `None` for degenerate input (fewer than 4 points, collinear).
pub fn estimate_homography(x1: &[Point2<f64>], x2: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    if x1.len() < 4 || x1.len() != x2.len() {
        return None;
    }
    let (t1, t2) = (normalization(x1), normalization(x2));
    let mut rows = Vec::with_capacity(2 * x1.len());
    for (p, q) in x1.iter().zip(x2) {
        let p = t1 * Vector3::new(p.x, p.y, 1.0);
        let q = t2 * Vector3::new(q.x, q.y, 1.0);
        rows.push([0.0, 0.0, 0.0, -p.x, -p.y, -1.0, q.y * p.x, q.y * p.y, q.y]);
        rows.push([p.x, p.y, 1.0, 0.0, 0.0, 0.0, -q.x * p.x, -q.x * p.y, -q.x]);
    }
    let v = null_vector_9(&rows)?;
    let h = Matrix3::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8]);
    let h = t2.try_inverse()? * h * t1;
    let scale = h[(2, 2)];
    if scale.abs() < 1e-12 || !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(h / scale)
}

fn transfer(h: &Matrix3<f64>, p: &Point2<f64>) -> Option<Point2<f64>> {
    let v = h * Vector3::new(p.x, p.y, 1.0);
    (v.z.abs() > 1e-12).then(|| Point2::new(v.x / v.z, v.y / v.z))
}

/// Squared symmetric transfer error: forward plus backward, halved (same units as the points).
pub fn symmetric_transfer_error_sq(
    h: &Matrix3<f64>,
    h_inv: &Matrix3<f64>,
    x1: &Point2<f64>,
    x2: &Point2<f64>,
) -> f64 {
    match (transfer(h, x1), transfer(h_inv, x2)) {
        (Some(f), Some(b)) => 0.5 * ((f - x2).norm_squared() + (b - x1).norm_squared()),
        _ => f64::INFINITY,
    }
}

/// RANSAC estimator of a homography on pixel correspondences (residual: symmetric transfer error, px).
pub struct HomographyEstimator<'a> {
    /// Points in image 1.
    pub x1: &'a [Point2<f64>],
    /// Corresponding points in image 2.
    pub x2: &'a [Point2<f64>],
}

/// A homography with its inverse (residuals need both).
#[derive(Clone, Copy, Debug)]
pub struct HomographyModel {
    /// `x2 ~ h x1`.
    pub h: Matrix3<f64>,
    /// Inverse of `h`.
    pub h_inv: Matrix3<f64>,
}

impl Estimator for HomographyEstimator<'_> {
    type Model = HomographyModel;
    const MIN_SAMPLE_SIZE: usize = 4;
    fn len(&self) -> usize {
        self.x1.len()
    }
    fn fit(&self, sample: &[usize]) -> Vec<HomographyModel> {
        let a: Vec<_> = sample.iter().map(|&i| self.x1[i]).collect();
        let b: Vec<_> = sample.iter().map(|&i| self.x2[i]).collect();
        estimate_homography(&a, &b)
            .and_then(|h| h.try_inverse().map(|h_inv| HomographyModel { h, h_inv }))
            .into_iter()
            .collect()
    }
    fn residual_sq(&self, m: &HomographyModel, i: usize) -> f64 {
        symmetric_transfer_error_sq(&m.h, &m.h_inv, &self.x1[i], &self.x2[i])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ransac::{ransac, RansacOptions};
    use sfm_core::rng::Rng;

    #[test]
    fn recovers_a_homography_exactly_and_under_outliers() {
        let h = Matrix3::new(1.1, 0.05, 20.0, -0.03, 0.95, -10.0, 1e-4, -2e-4, 1.0);
        let mut rng = Rng::new(4);
        let x1: Vec<Point2<f64>> = (0..200)
            .map(|_| Point2::new(rng.range(0.0, 640.0), rng.range(0.0, 480.0)))
            .collect();
        let mut x2: Vec<Point2<f64>> = x1.iter().map(|p| transfer(&h, p).unwrap()).collect();
        let est = estimate_homography(&x1[..4], &x2[..4]).unwrap();
        assert!((est - h).norm() < 1e-8 * h.norm(), "{est}");
        for (i, q) in x2.iter_mut().enumerate() {
            if i % 2 == 0 {
                *q = Point2::new(rng.range(0.0, 640.0), rng.range(0.0, 480.0));
            } else {
                *q += nalgebra::Vector2::new(0.5 * rng.normal(), 0.5 * rng.normal());
            }
        }
        let r = ransac(
            &HomographyEstimator { x1: &x1, x2: &x2 },
            &RansacOptions {
                max_error: 2.0,
                ..Default::default()
            },
        );
        assert!(
            r.num_inliers >= 95 && r.num_inliers <= 102,
            "{}",
            r.num_inliers
        );
        let m = r.model.unwrap();
        let p = Point2::new(300.0, 200.0);
        assert!((transfer(&m.h, &p).unwrap() - transfer(&h, &p).unwrap()).norm() < 0.5);
        assert!(estimate_homography(&x1[..3], &x2[..3]).is_none());
    }
}
