//! Similarity alignment of two reconstructions (Umeyama, "Least-squares estimation of transformation
//! parameters between two point patterns", PAMI 1991, for point sets; orientations plus centres for
//! poses) and the pose-error measures used to score SfM against
//! ground truth: absolute rotation error after a global rotation alignment, and relative rotation and
//! translation-direction errors over all view pairs (scale-free, so no alignment is needed for them), with
//! the area under the cumulative error curve (AUC) used by recent SfM benchmarks.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::reconstruction::Reconstruction;
use crate::rigid3::{angle_between_deg, Rigid3};

/// `x -> scale * rotation * x + translation`, as (scale, rigid part).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    /// Scale factor.
    pub scale: f64,
    /// Rotation and translation applied after scaling.
    pub rigid: Rigid3,
}

impl Similarity {
    /// Applies the similarity to a point.
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.rigid.transform_vector_point(&(x * self.scale))
    }
}

/// The similarity that maps `src[i]` onto `dst[i]` in the least-squares sense; `None` with fewer than three
/// points or when the source points are all coincident.
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Similarity> {
    if src.len() < 3 || src.len() != dst.len() {
        return None;
    }
    let n = src.len() as f64;
    let ms = src.iter().sum::<Vector3<f64>>() / n;
    let md = dst.iter().sum::<Vector3<f64>>() / n;
    let var_s: f64 = src.iter().map(|p| (p - ms).norm_squared()).sum::<f64>() / n;
    if var_s < 1e-18 {
        return None;
    }
    let mut cov = Matrix3::zeros();
    for (p, q) in src.iter().zip(dst) {
        cov += (q - md) * (p - ms).transpose();
    }
    cov /= n;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    let scale = (svd.singular_values.component_mul(&d.diagonal())).sum() / var_s;
    let rotation = UnitQuaternion::from_matrix(&r);
    Some(Similarity {
        scale,
        rigid: Rigid3::new(rotation, md - rotation * ms * scale),
    })
}

/// Pose errors of an estimate against ground truth (views matched by image name).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PoseErrors {
    /// Views of the ground truth.
    pub num_views: usize,
    /// Of those, views the estimate registered.
    pub num_registered: usize,
    /// Rotation error of each registered view after the best global rotation alignment, degrees.
    pub rotation_deg: Vec<f64>,
    /// Relative rotation error of every registered pair, degrees.
    pub pair_rotation_deg: Vec<f64>,
    /// Relative translation-direction error of every registered pair, degrees.
    pub pair_translation_deg: Vec<f64>,
    /// The similarity estimate -> truth from the poses ([`pose_alignment`]; `None` with fewer than two
    /// registered views).
    pub alignment: Option<Similarity>,
}

/// Median of a slice (0 when empty).
pub fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let k = v.len() / 2;
    if v.len() % 2 == 1 {
        v[k]
    } else {
        0.5 * (v[k - 1] + v[k])
    }
}

/// Largest value (0 when empty).
pub fn max(values: &[f64]) -> f64 {
    values.iter().copied().fold(0.0, f64::max)
}

impl PoseErrors {
    /// Fraction of ground-truth views registered.
    pub fn registration_rate(&self) -> f64 {
        if self.num_views == 0 {
            0.0
        } else {
            self.num_registered as f64 / self.num_views as f64
        }
    }

    /// Area under the curve of the fraction of pairs whose max(rotation, translation-direction) error is
    /// below a threshold, from 0 to `threshold_deg`, normalised to [0, 1]. Unregistered views count as
    /// infinitely wrong pairs.
    pub fn auc(&self, threshold_deg: f64) -> f64 {
        let total_pairs = self.num_views * self.num_views.saturating_sub(1) / 2;
        if total_pairs == 0 || threshold_deg <= 0.0 {
            return 0.0;
        }
        // recall(e) = #(pair errors <= e) / pairs is a step function; its integral over [0, T] divided by T is
        // the sum over pairs below T of (T - error) / T, over the number of pairs.
        let area: f64 = self
            .pair_rotation_deg
            .iter()
            .zip(&self.pair_translation_deg)
            .map(|(r, t)| r.max(*t))
            .filter(|&e| e < threshold_deg)
            .map(|e| (threshold_deg - e) / threshold_deg)
            .sum();
        area / total_pairs as f64
    }
}

