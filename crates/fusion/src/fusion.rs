//! Depth-map fusion in the manner of COLMAP's `StereoFusion` (Schönberger et al., "Pixelwise View Selection
//! for Unstructured Multi-View Stereo", ECCV 2016, §4.4): every pixel of every view is back-projected and
//! checked against the other views; it is kept when at least `min_views` views (itself included) agree in
//! depth, reprojection and (optionally) normal, and the agreeing observations are merged into one point.
//!
//! Each surface point is emitted once: by the lowest-numbered view among those that agree on it, so views can
//! be processed in parallel and the result does not depend on scheduling. Depth maps are only borrowed; the
//! only per-view allocation is the list of fused points.

use nalgebra::{Matrix3, Point2, Vector3};
use rayon::prelude::*;
use sfm_core::{Camera, DepthMap, ImageF32, Rigid3};

use crate::error::{Error, Result};
use crate::point_cloud::PointCloud;

/// One input view of fusion.
#[derive(Clone, Copy, Debug)]
pub struct FusionView<'a> {
    /// The camera of the depth map (its size equals the depth map's).
    pub camera: Camera,
    /// World-to-camera pose.
    pub cam_from_world: Rigid3,
    /// z-depth, 0 = invalid.
    pub depth: &'a DepthMap,
    /// Colours at the depth map's resolution (RGB or grey), if any.
    pub image: Option<&'a ImageF32>,
}

/// Fusion options (COLMAP's `StereoFusionOptions` where they exist).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FusionOptions {
    /// Views that must agree on a point, the reference included (default 3).
    pub min_views: usize,
    /// Maximum reprojection distance of the round trip reference -> other view -> reference, pixels
    /// (default 2).
    pub max_reproj_error_px: f64,
    /// Maximum relative depth difference, as a fraction of the depth (default 0.01).
    pub max_depth_error: f64,
    /// Maximum angle between depth-map normals, degrees; `None` skips the test (default 20).
    pub max_normal_error_deg: Option<f64>,
    /// Other views checked per reference view, the most overlapping first (default 12).
    pub max_neighbors: usize,
    /// Process every `pixel_step`-th pixel in x and y (default 1).
    pub pixel_step: usize,
}

impl Default for FusionOptions {
    fn default() -> Self {
        Self {
            min_views: 3,
            max_reproj_error_px: 2.0,
            max_depth_error: 0.01,
            max_normal_error_deg: Some(20.0),
            max_neighbors: 12,
            pixel_step: 1,
        }
    }
}

/// A view with its pose as matrices (a 3x3 product is cheaper than rotating by a quaternion, and this runs
/// several times per pixel and neighbour).
struct Prepared<'a> {
    view: FusionView<'a>,
    r_cam_from_world: Matrix3<f64>,
    t_cam_from_world: Vector3<f64>,
    r_world_from_cam: Matrix3<f64>,
    center: Vector3<f64>,
}

impl Prepared<'_> {
    fn size(&self) -> (u32, u32) {
        (self.view.depth.width, self.view.depth.height)
    }

    fn point_in_world(&self, x: u32, y: u32) -> Option<Vector3<f64>> {
        let p = self.view.depth.point_in_cam(x, y, &self.view.camera)?;
        Some(self.r_world_from_cam * p + self.center)
    }

    fn to_cam(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.r_cam_from_world * p + self.t_cam_from_world
    }

    /// Pixel (column, row) a world point projects to, with its depth in this camera.
    fn project(&self, p: &Vector3<f64>) -> Option<(u32, u32, Point2<f64>, f64)> {
        let pc = self.to_cam(p);
        let px = self.view.camera.project(&pc)?;
        let (w, h) = self.size();
        if px.x < 0.0 || px.y < 0.0 || px.x >= f64::from(w) || px.y >= f64::from(h) {
            return None;
        }
        Some((px.x as u32, px.y as u32, px, pc.z))
    }

    /// Normal from the depth-map gradient (world frame, facing the camera); `None` at depth edges.
    fn normal(&self, x: u32, y: u32) -> Option<Vector3<f64>> {
        let (w, h) = self.size();
        let p = self.point_in_world(x, y)?;
        let d = f64::from(self.view.depth.get(x, y)?);
        let neighbour = |dx: i32, dy: i32| -> Option<Vector3<f64>> {
            let (nx, ny) = (x as i32 + dx, y as i32 + dy);
            if nx < 0 || ny < 0 || nx >= w as i32 || ny >= h as i32 {
                return None;
            }
            let q = self.point_in_world(nx as u32, ny as u32)?;
            let dq = f64::from(self.view.depth.get(nx as u32, ny as u32)?);
            ((dq - d).abs() < 0.05 * d).then_some(q)
        };
        let gx = neighbour(1, 0)
            .map(|q| q - p)
            .or_else(|| neighbour(-1, 0).map(|q| p - q))?;
        let gy = neighbour(0, 1)
            .map(|q| q - p)
            .or_else(|| neighbour(0, -1).map(|q| p - q))?;
        let n = gx.cross(&gy).try_normalize(1e-12)?;
        Some(if n.dot(&(self.center - p)) < 0.0 {
            -n
        } else {
            n
        })
    }

    fn color(&self, x: u32, y: u32) -> [f32; 3] {
        match self.view.image {
            Some(img) if x < img.width && y < img.height => {
                if img.channels >= 3 {
                    [img.at(x, y, 0), img.at(x, y, 1), img.at(x, y, 2)]
                } else {
                    [img.at(x, y, 0); 3]
                }
            }
            _ => [0.5; 3],
        }
    }
}

