//! `Rigid3`: a rigid transform (unit quaternion + translation), the only pose type in sfm.
//!
//! Naming follows COLMAP: `b_from_a` maps points in frame a to frame b, `x_in_b = b_from_a * x_in_a`;
//! `cam_from_world` is COLMAP's world-to-camera pose (`x_cam = R x_world + t`).
//! `exp`/`log` are the SE(3) exponential and logarithm (Barfoot, *State Estimation for Robotics*, §7.1.9),
//! with tangent vectors ordered (ω, ρ): rotation first, then translation.

use std::ops::Mul;

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Point3, Rotation3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// A rigid transform `x -> R x + t` stored as a unit quaternion and a translation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rigid3 {
    /// Rotation R.
    pub rotation: UnitQuaternion<f64>,
    /// Translation t.
    pub translation: Vector3<f64>,
}

impl Default for Rigid3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Rigid3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// A transform from its parts.
    pub fn new(rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// The inverse transform (`a_from_b` for a `b_from_a`).
    pub fn inverse(&self) -> Self {
        let rotation = self.rotation.inverse();
        Self {
            rotation,
            translation: -(rotation * self.translation),
        }
    }

    /// Applies the transform to a point: `R p + t`.
    pub fn transform_point(&self, point: &Point3<f64>) -> Point3<f64> {
        self.rotation * point + self.translation
    }

    /// Applies the transform to a point given as a vector.
    pub fn transform_vector_point(&self, point: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * point + self.translation
    }

    /// Rotates a direction (no translation).
    pub fn rotate_vector(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * v
    }

    /// The rotation as a 3x3 matrix.
    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        self.rotation.to_rotation_matrix().into_inner()
    }

    /// `[R | t]` as a 3x4 matrix.
    pub fn to_matrix3x4(&self) -> Matrix3x4<f64> {
        let mut m = Matrix3x4::zeros();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&self.rotation_matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// The homogeneous 4x4 matrix.
    pub fn to_matrix4(&self) -> Matrix4<f64> {
        self.to_homogeneous()
    }

    /// The homogeneous 4x4 matrix.
    pub fn to_homogeneous(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 4>(0, 0)
            .copy_from(&self.to_matrix3x4());
        m
    }

    /// From `[R | t]`. The rotation block is projected onto SO(3) (nearest rotation), so slightly
    /// non-orthogonal input is accepted.
    pub fn from_matrix3x4(m: &Matrix3x4<f64>) -> Self {
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_eps(
            &r,
            1e-12,
            100,
            Rotation3::identity(),
        ));
        Self {
            rotation,
            translation: m.fixed_view::<3, 1>(0, 3).into_owned(),
        }
    }

    /// From a homogeneous 4x4 matrix (its last row is ignored).
    pub fn from_matrix4(m: &Matrix4<f64>) -> Self {
        Self::from_matrix3x4(&m.fixed_view::<3, 4>(0, 0).into_owned())
    }

    /// The centre of a camera whose pose this is (`cam_from_world`): `-R^T t`, in world coordinates.
    pub fn camera_center(&self) -> Vector3<f64> {
        -(self.rotation.inverse() * self.translation)
    }

    /// The SE(3) exponential of a tangent vector (ω, ρ).
    pub fn exp(xi: &Vector6<f64>) -> Self {
        let omega = Vector3::new(xi[0], xi[1], xi[2]);
        let rho = Vector3::new(xi[3], xi[4], xi[5]);
        let rotation = UnitQuaternion::from_scaled_axis(omega);
        Self {
            rotation,
            translation: left_jacobian_so3(&omega) * rho,
        }
    }

    /// The SE(3) logarithm, the inverse of [`Rigid3::exp`] for rotation angles below π.
    pub fn log(&self) -> Vector6<f64> {
        let omega = self.rotation.scaled_axis();
        let rho = inverse_left_jacobian_so3(&omega) * self.translation;
        Vector6::new(omega.x, omega.y, omega.z, rho.x, rho.y, rho.z)
    }

    /// Angle of the relative rotation between two transforms, in degrees.
    pub fn rotation_angle_deg_to(&self, other: &Rigid3) -> f64 {
        self.rotation.angle_to(&other.rotation).to_degrees()
    }

    /// Angle between the translation directions of two transforms, in degrees (0 when either is ~zero).
    pub fn translation_direction_angle_deg_to(&self, other: &Rigid3) -> f64 {
        angle_between_deg(&self.translation, &other.translation)
    }
}

impl Mul for Rigid3 {
    type Output = Rigid3;

    /// Composition: `(c_from_b * b_from_a) = c_from_a`.
    fn mul(self, rhs: Rigid3) -> Rigid3 {
        Rigid3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation * rhs.translation + self.translation,
        }
    }
}

impl Mul<&Rigid3> for &Rigid3 {
    type Output = Rigid3;

    fn mul(self, rhs: &Rigid3) -> Rigid3 {
        *self * *rhs
    }
}