/// Scores the registered views of `estimate` against `truth`, matching views by name.
pub fn pose_errors(estimate: &Reconstruction, truth: &Reconstruction) -> PoseErrors {
    let mut pairs: Vec<(Rigid3, Rigid3)> = Vec::new();
    let mut num_views = 0;
    for view in truth.views.values() {
        let Some(gt) = view.cam_from_world else {
            continue;
        };
        num_views += 1;
        if let Some((_, v)) = estimate.view_by_name(&view.name) {
            if let Some(est) = v.cam_from_world {
                pairs.push((est, gt));
            }
        }
    }
    let mut errors = PoseErrors {
        num_views,
        num_registered: pairs.len(),
        ..Default::default()
    };
    for (i, (ei, gi)) in pairs.iter().enumerate() {
        for (ej, gj) in &pairs[..i] {
            let rel_e = *ei * ej.inverse();
            let rel_g = *gi * gj.inverse();
            errors
                .pair_rotation_deg
                .push(rel_e.rotation_angle_deg_to(&rel_g));
            errors
                .pair_translation_deg
                .push(angle_between_deg(&rel_e.translation, &rel_g.translation));
        }
    }
    errors.alignment = pose_alignment(&pairs);
    if let Some(align) = rotation_alignment(&pairs) {
        for (e, g) in &pairs {
            let aligned = e.rotation * align.inverse();
            errors
                .rotation_deg
                .push(aligned.angle_to(&g.rotation).to_degrees());
        }
    }
    errors
}

/// The similarity estimate -> truth from poses: the rotation from the orientations ([`rotation_alignment`]),
/// then scale and translation from the camera centres by least squares. Unlike [`umeyama`] on the centres
/// alone it is well determined when the centres are nearly collinear (a walk along a line), where the
/// rotation about the line is free.
pub fn pose_alignment(pairs: &[(Rigid3, Rigid3)]) -> Option<Similarity> {
    if pairs.len() < 2 {
        return None;
    }
    let rotation = rotation_alignment(pairs)?;
    let n = pairs.len() as f64;
    let ce: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|(e, _)| rotation * e.camera_center())
        .collect();
    let cg: Vec<Vector3<f64>> = pairs.iter().map(|(_, g)| g.camera_center()).collect();
    let me = ce.iter().sum::<Vector3<f64>>() / n;
    let mg = cg.iter().sum::<Vector3<f64>>() / n;
    let den: f64 = ce.iter().map(|c| (c - me).norm_squared()).sum();
    if den < 1e-18 {
        return None;
    }
    let scale = ce
        .iter()
        .zip(&cg)
        .map(|(e, g)| (e - me).dot(&(g - mg)))
        .sum::<f64>()
        / den;
    Some(Similarity {
        scale,
        rigid: Rigid3::new(rotation, mg - me * scale),
    })
}

