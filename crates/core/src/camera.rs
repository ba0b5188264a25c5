//! Camera models, with COLMAP's names, parameters and distortion functions (`src/colmap/sensor/models.h`):
//! `PINHOLE` and `SIMPLE_RADIAL` (the two the pipeline estimates by default), and `SIMPLE_PINHOLE`,
//! `RADIAL`, `OPENCV` and `OPENCV_FISHEYE` as [`LensCamera`]s; behind one small enum.
//!
//! Pixel convention (COLMAP's): the centre of the top-left pixel is at (0.5, 0.5); a pixel (col, row) covers
//! [col, col + 1) x [row, row + 1). A principal point at (width / 2, height / 2) is the image centre.
//! `img_from_cam` maps normalised camera coordinates (x/z, y/z) to pixels; `cam_from_img` inverts it.

use nalgebra::{Matrix3, Point2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A pinhole camera: focal lengths and principal point in pixels, and the image size it applies to.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

/// COLMAP's `SIMPLE_RADIAL`: one focal length, principal point and one radial coefficient k1,
/// `distorted = undistorted * (1 + k1 r^2)` in normalised coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimpleRadialCamera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length, pixels.
    pub f: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Radial distortion coefficient (dimensionless).
    pub k1: f64,
}

/// The lens of a [`LensCamera`], with its coefficients (normalised units), as COLMAP defines them.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "lens", rename_all = "snake_case")]
pub enum LensModel {
    /// `SIMPLE_PINHOLE` (f, cx, cy): no distortion, one focal length.
    SimplePinhole,
    /// `RADIAL` (f, cx, cy, k1, k2): `d = u (1 + k1 r^2 + k2 r^4)`.
    Radial {
        /// r^2 coefficient.
        k1: f64,
        /// r^4 coefficient.
        k2: f64,
    },
    /// `OPENCV` (fx, fy, cx, cy, k1, k2, p1, p2): radial k1, k2 and tangential p1, p2 (Brown-Conrady).
    OpenCv {
        /// r^2 coefficient.
        k1: f64,
        /// r^4 coefficient.
        k2: f64,
        /// First tangential coefficient.
        p1: f64,
        /// Second tangential coefficient.
        p2: f64,
    },
    /// `OPENCV_FISHEYE` (fx, fy, cx, cy, k1, k2, k3, k4): equidistant, `theta_d = theta (1 + k1 theta^2
    /// + k2 theta^4 + k3 theta^6 + k4 theta^8)` with `theta = atan(r)`.
    OpenCvFisheye {
        /// theta^2 coefficient.
        k1: f64,
        /// theta^4 coefficient.
        k2: f64,
        /// theta^6 coefficient.
        k3: f64,
        /// theta^8 coefficient.
        k4: f64,
    },
}

impl LensModel {
    /// Whether the model has one focal length (fx = fy): `SIMPLE_PINHOLE` and `RADIAL`.
    pub fn single_focal(&self) -> bool {
        matches!(self, LensModel::SimplePinhole | LensModel::Radial { .. })
    }

    /// The distortion coefficients in COLMAP's order.
    pub fn coefficients(&self) -> Vec<f64> {
        match *self {
            LensModel::SimplePinhole => Vec::new(),
            LensModel::Radial { k1, k2 } => vec![k1, k2],
            LensModel::OpenCv { k1, k2, p1, p2 } => vec![k1, k2, p1, p2],
            LensModel::OpenCvFisheye { k1, k2, k3, k4 } => vec![k1, k2, k3, k4],
        }
    }