/// Angle between two vectors in degrees; 0 when either has (near) zero length.
pub fn angle_between_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let na = a.norm();
    let nb = b.norm();
    if na < 1e-15 || nb < 1e-15 {
        return 0.0;
    }
    let c = (a.dot(b) / (na * nb)).clamp(-1.0, 1.0);
    // atan2 of |a x b| and a.b is accurate at small angles, where acos is not.
    let s = a.cross(b).norm() / (na * nb);
    s.atan2(c).to_degrees()
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The left Jacobian of SO(3), `J(ω)`, so that `t = J ρ` in the SE(3) exponential.
fn left_jacobian_so3(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta = omega.norm();
    let w = skew(omega);
    if theta < 1e-6 {
        return Matrix3::identity() + 0.5 * w + w * w / 6.0;
    }
    let t2 = theta * theta;
    Matrix3::identity()
        + (1.0 - theta.cos()) / t2 * w
        + (theta - theta.sin()) / (t2 * theta) * w * w
}

fn inverse_left_jacobian_so3(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta = omega.norm();
    let w = skew(omega);
    if theta < 1e-6 {
        return Matrix3::identity() - 0.5 * w + w * w / 12.0;
    }
    let half = theta / 2.0;
    let cot = half.cos() / half.sin();
    Matrix3::identity() - 0.5 * w + (1.0 - half * cot) / (theta * theta) * w * w
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn arb_rigid() -> impl Strategy<Value = Rigid3> {
        (
            prop::array::uniform3(-2.0f64..2.0),
            prop::array::uniform3(-10.0f64..10.0),
        )
            .prop_map(|(w, t)| {
                Rigid3::new(
                    UnitQuaternion::from_scaled_axis(Vector3::from(w)),
                    Vector3::from(t),
                )
            })
    }

    fn close(a: &Rigid3, b: &Rigid3, tol: f64) -> bool {
        a.rotation.angle_to(&b.rotation) < tol && (a.translation - b.translation).norm() < tol
    }

    proptest! {
        #[test]
        fn inverse_composes_to_identity(a in arb_rigid()) {
            prop_assert!(close(&(a * a.inverse()), &Rigid3::identity(), 1e-9));
            prop_assert!(close(&(a.inverse() * a), &Rigid3::identity(), 1e-9));
        }

        #[test]
        fn composition_is_associative_and_acts_on_points(a in arb_rigid(), b in arb_rigid(), c in arb_rigid(),
                                                         p in prop::array::uniform3(-5.0f64..5.0)) {
            prop_assert!(close(&((a * b) * c), &(a * (b * c)), 1e-9));
            let p = Point3::from(Vector3::from(p));
            let lhs = (a * b).transform_point(&p);
            let rhs = a.transform_point(&b.transform_point(&p));
            prop_assert!((lhs - rhs).norm() < 1e-9);
        }

        #[test]
        fn exp_log_round_trip(w in prop::array::uniform3(-1.7f64..1.7), r in prop::array::uniform3(-5.0f64..5.0)) {
            let xi = Vector6::new(w[0], w[1], w[2], r[0], r[1], r[2]);
            let back = Rigid3::exp(&xi).log();
            prop_assert!((back - xi).norm() < 1e-9);
        }

        #[test]
        fn matrix_round_trips(a in arb_rigid()) {
            prop_assert!(close(&Rigid3::from_matrix3x4(&a.to_matrix3x4()), &a, 1e-9));
            prop_assert!(close(&Rigid3::from_matrix4(&a.to_matrix4()), &a, 1e-9));
        }
    }

    #[test]
    fn camera_center_maps_to_origin() {
        let cam_from_world = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.1, -0.3, 0.7),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let c = cam_from_world.camera_center();
        assert!(cam_from_world.transform_vector_point(&c).norm() < 1e-12);
    }

    #[test]
    fn exp_of_small_vectors_is_accurate() {
        let xi = Vector6::new(1e-9, -2e-9, 0.0, 0.1, 0.2, 0.3);
        let t = Rigid3::exp(&xi);
        assert_relative_eq!(t.translation, Vector3::new(0.1, 0.2, 0.3), epsilon = 1e-9);
        assert!((t.log() - xi).norm() < 1e-12);
    }

    #[test]
    fn distance_measures() {
        let a = Rigid3::identity();
        let b = Rigid3::new(
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 10f64.to_radians()),
            Vector3::new(0.0, 1.0, 0.0),
        );
        assert_relative_eq!(a.rotation_angle_deg_to(&b), 10.0, epsilon = 1e-9);
        let c = Rigid3::new(UnitQuaternion::identity(), Vector3::new(1.0, 0.0, 0.0));
        assert_relative_eq!(
            b.translation_direction_angle_deg_to(&c),
            90.0,
            epsilon = 1e-9
        );
        assert_relative_eq!(
            angle_between_deg(&Vector3::new(1.0, 0.0, 0.0), &Vector3::new(1.0, 1e-7, 0.0)),
            1e-7f64.to_degrees(),
            epsilon = 1e-15
        );
    }
}
