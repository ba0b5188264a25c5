//! Frames of the refinement stage: each registered view at the working resolution, undistorted to a pinhole
//! camera, with its grey image, pose and the depth range its sparse points span; and the choice of source
//! frames for a reference (many shared points, a useful baseline — COLMAP's and MVSNet's view selection).

use std::collections::{BTreeMap, HashMap};

use nalgebra::{Point2, Vector2};
use sfm_core::{Camera, ImageF32, Mask, PinholeCamera, Reconstruction, Rigid3, ViewId};

use crate::error::{Error, Result};

/// One frame at the working resolution.
#[derive(Clone, Debug)]
pub struct Frame {
    /// The view's id in the reconstruction.
    pub view_id: ViewId,
    /// Image name.
    pub name: String,
    /// Pinhole intrinsics at the working resolution (distortion removed from the image).
    pub camera: PinholeCamera,
    /// World-to-camera pose.
    pub cam_from_world: Rigid3,
    /// Grey image in [0, 1], `camera`'s size.
    pub gray: ImageF32,
    /// RGB image in [0, 1], same size (for colouring the fused cloud).
    pub rgb: ImageF32,
    /// Depth range (near, far) of the scene in this frame, from its sparse points.
    pub depth_range: (f32, f32),
}

/// Resamples `image` (taken with `camera`) to a pinhole camera of `width` x `height` with the same focal
/// length and principal point (scaled): the distortion is removed and the size changed in one bilinear pass.
pub fn undistort_resize(
    image: &ImageF32,
    camera: &Camera,
    width: u32,
    height: u32,
) -> (ImageF32, PinholeCamera) {
    let at_image = camera.scaled_to(image.width, image.height);
    let target = camera.scaled_to(width, height).pinhole();
    let (sx, sy) = (
        f64::from(image.width) / f64::from(width),
        f64::from(image.height) / f64::from(height),
    );
    let pinhole_at_image = PinholeCamera {
        width: image.width,
        height: image.height,
        fx: target.fx * sx,
        fy: target.fy * sy,
        cx: target.cx * sx,
        cy: target.cy * sy,
    };
    let c = image.channels;
    let mut data = vec![0.0f32; (width * height * c) as usize];
    let distorted = !matches!(at_image, Camera::Pinhole(_));
    for y in 0..height {
        for x in 0..width {
            let px = Point2::new(f64::from(x) + 0.5, f64::from(y) + 0.5);
            let n = Vector2::new(
                (px.x - target.cx) / target.fx,
                (px.y - target.cy) / target.fy,
            );
            let src = if distorted {
                at_image.img_from_cam(n)
            } else {
                Camera::Pinhole(pinhole_at_image).img_from_cam(n)
            };
            for ch in 0..c {
                let v = image
                    .sample_bilinear(src.x, src.y, ch)
                    .or_else(|| {
                        // Clamp to the border for the outermost half pixel.
                        let cx = src.x.clamp(0.5, f64::from(image.width) - 0.5);
                        let cy = src.y.clamp(0.5, f64::from(image.height) - 0.5);
                        image.sample_bilinear(cx, cy, ch)
                    })
                    .unwrap_or(0.0);
                data[((y * width + x) * c + ch) as usize] = v;
            }
        }
    }
    let out = ImageF32 {
        width,
        height,
        channels: c,
        data,
    };
    (out, target)
}

/// The pixels of a `width` x `height` frame made by [`undistort_resize`] from a photo taken with `camera`
/// that `mask` (the photo's, any size) keeps: the mask resampled the same way, kept where at least half.
pub fn mask_at(mask: &Mask, camera: &Camera, width: u32, height: u32) -> Vec<bool> {
    let image = ImageF32 {
        width: mask.width,
        height: mask.height,
        channels: 1,
        data: mask.keep.iter().map(|&k| f32::from(u8::from(k))).collect(),
    };
    let (resampled, _) = undistort_resize(&image, camera, width, height);
    resampled.data.iter().map(|&v| v >= 0.5).collect()
}

/// Depth range of `view` from the depths of the sparse points it observes: the 2nd to 98th percentile,
/// widened by 20 % on both sides; `None` with fewer than 5 points in front.
pub fn depth_range(reconstruction: &Reconstruction, view: ViewId) -> Option<(f32, f32)> {
    let v = reconstruction.views.get(&view)?;
    let pose = v.cam_from_world?;
    let depths: Vec<f64> = v
        .observations
        .iter()
        .filter_map(|o| reconstruction.points.get(&o.point_id?))
        .map(|p| pose.transform_vector_point(&p.position).z)
        .filter(|z| *z > 0.0)
        .collect();
    widened_percentile_range(depths)
}