    /// Normalised undistorted coordinates to normalised distorted ones.
    pub fn distort(&self, u: Vector2<f64>) -> Vector2<f64> {
        match *self {
            LensModel::SimplePinhole => u,
            LensModel::Radial { k1, k2 } => {
                let r2 = u.norm_squared();
                u * (1.0 + k1 * r2 + k2 * r2 * r2)
            }
            LensModel::OpenCv { k1, k2, p1, p2 } => {
                let (x, y) = (u.x, u.y);
                let r2 = x * x + y * y;
                let radial = 1.0 + k1 * r2 + k2 * r2 * r2;
                Vector2::new(
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y),
                )
            }
            LensModel::OpenCvFisheye { k1, k2, k3, k4 } => {
                let r = u.norm();
                if r < 1e-12 {
                    return u;
                }
                let theta = r.atan();
                let t2 = theta * theta;
                let theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
                u * (theta_d / r)
            }
        }
    }

    /// Inverts [`LensModel::distort`] by Newton steps with a finite-difference Jacobian (COLMAP's
    /// iterative undistortion); returns the last iterate where it does not converge.
    pub fn undistort(&self, d: Vector2<f64>) -> Vector2<f64> {
        if matches!(self, LensModel::SimplePinhole) {
            return d;
        }
        let mut u = d;
        for _ in 0..100 {
            let h = 1e-7 * u.norm().max(1.0);
            let fx = (self.distort(u + Vector2::new(h, 0.0))
                - self.distort(u - Vector2::new(h, 0.0)))
                / (2.0 * h);
            let fy = (self.distort(u + Vector2::new(0.0, h))
                - self.distort(u - Vector2::new(0.0, h)))
                / (2.0 * h);
            let j = nalgebra::Matrix2::from_columns(&[fx, fy]);
            let Some(j_inv) = j.try_inverse() else {
                break;
            };
            let step = j_inv * (self.distort(u) - d);
            u -= step;
            if step.norm_squared() < 1e-28 {
                break;
            }
        }
        u
    }
}

/// One of COLMAP's further camera models: focal lengths, principal point and a [`LensModel`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LensCamera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels (equal to `fx` for single-focal models).
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// The lens.
    pub model: LensModel,
}

/// A camera model; the enum keeps the set closed and matchable.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum Camera {
    /// [`PinholeCamera`] (COLMAP `PINHOLE`).
    Pinhole(PinholeCamera),
    /// [`SimpleRadialCamera`] (COLMAP `SIMPLE_RADIAL`).
    SimpleRadial(SimpleRadialCamera),
    /// [`LensCamera`] (COLMAP `SIMPLE_PINHOLE`, `RADIAL`, `OPENCV`, `OPENCV_FISHEYE`).
    Lens(LensCamera),
}

/// COLMAP's camera models as its binary files number them (`src/colmap/sensor/models.h`): id, name, number
/// of parameters. sfm reads and writes the ones [`Camera::from_colmap`] accepts; the others are listed so
/// that a model using one gets an error naming it.
pub const COLMAP_MODELS: [(i32, &str, usize); 12] = [
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

/// COLMAP's focal-length prior for an unknown camera: `1.2 * max(width, height)`.
pub fn default_focal_length_px(width: u32, height: u32) -> f64 {
    1.2 * f64::from(width.max(height))
}

impl PinholeCamera {
    /// A pinhole camera with equal focal lengths and the principal point at the image centre.
    pub fn centered(width: u32, height: u32, focal_px: f64) -> Self {
        Self {
            width,
            height,
            fx: focal_px,
            fy: focal_px,
            cx: f64::from(width) / 2.0,
            cy: f64::from(height) / 2.0,
        }
    }

    /// The 3x3 calibration matrix K.
    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }
}

impl Camera {
    /// Checks that sizes are non-zero, focal lengths positive and every value finite.
    ///
    /// # Errors
    /// [`Error::Invalid`] naming the bad value.
    pub fn validate(&self) -> Result<()> {
        let (w, h) = self.size();
        if w == 0 || h == 0 {
            return Err(Error::invalid("camera", format!("image size {w}x{h}")));
        }
        let params = self.params();
        if params.iter().any(|p| !p.is_finite()) {
            return Err(Error::invalid(
                "camera",
                format!("non-finite parameter in {params:?}"),
            ));
        }
        let (fx, fy) = self.focal_lengths();
        if fx <= 0.0 || fy <= 0.0 {
            return Err(Error::invalid(
                "camera",
                format!("focal length must be positive, got fx={fx}, fy={fy}"),
            ));
        }
        Ok(())
    }

