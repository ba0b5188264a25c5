//! Relative pose from an essential matrix: the four (R, t) decompositions (Hartley and Zisserman, *Multiple
//! View Geometry*, §9.6.2) and the cheirality test — the right one puts the triangulated points in front of
//! both cameras.

use nalgebra::{Matrix3, Point2, UnitQuaternion, Vector3};
use sfm_core::Rigid3;

use crate::triangulation::{is_in_front, triangulate_midpoint};

/// The four candidate `cam2_from_cam1` poses of E (unit translation).
pub fn decompose_essential_matrix(e: &Matrix3<f64>) -> Vec<Rigid3> {
    let svd = e.svd(true, true);
    let (Some(mut u), Some(mut vt)) = (svd.u, svd.v_t) else {
        return Vec::new();
    };
    // Order singular values descending so the null direction is the last column of U.
    let sv = svd.singular_values;
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| sv[b].total_cmp(&sv[a]));
    u = Matrix3::from_columns(&[u.column(order[0]), u.column(order[1]), u.column(order[2])]);
    vt = Matrix3::from_rows(&[vt.row(order[0]), vt.row(order[1]), vt.row(order[2])]);
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let t: Vector3<f64> = u.column(2).into_owned();
    let mut out = Vec::with_capacity(4);
    for r in [u * w * vt, u * w.transpose() * vt] {
        let q = UnitQuaternion::from_matrix(&r);
        out.push(Rigid3::new(q, t));
        out.push(Rigid3::new(q, -t));
    }
    out
}

/// `[t]x R`, the essential matrix of a relative pose.
pub fn essential_from_pose(pose: &Rigid3) -> Matrix3<f64> {
    let t = pose.translation;
    let tx = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
    tx * pose.rotation_matrix()
}

/// Correspondences (at most) that decide the decomposition before a refinement.
const CHEIRALITY_SUBSET: usize = 200;

/// Refines an essential matrix by Levenberg-Marquardt on the Sampson errors of the correspondences, over
/// the five degrees of freedom of a relative pose ([`refine_relative_pose`] from its decomposition).
/// Returns the input when it cannot be decomposed.
pub fn refine_essential_matrix(
    e: &Matrix3<f64>,
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
    iterations: usize,
) -> Matrix3<f64> {
    // The decomposition is decided on an even subset: which candidate has the points in front does not
    // need all of them.
    let stride = x1.len().div_ceil(CHEIRALITY_SUBSET).max(1);
    let (s1, s2): (Vec<Point2<f64>>, Vec<Point2<f64>>) = x1
        .iter()
        .zip(x2)
        .step_by(stride)
        .map(|(a, b)| (*a, *b))
        .unzip();
    let Some((pose, _)) = pose_from_essential(e, &s1, &s2) else {
        return *e;
    };
    essential_from_pose(&refine_relative_pose(&pose, x1, x2, iterations))
}

/// Refines `cam2_from_cam1` (unit translation) by Levenberg-Marquardt on the Sampson errors of the
/// normalised correspondences, over its five degrees of freedom (rotation, and the translation direction
/// on the sphere); the local minimum near `pose`, so it keeps the side of an ambiguity it starts on.
pub fn refine_relative_pose(
    pose: &Rigid3,
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
    iterations: usize,
) -> Rigid3 {
    let residuals = |p: &Rigid3| -> Vec<f64> {
        let m = essential_from_pose(p);
        x1.iter()
            .zip(x2)
            .map(|(a, b)| {
                let pa = Vector3::new(a.x, a.y, 1.0);
                let qb = Vector3::new(b.x, b.y, 1.0);
                let (mp, mtq) = (m * pa, m.transpose() * qb);
                let den = (mp.x * mp.x + mp.y * mp.y + mtq.x * mtq.x + mtq.y * mtq.y).max(1e-300);
                qb.dot(&mp) / den.sqrt()
            })
            .collect()
    };
    // Update: rotation by exp(w) on the left, translation direction moved in its tangent plane.
    let step = |p: &Rigid3, d: &[f64]| -> Rigid3 {
        let t = p.translation.normalize();
        let helper = if t.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let b1 = t.cross(&helper).normalize();
        let b2 = t.cross(&b1);
        let r = UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2])) * p.rotation;
        Rigid3::new(r, (t + b1 * d[3] + b2 * d[4]).normalize())
    };
    crate::lm::minimize(*pose, 5, iterations, residuals, step)
}

/// The decomposition of E that puts the most correspondences in front of both cameras, with those
/// correspondences' flags; `None` if no candidate has any point in front.
pub fn pose_from_essential(
    e: &Matrix3<f64>,
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
) -> Option<(Rigid3, Vec<bool>)> {
    let identity = Rigid3::identity();
    decompose_essential_matrix(e)
        .into_iter()
        .map(|pose| {
            let front: Vec<bool> = x1
                .iter()
                .zip(x2)
                .map(|(a, b)| {
                    triangulate_midpoint(&identity, a, &pose, b)
                        .is_some_and(|p| is_in_front(&identity, &p) && is_in_front(&pose, &p))
                })
                .collect();
            (pose, front)
        })
        .max_by_key(|(_, f)| f.iter().filter(|&&b| b).count())
        .filter(|(_, f)| f.iter().any(|&b| b))
}

