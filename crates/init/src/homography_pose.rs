//! Relative pose from a plane's homography: the four (R, t, n) decompositions of a calibrated homography
//! (Ma, Soatto, Košecká and Sastry, *An Invitation to 3-D Vision*, §5.3.3) and the test that the plane is
//! in front of both cameras, which leaves two in general. Where the matches of a pair lie on one plane the
//! essential matrix has the same twofold ambiguity (both poses explain every match), so the homography's
//! two poses are what the pair can tell; the global mapper lets the other pairs choose between them.

use nalgebra::{Matrix3, Point2, SymmetricEigen, UnitQuaternion, Vector3};
use sfm_core::Rigid3;

/// One decomposition: `cam2_from_cam1` with the translation in units of the plane's distance `d` from
/// camera 1, and the plane's unit normal `n` in camera 1 (`n·X = d > 0` for its points).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanePose {
    /// `cam2_from_cam1`, translation divided by the plane's distance from camera 1.
    pub cam2_from_cam1: Rigid3,
    /// The plane's unit normal in camera 1 (arbitrary for a pure rotation).
    pub normal: Vector3<f64>,
}

/// The four decompositions of `h` (normalised coordinates, `x2 ~ h x1`, any scale and sign), signed so
/// that `x2ᵀ h x1 > 0` for the points `x1`, `x2`; empty when `h` is singular. A pure rotation (all
/// singular values equal) gives that rotation once, with no translation.
pub fn decompose_homography(
    h: &Matrix3<f64>,
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
) -> Vec<PlanePose> {
    let eigen = SymmetricEigen::new(h.transpose() * h);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let s2 = eigen.eigenvalues[order[1]];
    if s2.is_nan() || s2 <= 1e-300 || !h.iter().all(|v| v.is_finite()) {
        return Vec::new();
    }
    let mut h = h / s2.sqrt();
    // The sign for which the plane's points have positive depth in both views.
    let positive = x1
        .iter()
        .zip(x2)
        .filter(|(a, b)| homogeneous(b).dot(&(h * homogeneous(a))) > 0.0)
        .count();
    if 2 * positive < x1.len() {
        h = -h;
    }
    let s1 = (eigen.eigenvalues[order[0]] / s2).max(1.0);
    let s3 = (eigen.eigenvalues[order[2]] / s2).clamp(0.0, 1.0);
    if s1 - s3 < 1e-9 {
        let rotation = UnitQuaternion::from_matrix(&h);
        return vec![PlanePose {
            cam2_from_cam1: Rigid3::new(rotation, Vector3::zeros()),
            normal: Vector3::z(),
        }];
    }
    let mut v = Matrix3::from_columns(&[
        eigen.eigenvectors.column(order[0]),
        eigen.eigenvectors.column(order[1]),
        eigen.eigenvectors.column(order[2]),
    ]);
    if v.determinant() < 0.0 {
        v = -v;
    }
    let (v1, v2, v3) = (v.column(0), v.column(1), v.column(2));
    let (a, b, c) = ((1.0 - s3).sqrt(), (s1 - 1.0).sqrt(), (s1 - s3).sqrt());
    let mut out = Vec::with_capacity(4);
    for u in [(a * v1 + b * v3) / c, (a * v1 - b * v3) / c] {
        let v2u = v2.cross(&u);
        let frame = Matrix3::from_columns(&[v2.into_owned(), u, v2u]);
        let (hv2, hu) = (h * v2, h * u);
        let image = Matrix3::from_columns(&[hv2, hu, hv2.cross(&hu)]);
        let r = image * frame.transpose();
        let normal = v2u;
        let t = (h - r) * normal;
        let rotation = UnitQuaternion::from_matrix(&r);
        for sign in [1.0, -1.0] {
            out.push(PlanePose {
                cam2_from_cam1: Rigid3::new(rotation, sign * t),
                normal: sign * normal,
            });
        }
    }
    out
}

