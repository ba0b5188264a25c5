//! Camera paths typical of real captures: an orbit around an object, a handheld walk past a scene (small
//! baselines as in SUN3D/ScanNet), a sideways facade sweep, an aerial line. All return `cam_from_world`
//! poses (COLMAP convention: camera x right, y down, z forward) in a z-up world.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use crate::rigid3::Rigid3;
use crate::rng::Rng;

/// The pose of a camera at `eye` looking at `target`, with `up` pointing up in the image.
/// Falls back to another up vector when `up` is parallel to the viewing direction.
pub fn look_at(eye: Vector3<f64>, target: Vector3<f64>, up: Vector3<f64>) -> Rigid3 {
    let forward = (target - eye).normalize();
    let mut right = forward.cross(&up);
    if right.norm() < 1e-9 {
        right = forward.cross(&Vector3::y());
    }
    let right = right.normalize();
    let down = forward.cross(&right);
    let r = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_rows(&[
        right.transpose(),
        down.transpose(),
        forward.transpose(),
    ]));
    let rotation = UnitQuaternion::from_rotation_matrix(&r);
    Rigid3::new(rotation, -(rotation * eye))
}

/// Adds a small random rotation (handheld shake) of standard deviation `sigma_deg` about the camera centre.
pub fn jitter(pose: &Rigid3, sigma_deg: f64, rng: &mut Rng) -> Rigid3 {
    if sigma_deg <= 0.0 {
        return *pose;
    }
    let s = sigma_deg.to_radians();
    let w = Vector3::new(rng.normal() * s, rng.normal() * s, rng.normal() * s);
    let center = pose.camera_center();
    let rotation = UnitQuaternion::from_scaled_axis(w) * pose.rotation;
    Rigid3::new(rotation, -(rotation * center))
}

/// `n` cameras on a horizontal circle of `radius` at `height` around `center`, spanning `arc_deg`
/// degrees, all looking at `target`.
pub fn orbit(
    center: Vector3<f64>,
    target: Vector3<f64>,
    radius: f64,
    height: f64,
    arc_deg: f64,
    n: usize,
) -> Vec<Rigid3> {
    let full = (arc_deg - 360.0).abs() < 1e-9;
    let denom = if full {
        n as f64
    } else {
        (n.max(2) - 1) as f64
    };
    (0..n)
        .map(|i| {
            let a = (arc_deg * i as f64 / denom).to_radians();
            let eye = center + Vector3::new(radius * a.cos(), radius * a.sin(), height);
            look_at(eye, target, Vector3::z())
        })
        .collect()
}

/// A walk: the eye moves from `start` to `end` (with a gentle sideways and vertical sway) while the gaze
/// moves from `look_start` to `look_end`; `shake_deg` adds handheld rotation noise.
pub fn walk(
    start: Vector3<f64>,
    end: Vector3<f64>,
    look_start: Vector3<f64>,
    look_end: Vector3<f64>,
    n: usize,
    shake_deg: f64,
    rng: &mut Rng,
) -> Vec<Rigid3> {
    let dir = end - start;
    let side = dir
        .cross(&Vector3::z())
        .try_normalize(1e-12)
        .unwrap_or(Vector3::x());
    (0..n)
        .map(|i| {
            let t = if n > 1 {
                i as f64 / (n - 1) as f64
            } else {
                0.0
            };
            let sway = 0.06 * (t * std::f64::consts::TAU * 1.5).sin();
            let bob = 0.03 * (t * std::f64::consts::TAU * 3.0).sin();
            let eye = start + dir * t + side * sway + Vector3::new(0.0, 0.0, bob);
            let target = look_start + (look_end - look_start) * t;
            jitter(&look_at(eye, target, Vector3::z()), shake_deg, rng)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_puts_target_on_the_optical_axis_and_up_up() {
        let eye = Vector3::new(1.0, -4.0, 1.5);
        let target = Vector3::new(0.0, 0.0, 0.5);
        let pose = look_at(eye, target, Vector3::z());
        let t = pose.transform_vector_point(&target);
        assert!(t.x.abs() < 1e-9 && t.y.abs() < 1e-9 && t.z > 0.0);
        // A point above the target appears higher in the image (smaller y).
        let above = pose.transform_vector_point(&(target + Vector3::new(0.0, 0.0, 1.0)));
        assert!(above.y < 0.0);
        assert!((pose.camera_center() - eye).norm() < 1e-9);
    }

    #[test]
    fn orbit_keeps_radius_and_walk_step_is_even() {
        let poses = orbit(Vector3::zeros(), Vector3::zeros(), 3.0, 1.0, 360.0, 12);
        for p in &poses {
            let c = p.camera_center();
            assert!(((c.x * c.x + c.y * c.y).sqrt() - 3.0).abs() < 1e-9);
        }
        let mut rng = Rng::new(0);
        let w = walk(
            Vector3::zeros(),
            Vector3::new(3.0, 0.0, 0.0),
            Vector3::new(0.0, 5.0, 0.0),
            Vector3::new(3.0, 5.0, 0.0),
            11,
            0.5,
            &mut rng,
        );
        let step = (w[1].camera_center() - w[0].camera_center()).norm();
        assert!(step > 0.25 && step < 0.4, "{step}");
    }
}