/// `cam2_from_cam1` and the inlier correspondences `(x1, x2)` it was decomposed with.
pub type RelativePoseFit = (Rigid3, Vec<Point2<f64>>, Vec<Point2<f64>>);

/// A pair's relative pose from normalised correspondences: the essential matrix by RANSAC (residuals in
/// pixels through `pixel_scale`, `solver`'s minimal samples), then its decomposition with the most inliers
/// in front. `cam2_from_cam1` (unit translation) and the inliers `(x1, x2)`; `None` without a model.
pub fn estimate_relative_pose(
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
    pixel_scale: f64,
    solver: crate::essential::EssentialSolver,
    options: &crate::ransac::RansacOptions,
) -> Option<RelativePoseFit> {
    let report = crate::essential::ransac_essential(
        crate::essential::EssentialEstimator {
            x1,
            x2,
            pixel_scale,
        },
        solver,
        options,
    );
    let e = report.model?;
    let (in1, in2) = inlier_correspondences(x1, x2, &report.inliers);
    let (pose, _) = pose_from_essential(&e, &in1, &in2)?;
    Some((pose, in1, in2))
}

/// The correspondences `(x1, x2)` whose flag in `inliers` is set.
pub(crate) fn inlier_correspondences(
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
    inliers: &[bool],
) -> (Vec<Point2<f64>>, Vec<Point2<f64>>) {
    x1.iter()
        .zip(x2)
        .zip(inliers)
        .filter(|(_, &k)| k)
        .map(|((a, b), _)| (*a, *b))
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::essential::estimate_essential_matrix;
    use crate::essential::tests::two_view;

    #[test]
    fn cheirality_picks_the_true_pose_among_four() {
        let (x1, x2, truth) = two_view(50, 0.0, 3);
        let e = estimate_essential_matrix(&x1, &x2).unwrap();
        let cands = decompose_essential_matrix(&e);
        assert_eq!(cands.len(), 4);
        let (pose, front) = pose_from_essential(&e, &x1, &x2).unwrap();
        assert!(front.iter().all(|&f| f));
        assert!(pose.rotation_angle_deg_to(&truth) < 1e-6);
        assert!(pose.translation_direction_angle_deg_to(&truth) < 1e-6);
        // Exactly one candidate has every point in front.
        let identity = Rigid3::identity();
        let all_front = cands
            .iter()
            .filter(|p| {
                x1.iter().zip(&x2).all(|(a, b)| {
                    triangulate_midpoint(&identity, a, p, b)
                        .is_some_and(|q| is_in_front(&identity, &q) && is_in_front(p, &q))
                })
            })
            .count();
        assert_eq!(all_front, 1);
    }
}

#[cfg(test)]
mod ransac_tests {
    use super::*;
    use crate::essential::EssentialEstimator;
    use crate::ransac::{ransac, RansacOptions};
    use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};

    #[test]
    fn essential_ransac_recovers_the_relative_pose_with_outliers() {
        for outliers in [0.0, 0.3, 0.6] {
            let scene = generate_point_scene(&PointSceneOptions {
                outlier_ratio: outliers,
                noise_px: 0.5,
                seed: 11,
                ..Default::default()
            });
            let pair = scene
                .matches
                .iter()
                .find(|p| p.view1 == 1 && p.view2 == 4)
                .unwrap();
            let cam = scene.ground_truth.cameras[&1];
            let kp = |v: u32, i: u32| scene.keypoints[(v - 1) as usize][i as usize];
            let x1: Vec<Point2<f64>> = pair
                .matches
                .iter()
                .map(|m| Point2::from(cam.cam_from_img(kp(1, m.idx1))))
                .collect();
            let x2: Vec<Point2<f64>> = pair
                .matches
                .iter()
                .map(|m| Point2::from(cam.cam_from_img(kp(4, m.idx2))))
                .collect();
            let est = EssentialEstimator {
                x1: &x1,
                x2: &x2,
                pixel_scale: cam.focal_lengths().0,
            };
            let report = ransac(
                &est,
                &RansacOptions {
                    max_error: 2.0,
                    seed: 1,
                    ..Default::default()
                },
            );
            let e = report.model.unwrap();

            let (pose, _) = pose_from_essential(&e, &x1, &x2).unwrap();
            let views = &scene.ground_truth.views;
            let truth =
                views[&4].cam_from_world.unwrap() * views[&1].cam_from_world.unwrap().inverse();
            let (dr, dt) = (
                pose.rotation_angle_deg_to(&truth),
                pose.translation_direction_angle_deg_to(&truth),
            );
            // A linear (algebraic) estimate: bundle adjustment refines it later.
            assert!(
                dr < 0.2 && dt < 2.0,
                "outliers {outliers}: rotation {dr} deg, translation {dt} deg"
            );
            let true_inliers = scene.is_inlier[scene
                .matches
                .iter()
                .position(|p| p.view1 == 1 && p.view2 == 4)
                .unwrap()]
            .iter()
            .zip(&report.inliers)
            .filter(|(t, r)| **t && **r)
            .count();
            let total_true = scene.is_inlier[scene
                .matches
                .iter()
                .position(|p| p.view1 == 1 && p.view2 == 4)
                .unwrap()]
            .iter()
            .filter(|&&t| t)
            .count();
            assert!(
                true_inliers as f64 > 0.95 * total_true as f64,
                "{true_inliers} of {total_true} true inliers kept"
            );
        }
    }
}