/// The decompositions of `h` that put at least half of the points `x1`, `x2` (normalised coordinates) in
/// front of both cameras on the plane — two in general, one for a pure rotation.
pub fn poses_from_homography(
    h: &Matrix3<f64>,
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
) -> Vec<PlanePose> {
    decompose_homography(h, x1, x2)
        .into_iter()
        .filter(|p| {
            let in_front = x1
                .iter()
                .filter(|a| {
                    let ray = homogeneous(a);
                    let along = p.normal.dot(&ray);
                    // The plane point on the ray (n·X = 1), then its depth in camera 2.
                    along > 0.0 && p.cam2_from_cam1.transform_vector_point(&(ray / along)).z > 0.0
                })
                .count();
            2 * in_front > x1.len()
        })
        .collect()
}

fn homogeneous(p: &Point2<f64>) -> Vector3<f64> {
    Vector3::new(p.x, p.y, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::homography::estimate_homography;
    use sfm_core::rng::Rng;

    /// Points on the plane `n·X = 1` seen from the identity and from `pose`.
    fn plane_views(
        normal: Vector3<f64>,
        pose: &Rigid3,
        seed: u64,
    ) -> (Vec<Point2<f64>>, Vec<Point2<f64>>) {
        let mut rng = Rng::new(seed);
        let mut x1 = Vec::new();
        let mut x2 = Vec::new();
        while x1.len() < 40 {
            let ray = Vector3::new(rng.range(-0.4, 0.4), rng.range(-0.3, 0.3), 1.0);
            let along = normal.dot(&ray);
            if along <= 0.0 {
                continue;
            }
            let point = ray / along;
            let q = pose.transform_vector_point(&point);
            if q.z <= 0.0 {
                continue;
            }
            x1.push(Point2::new(ray.x, ray.y));
            x2.push(Point2::new(q.x / q.z, q.y / q.z));
        }
        (x1, x2)
    }

    #[test]
    fn the_true_pose_is_one_of_two_in_front() {
        for seed in 0..20u64 {
            let mut rng = Rng::new(100 + seed);
            let normal = Vector3::new(rng.range(-0.5, 0.5), rng.range(-0.5, 0.5), 1.0).normalize()
                * rng.range(0.2, 0.5);
            let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(
                rng.range(-0.4, 0.4),
                rng.range(-0.4, 0.4),
                rng.range(-0.4, 0.4),
            ));
            let truth = Rigid3::new(
                rotation,
                Vector3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-0.3, 0.3),
                    rng.range(-0.3, 0.3),
                ),
            );
            let (x1, x2) = plane_views(normal, &truth, seed);
            // Scaled and negated: the decomposition fixes both.
            let h = -3.0 * estimate_homography(&x1, &x2).unwrap();
            let poses = poses_from_homography(&h, &x1, &x2);
            assert_eq!(poses.len(), 2, "seed {seed}");
            let best = poses
                .iter()
                .min_by(|a, b| {
                    let e = |p: &PlanePose| p.cam2_from_cam1.rotation_angle_deg_to(&truth);
                    e(a).total_cmp(&e(b))
                })
                .unwrap();
            // The translation is in units of the plane's distance (1 / |n| here).
            let scale = 1.0 / normal.norm();
            assert!(
                best.cam2_from_cam1.rotation_angle_deg_to(&truth) < 1e-6,
                "seed {seed}"
            );
            assert!(
                (best.cam2_from_cam1.translation * scale - truth.translation).norm() < 1e-6,
                "seed {seed}: {} against {}",
                best.cam2_from_cam1.translation * scale,
                truth.translation
            );
            assert!(
                (best.normal - normal.normalize()).norm() < 1e-6,
                "seed {seed}"
            );
        }
    }

    #[test]
    fn a_pure_rotation_gives_one_pose_without_translation() {
        let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(0.1, -0.2, 0.05));
        let truth = Rigid3::new(rotation, Vector3::zeros());
        let (x1, x2) = plane_views(Vector3::new(0.0, 0.0, 0.5), &truth, 3);
        let h = estimate_homography(&x1, &x2).unwrap();
        let poses = poses_from_homography(&h, &x1, &x2);
        assert_eq!(poses.len(), 1);
        assert!(poses[0].cam2_from_cam1.rotation_angle_deg_to(&truth) < 1e-6);
        assert!(poses[0].cam2_from_cam1.translation.norm() < 1e-9);
    }
}