/// The world rotation `A` that best aligns the orientations (`R_est A^T ~ R_gt` for every view): the
/// chordal mean of `R_gt^T R_est` (quaternions averaged with consistent signs), `None` without views.
/// Camera centres alone align orientations poorly when the centres lie on a short arc.
fn rotation_alignment(pairs: &[(Rigid3, Rigid3)]) -> Option<UnitQuaternion<f64>> {
    if pairs.is_empty() {
        return None;
    }
    let qs: Vec<UnitQuaternion<f64>> = pairs
        .iter()
        .map(|(e, g)| g.rotation.inverse() * e.rotation)
        .collect();
    let reference = qs[0].coords;
    let mut sum = nalgebra::Vector4::zeros();
    for q in &qs {
        let c = q.coords;
        sum += if c.dot(&reference) < 0.0 { -c } else { c };
    }
    (sum.norm() > 1e-12)
        .then(|| UnitQuaternion::from_quaternion(nalgebra::Quaternion::from_vector(sum)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Camera, PinholeCamera};
    use crate::reconstruction::View;

    fn rec(poses: &[Rigid3]) -> Reconstruction {
        let mut r = Reconstruction::default();
        r.cameras
            .insert(1, Camera::Pinhole(PinholeCamera::centered(64, 48, 50.0)));
        for (i, p) in poses.iter().enumerate() {
            r.views.insert(
                i as u32 + 1,
                View {
                    name: format!("{i}.png"),
                    camera_id: 1,
                    cam_from_world: Some(*p),
                    observations: Vec::new(),
                },
            );
        }
        r
    }

    fn poses() -> Vec<Rigid3> {
        (0..6)
            .map(|i| {
                let a = i as f64 * 0.3;
                Rigid3::new(
                    UnitQuaternion::from_euler_angles(0.1 * a, a, -0.2 * a),
                    Vector3::new(a.sin(), 0.3 * a, 4.0 + a.cos()),
                )
            })
            .collect()
    }

    #[test]
    fn umeyama_recovers_a_similarity() {
        let truth = Similarity {
            scale: 2.5,
            rigid: Rigid3::new(
                UnitQuaternion::from_euler_angles(0.4, -0.2, 1.0),
                Vector3::new(1.0, -2.0, 0.5),
            ),
        };
        let src: Vec<Vector3<f64>> = (0..10)
            .map(|i| Vector3::new(i as f64, (i * i) as f64 * 0.1, (i as f64).sin()))
            .collect();
        let dst: Vec<Vector3<f64>> = src.iter().map(|x| truth.apply(x)).collect();
        let est = umeyama(&src, &dst).unwrap();
        assert!((est.scale - 2.5).abs() < 1e-9);
        for (s, d) in src.iter().zip(&dst) {
            assert!((est.apply(s) - d).norm() < 1e-9);
        }
    }

    #[test]
    fn a_scaled_and_moved_copy_has_zero_error_and_a_perturbed_one_does_not() {
        let truth = rec(&poses());
        let mut moved = truth.clone();
        moved.transform_world(
            0.3,
            &Rigid3::new(
                UnitQuaternion::from_euler_angles(1.0, 0.5, -0.3),
                Vector3::new(3.0, 1.0, -1.0),
            ),
        );
        let e = pose_errors(&moved, &truth);
        assert_eq!((e.num_views, e.num_registered), (6, 6));
        let a = e.alignment.unwrap();
        assert!((a.scale - 1.0 / 0.3).abs() < 1e-9, "{a:?}");
        for (v, w) in moved.views.values().zip(truth.views.values()) {
            let c = a.apply(&v.cam_from_world.unwrap().camera_center());
            assert!((c - w.cam_from_world.unwrap().camera_center()).norm() < 1e-9);
        }
        assert!(max(&e.rotation_deg) < 1e-6, "{e:?}");
        assert!(max(&e.pair_rotation_deg) < 1e-6 && max(&e.pair_translation_deg) < 1e-6);
        assert!((e.auc(5.0) - 1.0).abs() < 1e-6);
        // Rotate one view by 2 degrees: its pairs show it.
        let mut bad = moved.clone();
        let v = bad.views.get_mut(&3).unwrap();
        let p = v.cam_from_world.unwrap();
        v.cam_from_world = Some(Rigid3::new(
            UnitQuaternion::from_euler_angles(0.0, 2f64.to_radians(), 0.0) * p.rotation,
            p.translation,
        ));
        let e = pose_errors(&bad, &truth);
        assert!((max(&e.pair_rotation_deg) - 2.0).abs() < 1e-6, "{e:?}");
        // The 10 pairs without view 3 are exact; the 5 with it are not.
        assert!(
            e.auc(5.0) < 0.99 && e.auc(5.0) >= 10.0 / 15.0 - 1e-9,
            "{}",
            e.auc(5.0)
        );
        // An unregistered view lowers the registration rate and the AUC.
        bad.views.get_mut(&2).unwrap().cam_from_world = None;
        let e = pose_errors(&bad, &truth);
        assert!((e.registration_rate() - 5.0 / 6.0).abs() < 1e-12);
        assert!(e.auc(30.0) <= 10.0 / 15.0 + 1e-9);
    }

    #[test]
    fn median_and_max() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(max(&[1.0, 5.0, 2.0]), 5.0);
        assert_eq!(median(&[]), 0.0);
    }
}