    /// Image size (width, height) in pixels.
    pub fn size(&self) -> (u32, u32) {
        match self {
            Camera::Pinhole(c) => (c.width, c.height),
            Camera::SimpleRadial(c) => (c.width, c.height),
            Camera::Lens(c) => (c.width, c.height),
        }
    }

    /// Focal lengths (fx, fy) in pixels.
    pub fn focal_lengths(&self) -> (f64, f64) {
        match self {
            Camera::Pinhole(c) => (c.fx, c.fy),
            Camera::SimpleRadial(c) => (c.f, c.f),
            Camera::Lens(c) => (c.fx, c.fy),
        }
    }

    /// The same camera with focal length `focal_px` (both fx and fy for a pinhole; aspect ratio and
    /// everything else kept: fy scales with fx).
    pub fn with_focal_length(&self, focal_px: f64) -> Camera {
        match self {
            Camera::Pinhole(c) => Camera::Pinhole(PinholeCamera {
                fx: focal_px,
                fy: c.fy * focal_px / c.fx,
                ..*c
            }),
            Camera::SimpleRadial(c) => {
                Camera::SimpleRadial(SimpleRadialCamera { f: focal_px, ..*c })
            }
            Camera::Lens(c) => Camera::Lens(LensCamera {
                fx: focal_px,
                fy: c.fy * focal_px / c.fx,
                ..*c
            }),
        }
    }

    /// Principal point (cx, cy) in pixels.
    pub fn principal_point(&self) -> (f64, f64) {
        match self {
            Camera::Pinhole(c) => (c.cx, c.cy),
            Camera::SimpleRadial(c) => (c.cx, c.cy),
            Camera::Lens(c) => (c.cx, c.cy),
        }
    }

