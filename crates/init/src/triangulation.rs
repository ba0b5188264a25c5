//! Triangulation of a point from two or more views: the linear DLT (Hartley and Zisserman, *Multiple View
//! Geometry*, §12.2) and the midpoint of the closest approach of two rays (H&Z §12.1), with the
//! triangulation-angle and reprojection tests used to accept a point (COLMAP's `EstimateTriangulation`).
//! Observations are in normalised camera coordinates; poses are `cam_from_world`.

use nalgebra::{Matrix4, Point2, Vector3};
use sfm_core::rigid3::angle_between_deg;
use sfm_core::Rigid3;

/// DLT triangulation from two or more (pose, normalised observation) pairs; `None` when degenerate.
pub fn triangulate_dlt(observations: &[(Rigid3, Point2<f64>)]) -> Option<Vector3<f64>> {
    if observations.len() < 2 {
        return None;
    }
    // Sum of the normal equations of each view's two rows, then the eigenvector of the smallest eigenvalue.
    let mut ata = Matrix4::<f64>::zeros();
    for (pose, x) in observations {
        let p = pose.to_matrix3x4();
        let rows = [p.row(2) * x.x - p.row(0), p.row(2) * x.y - p.row(1)];
        for r in rows {
            let v = r.transpose();
            ata += v * v.transpose();
        }
    }
    let eig = ata.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = eig.eigenvectors.column(k);
    if h[3].abs() < 1e-12 {
        return None;
    }
    let p = Vector3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]);
    p.iter().all(|v| v.is_finite()).then_some(p)
}

/// Midpoint of the closest approach of the two viewing rays; `None` for (nearly) parallel rays.
pub fn triangulate_midpoint(
    pose1: &Rigid3,
    x1: &Point2<f64>,
    pose2: &Rigid3,
    x2: &Point2<f64>,
) -> Option<Vector3<f64>> {
    let (c1, c2) = (pose1.camera_center(), pose2.camera_center());
    let d1 = pose1.rotation.inverse() * Vector3::new(x1.x, x1.y, 1.0);
    let d2 = pose2.rotation.inverse() * Vector3::new(x2.x, x2.y, 1.0);
    let w = c1 - c2;
    let (a, b, c, d, e) = (
        d1.dot(&d1),
        d1.dot(&d2),
        d2.dot(&d2),
        d1.dot(&w),
        d2.dot(&w),
    );
    let den = a * c - b * b;
    if den.abs() < 1e-12 * a * c {
        return None;
    }
    let s = (b * e - c * d) / den;
    let t = (a * e - b * d) / den;
    Some(0.5 * ((c1 + d1 * s) + (c2 + d2 * t)))
}

/// Angle at `point` between the rays to two camera centres, degrees.
pub fn triangulation_angle_deg(
    center1: &Vector3<f64>,
    center2: &Vector3<f64>,
    point: &Vector3<f64>,
) -> f64 {
    angle_between_deg(&(center1 - point), &(center2 - point))
}

/// Whether `point` lies in front of the camera (positive depth).
pub fn is_in_front(pose: &Rigid3, point: &Vector3<f64>) -> bool {
    pose.transform_vector_point(point).z > f64::EPSILON
}

/// Reprojection error of `point` in one view, in normalised units (multiply by the focal length for px);
/// infinite behind the camera.
pub fn reprojection_error(pose: &Rigid3, x: &Point2<f64>, point: &Vector3<f64>) -> f64 {
    let p = pose.transform_vector_point(point);
    if p.z <= f64::EPSILON {
        return f64::INFINITY;
    }
    (p.x / p.z - x.x).hypot(p.y / p.z - x.y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn project_then_triangulate_returns_the_point(px in -2.0f64..2.0, py in -2.0f64..2.0, pz in 3.0f64..10.0,
                                                      tx in 0.3f64..2.0, yaw in -0.3f64..0.3) {
            let p = Vector3::new(px, py, pz);
            let a = Rigid3::identity();
            let b = Rigid3::new(UnitQuaternion::from_euler_angles(0.0, yaw, 0.0), Vector3::new(-tx, 0.1, 0.0));
            let c = Rigid3::new(UnitQuaternion::from_euler_angles(0.1, -yaw, 0.0), Vector3::new(tx, -0.2, 0.3));
            let obs = |pose: &Rigid3| { let q = pose.transform_vector_point(&p); Point2::new(q.x / q.z, q.y / q.z) };
            let dlt = triangulate_dlt(&[(a, obs(&a)), (b, obs(&b)), (c, obs(&c))]).unwrap();
            prop_assert!((dlt - p).norm() < 1e-6 * pz);
            let mid = triangulate_midpoint(&a, &obs(&a), &b, &obs(&b)).unwrap();
            prop_assert!((mid - p).norm() < 1e-6 * pz);
            prop_assert!(reprojection_error(&b, &obs(&b), &dlt) < 1e-8);
            prop_assert!(is_in_front(&a, &p) && is_in_front(&b, &p));
        }
    }

    #[test]
    fn degenerate_cases() {
        let a = Rigid3::identity();
        let x = Point2::new(0.1, 0.2);
        assert!(triangulate_midpoint(&a, &x, &a, &x).is_none());
        assert!(triangulate_dlt(&[(a, x)]).is_none());
        let angle = triangulation_angle_deg(
            &Vector3::new(-1.0, 0.0, 0.0),
            &Vector3::new(1.0, 0.0, 0.0),
            &Vector3::new(0.0, 0.0, 1.0),
        );
        assert!((angle - 90.0).abs() < 1e-9);
    }
}