/// The 2nd to 98th percentile of positive depths, widened by 20 % on both sides; `None` below 5 depths.
pub(crate) fn widened_percentile_range(mut depths: Vec<f64>) -> Option<(f32, f32)> {
    if depths.len() < 5 {
        return None;
    }
    depths.sort_by(f64::total_cmp);
    let lo = depths[depths.len() * 2 / 100];
    let hi = depths[(depths.len() * 98 / 100).min(depths.len() - 1)];
    Some(((lo * 0.8) as f32, (hi * 1.2) as f32))
}

/// Up to `k` source views for `reference`: views sharing sparse points with it, each shared point weighted
/// by how useful its triangulation angle is (COLMAP's `PatchMatchStereo` view selection favours 5-45 degrees;
/// tiny angles give no depth information).
pub fn select_sources(reconstruction: &Reconstruction, reference: ViewId, k: usize) -> Vec<ViewId> {
    let Some(v) = reconstruction.views.get(&reference) else {
        return Vec::new();
    };
    let Some(pose) = v.cam_from_world else {
        return Vec::new();
    };
    let center = pose.camera_center();
    let centers: HashMap<ViewId, nalgebra::Vector3<f64>> = reconstruction
        .registered_views()
        .map(|(id, _, p)| (id, p.camera_center()))
        .collect();
    let mut score: BTreeMap<ViewId, f64> = BTreeMap::new();
    for o in &v.observations {
        let Some(p) = o.point_id.and_then(|id| reconstruction.points.get(&id)) else {
            continue;
        };
        for e in &p.track {
            if e.view_id == reference {
                continue;
            }
            let Some(c) = centers.get(&e.view_id) else {
                continue;
            };
            let angle =
                sfm_core::rigid3::angle_between_deg(&(center - p.position), &(c - p.position));
            let w = if angle < 1.0 {
                0.1 * angle
            } else if angle < 5.0 {
                angle / 5.0
            } else if angle < 45.0 {
                1.0
            } else {
                (90.0 - angle).max(0.0) / 45.0
            };
            *score.entry(e.view_id).or_default() += w;
        }
    }
    let mut ranked: Vec<(f64, ViewId)> = score.into_iter().map(|(id, s)| (s, id)).collect();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    ranked.into_iter().take(k).map(|(_, id)| id).collect()
}

/// Frames of every registered view that has an image in `images` (RGB at any resolution), at the largest
/// size within `max_size` pixels (the images' aspect kept, never upscaled).
///
/// # Errors
/// [`Error::Invalid`] when a view's camera is missing.
pub fn frames_from_reconstruction(
    reconstruction: &Reconstruction,
    images: &BTreeMap<ViewId, ImageF32>,
    max_size: u32,
) -> Result<Vec<Frame>> {
    let mut frames = Vec::new();
    for (id, view, pose) in reconstruction.registered_views() {
        let Some(image) = images.get(&id) else {
            continue;
        };
        let camera = reconstruction.cameras.get(&view.camera_id).ok_or_else(|| {
            Error::Invalid(format!(
                "view {} has no camera {}",
                view.name, view.camera_id
            ))
        })?;
        let (w, h) = sfm_core::image::size_within(image.width, image.height, max_size);
        let (rgb, pinhole) = undistort_resize(image, camera, w, h);
        let gray = rgb.to_gray();
        let range = depth_range(reconstruction, id)
            .or_else(|| global_depth_range(reconstruction, &pose))
            .unwrap_or((0.1, 100.0));
        frames.push(Frame {
            view_id: id,
            name: view.name.clone(),
            camera: pinhole,
            cam_from_world: pose,
            gray,
            rgb,
            depth_range: range,
        });
    }
    Ok(frames)
}

/// Depth range of all points in front of `pose` (fallback for a view that observes few points).
fn global_depth_range(reconstruction: &Reconstruction, pose: &Rigid3) -> Option<(f32, f32)> {
    let depths: Vec<f64> = reconstruction
        .points
        .values()
        .map(|p| pose.transform_vector_point(&p.position).z)
        .filter(|z| *z > 0.0)
        .collect();
    widened_percentile_range(depths)
}