    /// The calibration matrix K, ignoring distortion.
    pub fn k_matrix(&self) -> Matrix3<f64> {
        let (fx, fy) = self.focal_lengths();
        let (cx, cy) = self.principal_point();
        Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0)
    }

    /// COLMAP model name as written in `cameras.txt`.
    pub fn model_name(&self) -> &'static str {
        match self {
            Camera::Pinhole(_) => "PINHOLE",
            Camera::SimpleRadial(_) => "SIMPLE_RADIAL",
            Camera::Lens(c) => match c.model {
                LensModel::SimplePinhole => "SIMPLE_PINHOLE",
                LensModel::Radial { .. } => "RADIAL",
                LensModel::OpenCv { .. } => "OPENCV",
                LensModel::OpenCvFisheye { .. } => "OPENCV_FISHEYE",
            },
        }
    }

    /// COLMAP's numeric id of this model (`cameras.bin`).
    pub fn colmap_model_id(&self) -> i32 {
        let name = self.model_name();
        COLMAP_MODELS
            .iter()
            .find(|(_, n, _)| *n == name)
            .map_or(-1, |(id, _, _)| *id)
    }

    /// Parameters in COLMAP's order for this model.
    pub fn params(&self) -> Vec<f64> {
        match self {
            Camera::Pinhole(c) => vec![c.fx, c.fy, c.cx, c.cy],
            Camera::SimpleRadial(c) => vec![c.f, c.cx, c.cy, c.k1],
            Camera::Lens(c) => {
                let mut p = if c.model.single_focal() {
                    vec![c.fx, c.cx, c.cy]
                } else {
                    vec![c.fx, c.fy, c.cx, c.cy]
                };
                p.extend(c.model.coefficients());
                p
            }
        }
    }

    /// Builds a camera from a COLMAP model name and its parameters (in COLMAP's order).
    ///
    /// # Errors
    /// [`Error::Invalid`] for a model sfm does not support or the wrong number of parameters.
    pub fn from_colmap(model: &str, width: u32, height: u32, params: &[f64]) -> Result<Self> {
        const SUPPORTED: &str =
            "SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, OPENCV_FISHEYE";
        let Some(&(_, _, want)) = COLMAP_MODELS
            .iter()
            .find(|(_, n, _)| *n == model)
            .filter(|(id, _, _)| *id <= 5)
        else {
            return Err(Error::invalid(
                "camera model",
                format!("{model} (supported: {SUPPORTED})"),
            ));
        };
        if params.len() != want {
            return Err(Error::invalid(
                "camera parameters",
                format!("{model} takes {want} parameters, got {}", params.len()),
            ));
        }
        let p = params;
        let lens = |fx: f64, fy: f64, cx: f64, cy: f64, model: LensModel| {
            Camera::Lens(LensCamera {
                width,
                height,
                fx,
                fy,
                cx,
                cy,
                model,
            })
        };
        let camera = match model {
            "PINHOLE" => Camera::Pinhole(PinholeCamera {
                width,
                height,
                fx: p[0],
                fy: p[1],
                cx: p[2],
                cy: p[3],
            }),
            "SIMPLE_RADIAL" => Camera::SimpleRadial(SimpleRadialCamera {
                width,
                height,
                f: p[0],
                cx: p[1],
                cy: p[2],
                k1: p[3],
            }),
            "SIMPLE_PINHOLE" => lens(p[0], p[0], p[1], p[2], LensModel::SimplePinhole),
            "RADIAL" => lens(
                p[0],
                p[0],
                p[1],
                p[2],
                LensModel::Radial { k1: p[3], k2: p[4] },
            ),
            "OPENCV" => lens(
                p[0],
                p[1],
                p[2],
                p[3],
                LensModel::OpenCv {
                    k1: p[4],
                    k2: p[5],
                    p1: p[6],
                    p2: p[7],
                },
            ),
            _ => lens(
                p[0],
                p[1],
                p[2],
                p[3],
                LensModel::OpenCvFisheye {
                    k1: p[4],
                    k2: p[5],
                    k3: p[6],
                    k4: p[7],
                },
            ),
        };
        camera.validate()?;
        Ok(camera)
    }

    /// Normalised camera coordinates (x/z, y/z) to pixel coordinates, applying distortion.
    pub fn img_from_cam(&self, normalized: Vector2<f64>) -> Point2<f64> {
        match self {
            Camera::Pinhole(c) => {
                Point2::new(c.fx * normalized.x + c.cx, c.fy * normalized.y + c.cy)
            }
            Camera::SimpleRadial(c) => {
                let r2 = normalized.norm_squared();
                let d = normalized * (1.0 + c.k1 * r2);
                Point2::new(c.f * d.x + c.cx, c.f * d.y + c.cy)
            }
            Camera::Lens(c) => {
                let d = c.model.distort(normalized);
                Point2::new(c.fx * d.x + c.cx, c.fy * d.y + c.cy)
            }
        }
    }

    /// Pixel coordinates to normalised, undistorted camera coordinates (the inverse of
    /// [`Camera::img_from_cam`]; distortion is removed by Newton iteration).
    pub fn cam_from_img(&self, pixel: Point2<f64>) -> Vector2<f64> {
        match self {
            Camera::Pinhole(c) => Vector2::new((pixel.x - c.cx) / c.fx, (pixel.y - c.cy) / c.fy),
            Camera::SimpleRadial(c) => {
                let distorted = Vector2::new((pixel.x - c.cx) / c.f, (pixel.y - c.cy) / c.f);
                undistort_simple_radial(distorted, c.k1)
            }
            Camera::Lens(c) => c.model.undistort(Vector2::new(
                (pixel.x - c.cx) / c.fx,
                (pixel.y - c.cy) / c.fy,
            )),
        }
    }

    /// Projects a point in camera coordinates to pixels; `None` behind (or on) the camera plane.
    pub fn project(&self, point_in_cam: &Vector3<f64>) -> Option<Point2<f64>> {
        if point_in_cam.z <= f64::EPSILON {
            return None;
        }
        Some(self.img_from_cam(Vector2::new(
            point_in_cam.x / point_in_cam.z,
            point_in_cam.y / point_in_cam.z,
        )))
    }

    /// The viewing ray through a pixel, as a camera-frame direction with z = 1.
    pub fn ray_in_cam(&self, pixel: Point2<f64>) -> Vector3<f64> {
        let n = self.cam_from_img(pixel);
        Vector3::new(n.x, n.y, 1.0)
    }

    /// Removes distortion from a pixel: the pixel where an ideal pinhole camera with the same K would see it.
    pub fn undistort_pixel(&self, pixel: Point2<f64>) -> Point2<f64> {
        let n = self.cam_from_img(pixel);
        let (fx, fy) = self.focal_lengths();
        let (cx, cy) = self.principal_point();
        Point2::new(fx * n.x + cx, fy * n.y + cy)
    }

    /// Whether a pixel lies inside the image.
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        let (w, h) = self.size();
        pixel.x >= 0.0 && pixel.y >= 0.0 && pixel.x < f64::from(w) && pixel.y < f64::from(h)
    }

    /// The same camera for an image resized to `width` x `height` (focal lengths and principal point scale
    /// with the image; distortion coefficients, being in normalised units, do not).
    pub fn scaled_to(&self, width: u32, height: u32) -> Camera {
        let (w0, h0) = self.size();
        let sx = f64::from(width) / f64::from(w0.max(1));
        let sy = f64::from(height) / f64::from(h0.max(1));
        match self {
            Camera::Pinhole(c) => Camera::Pinhole(PinholeCamera {
                width,
                height,
                fx: c.fx * sx,
                fy: c.fy * sy,
                cx: c.cx * sx,
                cy: c.cy * sy,
            }),
            Camera::SimpleRadial(c) => Camera::SimpleRadial(SimpleRadialCamera {
                width,
                height,
                f: c.f * (sx + sy) / 2.0,
                cx: c.cx * sx,
                cy: c.cy * sy,
                k1: c.k1,
            }),
            Camera::Lens(c) => {
                let (fx, fy) = if c.model.single_focal() {
                    let f = c.fx * (sx + sy) / 2.0;
                    (f, f)
                } else {
                    (c.fx * sx, c.fy * sy)
                };
                Camera::Lens(LensCamera {
                    width,
                    height,
                    fx,
                    fy,
                    cx: c.cx * sx,
                    cy: c.cy * sy,
                    ..*c
                })
            }
        }
    }

    /// The pinhole part of the model (distortion dropped).
    pub fn pinhole(&self) -> PinholeCamera {
        let (width, height) = self.size();
        let (fx, fy) = self.focal_lengths();
        let (cx, cy) = self.principal_point();
        PinholeCamera {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
        }
    }
}

