//! `DepthMap`: z-depth per pixel (f32, 0 = invalid), with back-projection to 3D points.

use nalgebra::{Point2, Vector3};

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::rigid3::Rigid3;

/// z-depth (distance along the camera's optical axis) per pixel, row-major; 0 (or non-finite) = invalid.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height` depths.
    pub depth: Vec<f32>,
}

impl DepthMap {
    /// An all-invalid depth map.
    pub fn invalid(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            depth: vec![0.0; width as usize * height as usize],
        }
    }

    /// From raw parts.
    ///
    /// # Errors
    /// [`Error::Invalid`] when the length does not match the size.
    pub fn from_vec(width: u32, height: u32, depth: Vec<f32>) -> Result<Self> {
        if depth.len() != width as usize * height as usize {
            return Err(Error::invalid(
                "depth map",
                format!(
                    "{width}x{height} needs {} values, got {}",
                    width * height,
                    depth.len()
                ),
            ));
        }
        Ok(Self {
            width,
            height,
            depth,
        })
    }

    /// Depth at pixel (x, y), `None` when invalid.
    #[inline]
    pub fn get(&self, x: u32, y: u32) -> Option<f32> {
        let d = self.depth[(y * self.width + x) as usize];
        (d > 0.0 && d.is_finite()).then_some(d)
    }

    /// Whether a stored value counts as valid.
    #[inline]
    pub fn is_valid_value(d: f32) -> bool {
        d > 0.0 && d.is_finite()
    }

    /// Number of valid pixels.
    pub fn valid_count(&self) -> usize {
        self.depth
            .iter()
            .filter(|&&d| Self::is_valid_value(d))
            .count()
    }

    /// (min, max) of the valid depths, `None` if there are none.
    pub fn valid_range(&self) -> Option<(f32, f32)> {
        self.depth
            .iter()
            .copied()
            .filter(|&d| Self::is_valid_value(d))
            .fold(None, |acc, d| match acc {
                None => Some((d, d)),
                Some((lo, hi)) => Some((lo.min(d), hi.max(d))),
            })
    }

    /// The 3D point seen at pixel (x, y), in camera coordinates, `None` when the depth is invalid.
    /// The ray passes through the pixel centre (x + 0.5, y + 0.5).
    pub fn point_in_cam(&self, x: u32, y: u32, camera: &Camera) -> Option<Vector3<f64>> {
        let d = f64::from(self.get(x, y)?);
        let ray = camera.ray_in_cam(Point2::new(f64::from(x) + 0.5, f64::from(y) + 0.5));
        Some(ray * d)
    }

    /// Every valid pixel back-projected to world coordinates, with its pixel index `y * width + x`.
    pub fn points_in_world(
        &self,
        camera: &Camera,
        cam_from_world: &Rigid3,
    ) -> Vec<(usize, Vector3<f64>)> {
        let world_from_cam = cam_from_world.inverse();
        let mut out = Vec::with_capacity(self.valid_count());
        for y in 0..self.height {
            for x in 0..self.width {
                if let Some(p) = self.point_in_cam(x, y, camera) {
                    out.push((
                        (y * self.width + x) as usize,
                        world_from_cam.transform_vector_point(&p),
                    ));
                }
            }
        }
        out
    }

    /// Depths multiplied by `s` (a change of scene units).
    pub fn scaled(&self, s: f32) -> DepthMap {
        DepthMap {
            width: self.width,
            height: self.height,
            depth: self.depth.iter().map(|d| d * s).collect(),
        }
    }

    /// Nearest-neighbour resize (depth is never interpolated across edges here).
    pub fn resized_nearest(&self, width: u32, height: u32) -> DepthMap {
        let mut out = DepthMap::invalid(width, height);
        for y in 0..height {
            let sy =
                ((u64::from(y) * 2 + 1) * u64::from(self.height) / (2 * u64::from(height))) as u32;
            for x in 0..width {
                let sx = ((u64::from(x) * 2 + 1) * u64::from(self.width) / (2 * u64::from(width)))
                    as u32;
                out.depth[(y * width + x) as usize] = self.depth
                    [(sy.min(self.height - 1) * self.width + sx.min(self.width - 1)) as usize];
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::PinholeCamera;
    use nalgebra::UnitQuaternion;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn back_projection_then_projection_returns_the_pixel(x in 0u32..64, y in 0u32..48, d in 0.1f32..50.0,
                                                              w in prop::array::uniform3(-1.0f64..1.0)) {
            let cam = Camera::Pinhole(PinholeCamera::centered(64, 48, 60.0));
            let mut dm = DepthMap::invalid(64, 48);
            dm.depth[(y * 64 + x) as usize] = d;
            let pose = Rigid3::new(UnitQuaternion::from_scaled_axis(w.into()), Vector3::new(0.3, -1.0, 2.0));
            let pts = dm.points_in_world(&cam, &pose);
            prop_assert_eq!(pts.len(), 1);
            let p_cam = pose.transform_vector_point(&pts[0].1);
            prop_assert!((p_cam.z - f64::from(d)).abs() < 1e-4 * f64::from(d));
            let px = cam.project(&p_cam).unwrap();
            prop_assert!((px.x - (f64::from(x) + 0.5)).abs() < 1e-6);
            prop_assert!((px.y - (f64::from(y) + 0.5)).abs() < 1e-6);
        }
    }

    #[test]
    fn invalid_values_and_range() {
        let dm = DepthMap::from_vec(2, 2, vec![0.0, 2.0, f32::NAN, 5.0]).unwrap();
        assert_eq!(dm.valid_count(), 2);
        assert_eq!(dm.valid_range(), Some((2.0, 5.0)));
        assert_eq!(dm.get(0, 1), None);
        assert!(DepthMap::from_vec(2, 2, vec![1.0]).is_err());
        let r = dm.resized_nearest(4, 4);
        assert_eq!(r.depth[3], 2.0);
    }
}
