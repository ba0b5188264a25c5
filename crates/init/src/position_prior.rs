//! Position priors for bundle adjustment: a view's camera centre should lie near a measured position (a
//! GPS fix moved into the model's frame), with an isotropic standard deviation in metres — COLMAP's pose
//! priors (`mapper.use_prior_position`) in their simplest form. The residual `(C − p) / σ`, with
//! `C = −Rᵀt` the centre, is in standard deviations, so it weighs against reprojection errors in pixels as
//! a 1-pixel measurement would; a Huber loss at [`PRIOR_HUBER`] deviations keeps a bad fix from pulling
//! the model.

use nalgebra::{Matrix3x6, Vector3};
use sfm_core::Rigid3;

/// Huber threshold of a prior's residual, in standard deviations (3: a fix more than 3σ off counts
/// linearly).
pub const PRIOR_HUBER: f64 = 3.0;

/// A view's camera centre should be `position` (the model's frame) within `std_m`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PositionPrior {
    /// Index into the problem's views.
    pub view: usize,
    /// Where the camera centre was measured, in the model's frame.
    pub position: Vector3<f64>,
    /// The measurement's standard deviation per axis, in the model's units (> 0).
    pub std_m: f64,
}

impl PositionPrior {
    /// `(C − p) / σ` for `cam_from_world`.
    pub fn residual(&self, cam_from_world: &Rigid3) -> Vector3<f64> {
        (cam_from_world.inverse().translation - self.position) / self.std_m
    }

    /// The residual, its Jacobian with respect to the pose update of bundle adjustment (rotation
    /// `exp(w) R`, translation `t + dt`: columns w then dt) and its Huber weight.
    pub fn linearize(&self, cam_from_world: &Rigid3) -> (Vector3<f64>, Matrix3x6<f64>, f64) {
        let r = self.residual(cam_from_world);
        // C = −Rᵀ t moves by −Rᵀ[t]× w − Rᵀ dt to first order.
        let rt = cam_from_world.rotation_matrix().transpose();
        let t = cam_from_world.translation;
        let mut j = Matrix3x6::zeros();
        j.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-rt * t.cross_matrix() / self.std_m));
        j.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(-rt / self.std_m));
        (r, j, huber_weight(r.norm()))
    }

    /// The residual's Huber cost (`e²` within the threshold, linear beyond).
    pub fn cost(&self, cam_from_world: &Rigid3) -> f64 {
        let e = self.residual(cam_from_world).norm();
        if e <= PRIOR_HUBER {
            e * e
        } else {
            2.0 * PRIOR_HUBER * e - PRIOR_HUBER * PRIOR_HUBER
        }
    }
}

fn huber_weight(e: f64) -> f64 {
    if e <= PRIOR_HUBER {
        1.0
    } else {
        PRIOR_HUBER / e
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector6};

    #[test]
    fn the_jacobian_matches_finite_differences_of_the_update() {
        let pose = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.3, -0.7, 1.1),
            Vector3::new(2.0, -1.0, 4.0),
        );
        let prior = PositionPrior {
            view: 0,
            position: Vector3::new(1.0, 2.0, 3.0),
            std_m: 0.5,
        };
        let (r, j, w) = prior.linearize(&pose);
        assert_eq!(w, PRIOR_HUBER / r.norm());
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let moved = |s: f64| {
                let rot = UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2]) * s)
                    * pose.rotation;
                let t = pose.translation + Vector3::new(d[3], d[4], d[5]) * s;
                prior.residual(&Rigid3::new(rot, t))
            };
            let numeric = (moved(1.0) - moved(-1.0)) / (2.0 * h);
            assert!(
                (numeric - j.column(k)).norm() < 1e-6,
                "column {k}: {numeric} vs {}",
                j.column(k)
            );
        }
    }

    #[test]
    fn the_cost_is_quadratic_within_three_deviations_and_linear_beyond() {
        let pose = Rigid3::identity();
        let at = |x: f64| PositionPrior {
            view: 0,
            position: Vector3::new(x, 0.0, 0.0),
            std_m: 2.0,
        };
        assert!((at(4.0).cost(&pose) - 4.0).abs() < 1e-12); // 2σ: 2²
        assert!((at(20.0).cost(&pose) - (2.0 * 3.0 * 10.0 - 9.0)).abs() < 1e-12);
        // 10σ
    }
}