impl From<PinholeCamera> for Camera {
    fn from(c: PinholeCamera) -> Self {
        Camera::Pinhole(c)
    }
}

impl From<SimpleRadialCamera> for Camera {
    fn from(c: SimpleRadialCamera) -> Self {
        Camera::SimpleRadial(c)
    }
}

/// Inverts `d = u (1 + k1 |u|^2)` for u. Solves the scalar radius equation `r (1 + k1 r^2) = |d|` by Newton
/// steps, which converges in a few iterations for physically plausible k1.
fn undistort_simple_radial(distorted: Vector2<f64>, k1: f64) -> Vector2<f64> {
    let rd = distorted.norm();
    if rd < 1e-12 || k1 == 0.0 {
        return distorted;
    }
    let mut r = rd;
    for _ in 0..20 {
        let f = r * (1.0 + k1 * r * r) - rd;
        let df = 1.0 + 3.0 * k1 * r * r;
        if df.abs() < 1e-12 {
            break;
        }
        let step = f / df;
        r -= step;
        if step.abs() < 1e-14 {
            break;
        }
    }
    distorted * (r / rd)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn radial() -> Camera {
        Camera::SimpleRadial(SimpleRadialCamera {
            width: 640,
            height: 480,
            f: 500.0,
            cx: 321.0,
            cy: 239.0,
            k1: -0.08,
        })
    }

    #[test]
    fn pinhole_projects_principal_ray_to_principal_point() {
        let cam = Camera::Pinhole(PinholeCamera::centered(640, 480, 525.0));
        let p = cam.project(&Vector3::new(0.0, 0.0, 2.0)).unwrap();
        assert_relative_eq!(p.x, 320.0);
        assert_relative_eq!(p.y, 240.0);
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn scaling_halves_focal_and_principal_point() {
        let cam = Camera::Pinhole(PinholeCamera::centered(640, 480, 500.0));
        let half = cam.scaled_to(320, 240);
        assert_relative_eq!(half.focal_lengths().0, 250.0);
        assert_relative_eq!(half.principal_point().1, 120.0);
        // A point's pixel position scales with the image.
        let x = Vector3::new(0.3, -0.2, 1.7);
        let p = cam.project(&x).unwrap();
        let q = half.project(&x).unwrap();
        assert_relative_eq!(q.x, p.x / 2.0, epsilon = 1e-9);
        assert_relative_eq!(q.y, p.y / 2.0, epsilon = 1e-9);
    }

    #[test]
    fn validation_rejects_bad_focal_and_size() {
        assert!(Camera::from_colmap("PINHOLE", 640, 480, &[-1.0, 500.0, 320.0, 240.0]).is_err());
        assert!(Camera::from_colmap("PINHOLE", 0, 480, &[500.0, 500.0, 320.0, 240.0]).is_err());
        assert!(Camera::from_colmap("PINHOLE", 640, 480, &[f64::NAN, 1.0, 1.0, 1.0]).is_err());
        assert!(Camera::from_colmap("FULL_OPENCV", 640, 480, &[1.0; 12]).is_err());
        assert!(Camera::from_colmap("OPENCV", 640, 480, &[1.0; 5]).is_err());
        assert!(Camera::from_colmap("SIMPLE_RADIAL", 640, 480, &[500.0, 320.0]).is_err());
        let c = Camera::from_colmap("SIMPLE_PINHOLE", 640, 480, &[500.0, 320.0, 240.0]).unwrap();
        assert_eq!(c.focal_lengths(), (500.0, 500.0));
        assert_eq!(c.model_name(), "SIMPLE_PINHOLE");
    }

    /// One camera of each lens model, with COLMAP's parameter order.
    fn lenses() -> Vec<Camera> {
        [
            ("SIMPLE_PINHOLE", vec![500.0, 321.0, 239.0]),
            ("RADIAL", vec![500.0, 321.0, 239.0, -0.12, 0.03]),
            (
                "OPENCV",
                vec![510.0, 505.0, 321.0, 239.0, -0.2, 0.05, 0.001, -0.002],
            ),
            (
                "OPENCV_FISHEYE",
                vec![300.0, 301.0, 321.0, 239.0, 0.05, -0.01, 0.002, -0.0005],
            ),
        ]
        .into_iter()
        .map(|(m, p)| Camera::from_colmap(m, 640, 480, &p).unwrap())
        .collect()
    }

    #[test]
    fn lens_models_keep_their_names_and_parameters_and_scale_with_the_image() {
        for cam in lenses() {
            let back = Camera::from_colmap(cam.model_name(), 640, 480, &cam.params()).unwrap();
            assert_eq!(back, cam);
            let id = cam.colmap_model_id();
            assert!(COLMAP_MODELS
                .iter()
                .any(|&(i, n, k)| i == id && n == cam.model_name() && k == cam.params().len()));
            // A point's pixel scales with the image (distortion is in normalised units).
            let half = cam.scaled_to(320, 240);
            let x = Vector3::new(0.3, -0.2, 1.7);
            let (p, q) = (cam.project(&x).unwrap(), half.project(&x).unwrap());
            assert!(
                (q.x - p.x / 2.0).abs() < 1e-9 && (q.y - p.y / 2.0).abs() < 1e-9,
                "{}",
                cam.model_name()
            );
        }
    }

    #[test]
    fn opencv_distortion_matches_its_formula_at_one_point() {
        // u = (0.2, -0.1): r^2 = 0.05, radial = 1 - 0.2*0.05 + 0.05*0.0025 = 0.990125;
        // x_d = 0.2*0.990125 + 2*0.001*0.2*(-0.1) + (-0.002)*(0.05 + 0.08) = 0.197725 - 0.00004 - 0.00026
        let cam = lenses()[2];
        let px = cam.img_from_cam(Vector2::new(0.2, -0.1));
        let xd = 0.2 * 0.990125 - 0.00004 - 0.00026;
        let yd = -0.1 * 0.990125 + 2.0 * -0.002 * 0.2 * -0.1 + 0.001 * (0.05 + 0.02);
        assert_relative_eq!(px.x, 510.0 * xd + 321.0, epsilon = 1e-9);
        assert_relative_eq!(px.y, 505.0 * yd + 239.0, epsilon = 1e-9);
    }

    #[test]
    fn undistortion_moves_pixels_toward_the_centre_for_barrel_distortion() {
        let cam = radial();
        let corner = Point2::new(10.0, 10.0);
        let u = cam.undistort_pixel(corner);
        // k1 < 0 (barrel): the ideal position lies further from the centre.
        assert!((u.x - 321.0).abs() > (corner.x - 321.0).abs());
    }

    proptest! {
        #[test]
        fn project_unproject_round_trip(x in -1.0f64..1.0, y in -0.8f64..0.8, z in 0.5f64..20.0) {
            for cam in [Camera::Pinhole(PinholeCamera { width: 640, height: 480, fx: 520.0, fy: 515.0, cx: 318.0, cy: 242.0 }), radial()] {
                let p_cam = Vector3::new(x * z, y * z, z);
                let pixel = cam.project(&p_cam).unwrap();
                let ray = cam.ray_in_cam(pixel);
                prop_assert!((ray * z - p_cam).norm() < 1e-8 * z.max(1.0));
            }
        }

        #[test]
        fn distortion_round_trip(px in 0.0f64..640.0, py in 0.0f64..480.0) {
            let pixel = Point2::new(px, py);
            for cam in std::iter::once(radial()).chain(lenses()) {
                let back = cam.img_from_cam(cam.cam_from_img(pixel));
                prop_assert!((back - pixel).norm() < 1e-8, "{}: {back} for {pixel}", cam.model_name());
            }
        }
    }

    #[test]
    fn with_focal_length_changes_only_the_focal_length() {
        let c = Camera::Pinhole(PinholeCamera {
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 510.0,
            cx: 320.0,
            cy: 240.0,
        });
        let d = c.with_focal_length(400.0);
        assert_eq!(d.focal_lengths(), (400.0, 408.0));
        assert_eq!(d.principal_point(), c.principal_point());
        assert_eq!(d.size(), c.size());
        let r = Camera::SimpleRadial(SimpleRadialCamera {
            width: 640,
            height: 480,
            f: 500.0,
            cx: 320.0,
            cy: 240.0,
            k1: 0.1,
        });
        assert_eq!(r.with_focal_length(300.0).focal_lengths(), (300.0, 300.0));
        assert_eq!(r.with_focal_length(300.0).params()[3], 0.1);
    }
}