/// Fuses depth maps into one consistency-filtered point cloud.
///
/// # Errors
/// [`Error::Empty`] without views or when no pixel is consistent in `min_views` views;
/// [`Error::Invalid`] when a camera does not match its depth map's size or an option is out of range.
pub fn fuse_depth_maps(views: &[FusionView<'_>], options: &FusionOptions) -> Result<PointCloud> {
    if views.is_empty() {
        return Err(Error::Empty("no views given".into()));
    }
    if options.min_views == 0 || options.pixel_step == 0 {
        return Err(Error::Invalid(
            "min_views and pixel_step must be at least 1".into(),
        ));
    }
    for (i, v) in views.iter().enumerate() {
        if v.camera.size() != (v.depth.width, v.depth.height) {
            let (w, h) = v.camera.size();
            return Err(Error::Invalid(format!(
                "view {i}: camera is {w}x{h} but its depth map is {}x{}",
                v.depth.width, v.depth.height
            )));
        }
    }
    let prepared: Vec<Prepared<'_>> = views
        .iter()
        .map(|v| {
            let r = v.cam_from_world.rotation_matrix();
            Prepared {
                view: *v,
                r_cam_from_world: r,
                t_cam_from_world: v.cam_from_world.translation,
                r_world_from_cam: r.transpose(),
                center: v.cam_from_world.camera_center(),
            }
        })
        .collect();
    let neighbors: Vec<Vec<usize>> = (0..prepared.len())
        .into_par_iter()
        .map(|r| rank_neighbors(&prepared, r, options))
        .collect();
    let clouds: Vec<PointCloud> = (0..prepared.len())
        .into_par_iter()
        .map(|r| {
            // Lower-numbered neighbours first: a pixel that one of them agrees with is theirs to emit, and
            // the search stops there.
            let mut order = neighbors[r].clone();
            order.sort_by_key(|&s| s > r);
            fuse_reference(&prepared, r, &order, options)
        })
        .collect();
    let mut cloud = PointCloud::default();
    for c in clouds {
        cloud.extend(c);
    }
    if cloud.is_empty() {
        return Err(Error::Empty(format!(
            "no pixel is consistent in at least {} of the {} views (all depths invalid, or the poses disagree)",
            options.min_views,
            views.len()
        )));
    }
    Ok(cloud)
}

/// Other views ordered by how many of a sparse grid of the reference's pixels they see consistently.
fn rank_neighbors(views: &[Prepared<'_>], r: usize, o: &FusionOptions) -> Vec<usize> {
    let (w, h) = views[r].size();
    let samples: Vec<Vector3<f64>> = (0..12u32)
        .flat_map(|j| (0..16u32).map(move |i| ((i * 2 + 1) * w / 32, (j * 2 + 1) * h / 24)))
        .filter_map(|(x, y)| views[r].point_in_world(x, y))
        .collect();
    let mut scored: Vec<(usize, usize)> = (0..views.len())
        .filter(|&s| s != r)
        .map(|s| {
            let n = samples
                .iter()
                .filter(|p| {
                    views[s].project(p).is_some_and(|(u, v, _, z)| {
                        views[s].view.depth.get(u, v).is_some_and(|d| {
                            ((f64::from(d) - z) / z).abs() < 5.0 * o.max_depth_error
                        })
                    })
                })
                .count();
            (n, s)
        })
        .filter(|&(n, _)| n > 0)
        .collect();
    scored.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    scored.truncate(o.max_neighbors);
    scored.into_iter().map(|(_, s)| s).collect()
}

fn fuse_reference(
    views: &[Prepared<'_>],
    r: usize,
    neighbors: &[usize],
    o: &FusionOptions,
) -> PointCloud {
    let reference = &views[r];
    let (w, h) = reference.size();
    let cos_max = o.max_normal_error_deg.map(|d| d.to_radians().cos());
    let mut cloud = PointCloud::default();
    for y in (0..h).step_by(o.pixel_step) {
        for x in (0..w).step_by(o.pixel_step) {
            let Some(p) = reference.point_in_world(x, y) else {
                continue;
            };
            // The reference normal is computed when first needed, and only if the normal test is on.
            let mut n_ref: Option<Option<Vector3<f64>>> = None;
            let mut sum = p;
            let mut color = reference.color(x, y);
            let mut normal = Vector3::zeros();
            let mut count = 1usize;
            let mut emitted_elsewhere = false;
            let centre = Point2::new(f64::from(x) + 0.5, f64::from(y) + 0.5);
            for &s in neighbors {
                let other = &views[s];
                let Some((u, v, _, z)) = other.project(&p) else {
                    continue;
                };
                let Some(d) = other.view.depth.get(u, v) else {
                    continue;
                };
                if ((f64::from(d) - z) / z).abs() > o.max_depth_error {
                    continue;
                }
                // Round trip: the other view's point must project back near the reference pixel.
                let Some(q) = other.point_in_world(u, v) else {
                    continue;
                };
                let back = reference.to_cam(&q);
                let Some(px) = reference.view.camera.project(&back) else {
                    continue;
                };
                if (px - centre).norm() > o.max_reproj_error_px {
                    continue;
                }
                if let Some(c) = cos_max {
                    let nr = *n_ref.get_or_insert_with(|| reference.normal(x, y));
                    let Some(nr) = nr else { continue };
                    if normal == Vector3::zeros() {
                        normal = nr;
                    }
                    match other.normal(u, v) {
                        Some(ns) if ns.dot(&nr) >= c => normal += ns,
                        _ => continue,
                    }
                }
                if s < r {
                    emitted_elsewhere = true;
                    break;
                }
                sum += q;
                let c = other.color(u, v);
                for k in 0..3 {
                    color[k] += c[k];
                }
                count += 1;
            }
            if emitted_elsewhere || count < o.min_views {
                continue;
            }
            let mean = sum / count as f64;
            let n = normal.try_normalize(1e-12).unwrap_or_else(Vector3::zeros);
            cloud
                .positions
                .push([mean.x as f32, mean.y as f32, mean.z as f32]);
            cloud.normals.push([n.x as f32, n.y as f32, n.z as f32]);
            cloud
                .colors
                .push(color.map(|c| ((c / count as f32).clamp(0.0, 1.0) * 255.0 + 0.5) as u8));
        }
    }
    cloud
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use sfm_core::rng::Rng;
    use sfm_core::synthetic::camera_path::{look_at, orbit};
    use sfm_core::synthetic::{
        Mesh, RenderedView, Scene, SceneOptions, SyntheticScene, Texture, TextureKind,
    };
    use sfm_core::PinholeCamera;

    fn textured(scene: &mut Scene) -> usize {
        let kind = TextureKind::Noise {
            a: [0.1, 0.2, 0.3],
            b: [0.9, 0.8, 0.6],
            frequency: 8.0,
        };
        scene.add_texture(Texture::generate(kind, 1).unwrap())
    }

    fn render(scene: Scene, poses: Vec<Rigid3>) -> Vec<RenderedView> {
        let cam = PinholeCamera::centered(160, 120, 130.0);
        SyntheticScene::from_parts(scene, cam, poses, &SceneOptions::default())
            .render_all()
            .unwrap()
    }

    fn views(r: &[RenderedView]) -> Vec<FusionView<'_>> {
        r.iter()
            .map(|v| FusionView {
                camera: v.camera,
                cam_from_world: v.cam_from_world,
                depth: &v.depth,
                image: Some(&v.image),
            })
            .collect()
    }

    #[test]
    fn a_plane_fuses_onto_the_plane() {
        let mut s = Scene::default();
        let t = textured(&mut s);
        s.meshes.push(Mesh::quad(
            Vector3::new(-5.0, -5.0, 0.0),
            Vector3::new(10.0, 0.0, 0.0),
            Vector3::new(0.0, 10.0, 0.0),
            1.0,
            t,
        ));
        let poses = (0..5)
            .map(|i| {
                look_at(
                    Vector3::new(-0.6 + 0.3 * f64::from(i), -1.0, 3.0),
                    Vector3::new(0.0, 0.0, 0.0),
                    Vector3::y(),
                )
            })
            .collect();
        let r = render(s, poses);
        let cloud = fuse_depth_maps(&views(&r), &FusionOptions::default()).unwrap();
        assert!(cloud.len() > 15_000, "{} points", cloud.len());
        let worst = cloud
            .positions
            .iter()
            .map(|p| p[2].abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "farthest point {worst} m off the plane");
        // Normals point up, toward the cameras.
        assert!(cloud.normals.iter().all(|n| n[2] > 0.99));
    }

    #[test]
    fn a_sphere_fuses_onto_the_sphere() {
        let mut s = Scene::default();
        let t = textured(&mut s);
        s.meshes
            .push(Mesh::sphere(Vector3::zeros(), 1.0, 64, 3.0, t));
        let r = render(
            s,
            orbit(Vector3::zeros(), Vector3::zeros(), 4.0, 1.0, 360.0, 8),
        );
        let cloud = fuse_depth_maps(&views(&r), &FusionOptions::default()).unwrap();
        assert!(cloud.len() > 5000, "{} points", cloud.len());
        // The mesh is a 64-ring polygonal sphere: its faces lie up to 1 - cos(pi / 128) = 3e-4 inside.
        let worst = cloud
            .positions
            .iter()
            .map(|p| ((p[0].powi(2) + p[1].powi(2) + p[2].powi(2)).sqrt() - 1.0).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 2e-3, "farthest point {worst} off the unit sphere");
    }

    #[test]
    fn planted_outliers_are_removed() {
        let mut s = Scene::default();
        let t = textured(&mut s);
        s.meshes.push(Mesh::quad(
            Vector3::new(-5.0, -5.0, 0.0),
            Vector3::new(10.0, 0.0, 0.0),
            Vector3::new(0.0, 10.0, 0.0),
            1.0,
            t,
        ));
        let poses = (0..5)
            .map(|i| {
                look_at(
                    Vector3::new(-0.6 + 0.3 * f64::from(i), -1.0, 3.0),
                    Vector3::zeros(),
                    Vector3::y(),
                )
            })
            .collect();
        let mut r = render(s, poses);
        let mut rng = Rng::new(9);
        for v in &mut r {
            for d in &mut v.depth.depth {
                if rng.uniform() < 0.05 {
                    *d *= rng.range(0.5, 2.0) as f32;
                }
            }
        }
        let cloud = fuse_depth_maps(&views(&r), &FusionOptions::default()).unwrap();
        let off = cloud.positions.iter().filter(|p| p[2].abs() > 0.01).count();
        assert!(
            off == 0,
            "{off} of {} fused points are planted outliers",
            cloud.len()
        );
        assert!(cloud.len() > 12_000);
    }

    #[test]
    fn empty_and_inconsistent_inputs_are_errors() {
        assert!(fuse_depth_maps(&[], &FusionOptions::default())
            .unwrap_err()
            .to_string()
            .contains("no views"));
        let d = DepthMap::invalid(16, 12);
        let cam = Camera::Pinhole(PinholeCamera::centered(16, 12, 10.0));
        let v = FusionView {
            camera: cam,
            cam_from_world: Rigid3::identity(),
            depth: &d,
            image: None,
        };
        let err = fuse_depth_maps(&[v, v, v], &FusionOptions::default()).unwrap_err();
        assert!(matches!(err, Error::Empty(_)), "{err}");
        let wrong = FusionView {
            camera: Camera::Pinhole(PinholeCamera::centered(32, 12, 10.0)),
            ..v
        };
        assert!(matches!(
            fuse_depth_maps(&[wrong], &FusionOptions::default()),
            Err(Error::Invalid(_))
        ));
    }
}
