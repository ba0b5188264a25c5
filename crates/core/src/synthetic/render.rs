//! Triangle rasterizer with a z-buffer: near-plane clipping, perspective-correct interpolation, trilinear
//! (mip-mapped) texture filtering and S x S supersampling with a box filter, Lambertian shading with ambient
//! light and an optional Blinn-Phong highlight. The depth map is the exact z-depth of the surface through each
//! pixel centre (S is odd, so one subsample sits on the centre). Parallel over horizontal bands.

use nalgebra::{Vector2, Vector3};
use rayon::prelude::*;

use super::scene::Scene;
use crate::camera::{Camera, PinholeCamera};
use crate::depth_map::DepthMap;
use crate::error::{Error, Result};
use crate::image::ImageF32;
use crate::rigid3::Rigid3;
use crate::rng::Rng;

/// Rendering options.
#[derive(Clone, Copy, Debug)]
pub struct RenderOptions {
    /// Subsamples per pixel along each axis; must be odd (default 3).
    pub supersampling: u32,
    /// Near clipping distance, scene units (default 0.02).
    pub near: f64,
    /// Gain applied to the colour (exposure change; default 1).
    pub exposure: f32,
    /// Standard deviation of additive Gaussian image noise, intensity units (default 0).
    pub noise_sigma: f32,
    /// Seed of the image noise.
    pub noise_seed: u64,
    /// Whether mesh specular strengths are used (default false: the images are then exactly
    /// photo-consistent across views, up to filtering).
    pub specular: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            supersampling: 3,
            near: 0.02,
            exposure: 1.0,
            noise_sigma: 0.0,
            noise_seed: 0,
            specular: false,
        }
    }
}

/// One rendered view: image, exact depth, and the camera it was rendered with.
#[derive(Clone, Debug)]
pub struct RenderedView {
    /// RGB image in [0, 1].
    pub image: ImageF32,
    /// z-depth per pixel, 0 where nothing was hit.
    pub depth: DepthMap,
    /// The camera.
    pub camera: Camera,
    /// World-to-camera pose.
    pub cam_from_world: Rigid3,
}

/// A triangle after transformation to the camera frame and near-plane clipping.
struct CamTriangle {
    /// Vertices in subsample screen coordinates (x, y) and camera depth z.
    screen: [Vector2<f64>; 3],
    inv_z: [f64; 3],
    uv: [Vector2<f64>; 3],
    normal: [Vector3<f64>; 3],
    point_in_cam: [Vector3<f64>; 3],
    mesh: usize,
    /// Signed doubled area in screen space (non-zero).
    area: f64,
}

/// Renders `scene` from one camera.
///
/// # Errors
/// [`Error::Invalid`] for an even supersampling factor or an invalid camera.
pub fn render_view(
    scene: &Scene,
    camera: &PinholeCamera,
    cam_from_world: &Rigid3,
    options: &RenderOptions,
) -> Result<RenderedView> {
    let s = options.supersampling;
    if s == 0 || s % 2 == 0 {
        return Err(Error::invalid(
            "supersampling",
            format!("{s} (must be odd)"),
        ));
    }
    Camera::Pinhole(*camera).validate()?;
    let sf = f64::from(s);
    let proj = Projector {
        fx: camera.fx * sf,
        fy: camera.fy * sf,
        cx: camera.cx * sf,
        cy: camera.cy * sf,
    };
    let triangles = clip_and_project(scene, cam_from_world, &proj, options.near);
    let (w, h) = (camera.width as usize, camera.height as usize);
    let world_from_cam = cam_from_world.inverse();
    let band_rows = 8usize;

    let mut rgb = vec![0.0f32; w * h * 3];
    let mut depth = vec![0.0f32; w * h];
    rgb.par_chunks_mut(band_rows * w * 3)
        .zip(depth.par_chunks_mut(band_rows * w))
        .enumerate()
        .for_each(|(band, (rgb_band, depth_band))| {
            let y0 = band * band_rows;
            let rows = depth_band.len() / w;
            render_band(
                scene,
                &triangles,
                &world_from_cam,
                options,
                BandTarget {
                    y0,
                    rows,
                    width: w,
                    height: h,
                    rgb: rgb_band,
                    depth: depth_band,
                },
            );
        });

    if options.noise_sigma > 0.0 || (options.exposure - 1.0).abs() > f32::EPSILON {
        rgb.par_chunks_mut(w * 3)
            .enumerate()
            .for_each(|(row, line)| {
                let mut rng = Rng::derive(options.noise_seed, row as u64);
                for v in line.iter_mut() {
                    let noise = if options.noise_sigma > 0.0 {
                        options.noise_sigma * rng.normal() as f32
                    } else {
                        0.0
                    };
                    *v = (*v * options.exposure + noise).clamp(0.0, 1.0);
                }
            });
    }
    Ok(RenderedView {
        image: ImageF32::from_vec(camera.width, camera.height, 3, rgb)?,
        depth: DepthMap::from_vec(camera.width, camera.height, depth)?,
        camera: Camera::Pinhole(*camera),
        cam_from_world: *cam_from_world,
    })
}

struct Projector {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
}

impl Projector {
    fn project(&self, p: &Vector3<f64>) -> Vector2<f64> {
        Vector2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy)
    }
}

#[derive(Clone, Copy)]
struct ClipVertex {
    p: Vector3<f64>,
    uv: Vector2<f64>,
    n: Vector3<f64>,
}

fn lerp_vertex(a: &ClipVertex, b: &ClipVertex, t: f64) -> ClipVertex {
    ClipVertex {
        p: a.p + (b.p - a.p) * t,
        uv: a.uv + (b.uv - a.uv) * t,
        n: a.n + (b.n - a.n) * t,
    }
}

fn clip_and_project(
    scene: &Scene,
    cam_from_world: &Rigid3,
    proj: &Projector,
    near: f64,
) -> Vec<CamTriangle> {
    let mut out = Vec::new();
    for (mesh_idx, mesh) in scene.meshes.iter().enumerate() {
        let cam_verts: Vec<ClipVertex> = mesh
            .vertices
            .iter()
            .map(|v| ClipVertex {
                p: cam_from_world.transform_vector_point(&v.position),
                uv: v.uv,
                n: v.normal,
            })
            .collect();
        for t in &mesh.triangles {
            let tri = t.map(|i| cam_verts[i as usize]);
            if tri.iter().all(|v| v.p.z < near) {
                continue;
            }
            // Sutherland-Hodgman against the plane z = near.
            let mut poly: Vec<ClipVertex> = Vec::with_capacity(4);
            for k in 0..3 {
                let a = &tri[k];
                let b = &tri[(k + 1) % 3];
                let (ina, inb) = (a.p.z >= near, b.p.z >= near);
                if ina {
                    poly.push(*a);
                }
                if ina != inb {
                    let t = (near - a.p.z) / (b.p.z - a.p.z);
                    poly.push(lerp_vertex(a, b, t));
                }
            }
            for k in 1..poly.len().saturating_sub(1) {
                let v = [poly[0], poly[k], poly[k + 1]];
                let screen = v.map(|x| proj.project(&x.p));
                let area = edge(&screen[0], &screen[1], &screen[2]);
                if area.abs() < 1e-12 || !area.is_finite() {
                    continue;
                }
                out.push(CamTriangle {
                    screen,
                    inv_z: v.map(|x| 1.0 / x.p.z),
                    uv: v.map(|x| x.uv),
                    normal: v.map(|x| x.n),
                    point_in_cam: v.map(|x| x.p),
                    mesh: mesh_idx,
                    area,
                });
            }
        }
    }
    out
}

#[inline]
fn edge(a: &Vector2<f64>, b: &Vector2<f64>, p: &Vector2<f64>) -> f64 {
    (b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x)
}

impl CamTriangle {
    /// Screen-space barycentrics at `p` (sum to 1; all >= 0 inside).
    #[inline]
    fn screen_barycentrics(&self, p: &Vector2<f64>) -> [f64; 3] {
        let [a, b, c] = &self.screen;
        [
            edge(b, c, p) / self.area,
            edge(c, a, p) / self.area,
            edge(a, b, p) / self.area,
        ]
    }

    /// Perspective-correct barycentrics and z-depth from screen barycentrics.
    #[inline]
    fn perspective(&self, b: &[f64; 3]) -> ([f64; 3], f64) {
        let w = [
            b[0] * self.inv_z[0],
            b[1] * self.inv_z[1],
            b[2] * self.inv_z[2],
        ];
        let inv_z = w[0] + w[1] + w[2];
        ([w[0] / inv_z, w[1] / inv_z, w[2] / inv_z], 1.0 / inv_z)
    }

    fn uv_at(&self, p: &Vector2<f64>) -> Vector2<f64> {
        let (pc, _) = self.perspective(&self.screen_barycentrics(p));
        self.uv[0] * pc[0] + self.uv[1] * pc[1] + self.uv[2] * pc[2]
    }
}

struct BandTarget<'a> {
    y0: usize,
    rows: usize,
    width: usize,
    height: usize,
    rgb: &'a mut [f32],
    depth: &'a mut [f32],
}

fn render_band(
    scene: &Scene,
    triangles: &[CamTriangle],
    world_from_cam: &Rigid3,
    options: &RenderOptions,
    target: BandTarget<'_>,
) {
    let s = options.supersampling as usize;
    let sw = target.width * s;
    let sy0 = target.y0 * s;
    let srows = target.rows * s;
    let mut zbuf = vec![f64::INFINITY; sw * srows];
    let mut tri_id = vec![u32::MAX; sw * srows];
    let max_x = sw as f64;
    let (band_top, band_bottom) = (sy0 as f64, (sy0 + srows) as f64);

    for (ti, tri) in triangles.iter().enumerate() {
        let xs = tri.screen.map(|p| p.x);
        let ys = tri.screen.map(|p| p.y);
        let min_x = xs.iter().copied().fold(f64::INFINITY, f64::min).max(0.0);
        let max_xx = xs
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
            .min(max_x);
        let min_y = ys
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .max(band_top);
        let max_y = ys
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
            .min(band_bottom);
        if min_x >= max_xx || min_y >= max_y {
            continue;
        }
        // Sample centres at i + 0.5 inside [min, max].
        let ix0 = (min_x - 0.5).ceil().max(0.0) as usize;
        let ix1 = ((max_xx - 0.5).floor() as isize).min(sw as isize - 1);
        let iy0 = (min_y - 0.5).ceil().max(band_top) as usize;
        let iy1 = ((max_y - 0.5).floor() as isize).min((sy0 + srows) as isize - 1);
        if ix1 < ix0 as isize || iy1 < iy0 as isize {
            continue;
        }
        for iy in iy0..=iy1 as usize {
            let py = iy as f64 + 0.5;
            let row = (iy - sy0) * sw;
            for ix in ix0..=ix1 as usize {
                let p = Vector2::new(ix as f64 + 0.5, py);
                let b = tri.screen_barycentrics(&p);
                if b[0] < 0.0 || b[1] < 0.0 || b[2] < 0.0 {
                    continue;
                }
                let inv_z = b[0] * tri.inv_z[0] + b[1] * tri.inv_z[1] + b[2] * tri.inv_z[2];
                let z = 1.0 / inv_z;
                let k = row + ix;
                if z < zbuf[k] {
                    zbuf[k] = z;
                    tri_id[k] = ti as u32;
                }
            }
        }
    }

    // Shade every subsample, box-filter to pixels; depth from the centre subsample.
    let centre = s / 2;
    let inv_count = 1.0 / (s * s) as f32;
    let light = &scene.light;
    for y in 0..target.rows {
        let bg_t = (target.y0 + y) as f32 / target.height.max(1) as f32;
        let background = scene.background.map(|c| c * (1.0 - 0.4 * bg_t));
        for x in 0..target.width {
            let mut acc = [0.0f32; 3];
            for dy in 0..s {
                for dx in 0..s {
                    let k = (y * s + dy) * sw + x * s + dx;
                    let id = tri_id[k];
                    let color = if id == u32::MAX {
                        background
                    } else {
                        let tri = &triangles[id as usize];
                        let p = Vector2::new(
                            (x * s + dx) as f64 + 0.5,
                            (sy0 + y * s + dy) as f64 + 0.5,
                        );
                        shade(scene, tri, &p, world_from_cam, light, options)
                    };
                    for c in 0..3 {
                        acc[c] += color[c];
                    }
                }
            }
            let o = (y * target.width + x) * 3;
            for (dst, a) in target.rgb[o..o + 3].iter_mut().zip(acc) {
                *dst = (a * inv_count).clamp(0.0, 1.0);
            }
            let kc = (y * s + centre) * sw + x * s + centre;
            target.depth[y * target.width + x] = if tri_id[kc] == u32::MAX {
                0.0
            } else {
                zbuf[kc] as f32
            };
        }
    }
}

fn shade(
    scene: &Scene,
    tri: &CamTriangle,
    p: &Vector2<f64>,
    world_from_cam: &Rigid3,
    light: &super::scene::Light,
    options: &RenderOptions,
) -> [f32; 3] {
    let mesh = &scene.meshes[tri.mesh];
    let Some(texture) = scene.textures.get(mesh.texture) else {
        return [1.0, 0.0, 1.0];
    };
    let (pc, _z) = tri.perspective(&tri.screen_barycentrics(p));
    let uv = tri.uv[0] * pc[0] + tri.uv[1] * pc[1] + tri.uv[2] * pc[2];
    // Texture footprint of one subsample from the uv change to the neighbouring subsamples.
    let du = tri.uv_at(&Vector2::new(p.x + 1.0, p.y)) - uv;
    let dv = tri.uv_at(&Vector2::new(p.x, p.y + 1.0)) - uv;
    let texels = du.norm().max(dv.norm()) * texture.size() as f64;
    let albedo = texture.sample(uv.x, uv.y, texels);
    let normal = (tri.normal[0] * pc[0] + tri.normal[1] * pc[1] + tri.normal[2] * pc[2])
        .try_normalize(1e-12)
        .unwrap_or(Vector3::z());
    let lambert = normal.dot(&light.direction).max(0.0) as f32;
    let intensity = light.ambient + light.diffuse * lambert;
    let mut color = albedo.map(|a| a * intensity);
    if options.specular && mesh.specular > 0.0 {
        let point_in_cam =
            tri.point_in_cam[0] * pc[0] + tri.point_in_cam[1] * pc[1] + tri.point_in_cam[2] * pc[2];
        let to_eye = world_from_cam.rotate_vector(&(-point_in_cam)).normalize();
        let half = (to_eye + light.direction).normalize();
        let spec = mesh.specular * (normal.dot(&half).max(0.0) as f32).powf(40.0);
        color = color.map(|c| c + spec);
    }
    color
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::camera_path::look_at;
    use crate::synthetic::scene::Mesh;
    use crate::synthetic::texture::{Texture, TextureKind};

    #[test]
    fn plane_depth_is_exact_and_clipping_works() {
        let mut scene = Scene::default();
        let t = scene.add_texture(
            Texture::generate(
                TextureKind::Checker {
                    a: [0.2; 3],
                    b: [0.8; 3],
                    count: 8,
                },
                0,
            )
            .unwrap(),
        );
        // A large floor z = 0 seen from 1 m above, looking down and forward: triangles cross the near plane.
        scene.meshes.push(Mesh::quad(
            Vector3::new(-50.0, -50.0, 0.0),
            Vector3::new(100.0, 0.0, 0.0),
            Vector3::new(0.0, 100.0, 0.0),
            1.0,
            t,
        ));
        let cam = PinholeCamera::centered(64, 48, 50.0);
        let pose = look_at(
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.0, 3.0, 0.0),
            Vector3::z(),
        );
        let view = render_view(&scene, &cam, &pose, &RenderOptions::default()).unwrap();
        let camera = Camera::Pinhole(cam);
        let mut checked = 0;
        for y in 0..48 {
            for x in 0..64 {
                if let Some(p) = view.depth.point_in_cam(x, y, &camera) {
                    let world = pose.inverse().transform_vector_point(&p);
                    assert!(
                        world.z.abs() < 1e-5,
                        "pixel ({x},{y}) at height {}",
                        world.z
                    );
                    checked += 1;
                }
            }
        }
        // The lower part of the image sees the floor, the top sees the background.
        assert!(checked > 64 * 20, "{checked}");
        assert_eq!(view.depth.get(32, 0), None);
        assert!(render_view(
            &scene,
            &cam,
            &pose,
            &RenderOptions {
                supersampling: 2,
                ..Default::default()
            }
        )
        .is_err());
    }
}

/// The renderer's ground truth is exact: depth and pose of one view predict what another view sees.
#[cfg(test)]
mod exactness_tests {
    use crate::camera::Camera;
    use crate::synthetic::presets::{SceneKind, SceneOptions, SyntheticScene};
    use crate::synthetic::render::RenderedView;
    use crate::synthetic::truth::depth_at;
    use crate::Rigid3;
    use nalgebra::{UnitQuaternion, Vector3};

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    /// Textured pixels of `a` (stride 2) that are co-visible in `b` under the true pose, with their world
    /// points.
    fn covisible(a: &RenderedView, b: &RenderedView) -> Vec<(u32, u32, Vector3<f64>)> {
        let gray = a.image.to_gray();
        let world_from_a = a.cam_from_world.inverse();
        let mut out = Vec::new();
        for y in (1..a.depth.height - 1).step_by(2) {
            for x in (1..a.depth.width - 1).step_by(2) {
                let gx = gray.at(x + 1, y, 0) - gray.at(x - 1, y, 0);
                let gy = gray.at(x, y + 1, 0) - gray.at(x, y - 1, 0);
                if gx.hypot(gy) < 0.02 {
                    continue;
                }
                let Some(p) = a.depth.point_in_cam(x, y, &a.camera) else {
                    continue;
                };
                let world = world_from_a.transform_vector_point(&p);
                let pb = b.cam_from_world.transform_vector_point(&world);
                let Some(px) = b.camera.project(&pb) else {
                    continue;
                };
                if let Some(d) = depth_at(b, px.x, px.y) {
                    if ((d - pb.z) / pb.z).abs() < 0.01 {
                        out.push((x, y, world));
                    }
                }
            }
        }
        out
    }

    /// Median |intensity difference| and median relative depth disagreement over `pixels`, projecting into
    /// `b` with `b_pose`.
    fn consistency(
        a: &RenderedView,
        b: &RenderedView,
        b_pose: &Rigid3,
        pixels: &[(u32, u32, Vector3<f64>)],
    ) -> (f64, f64) {
        let ga = a.image.to_gray();
        let gb = b.image.to_gray();
        let cam: &Camera = &b.camera;
        let mut di = Vec::new();
        let mut dd = Vec::new();
        for &(x, y, world) in pixels {
            let pb = b_pose.transform_vector_point(&world);
            let Some(px) = cam.project(&pb) else {
                di.push(1.0);
                dd.push(1.0);
                continue;
            };
            let sample = gb.sample_bilinear(px.x, px.y, 0).map_or(1.0, f64::from);
            di.push((sample - f64::from(ga.at(x, y, 0))).abs());
            dd.push(depth_at(b, px.x, px.y).map_or(1.0, |d| ((d - pb.z) / pb.z).abs()));
        }
        (median(di), median(dd))
    }

    #[test]
    fn depth_and_pose_predict_the_other_view() {
        let o = SceneOptions {
            views: 24,
            width: 320,
            height: 240,
            ..Default::default()
        };
        for kind in [SceneKind::Room, SceneKind::Orbit] {
            let scene = SyntheticScene::preset(kind, &o).unwrap();
            let (a, b) = (scene.render(0).unwrap(), scene.render(2).unwrap());
            let pixels = covisible(&a, &b);
            assert!(
                pixels.len() > 2000,
                "{}: only {} co-visible textured pixels",
                kind.name(),
                pixels.len()
            );
            let (di, dd) = consistency(&a, &b, &b.cam_from_world, &pixels);
            assert!(
                di < 3.0 / 255.0,
                "{}: median intensity difference {di}",
                kind.name()
            );
            assert!(
                dd < 1e-3,
                "{}: median relative depth disagreement {dd}",
                kind.name()
            );
            // A pose off by 1 degree and 3 cm predicts far worse.
            let wrong = Rigid3::new(
                UnitQuaternion::from_euler_angles(0.0, 1f64.to_radians(), 0.0),
                Vector3::new(0.03, 0.0, 0.0),
            ) * b.cam_from_world;
            let (wi, wd) = consistency(&a, &b, &wrong, &pixels);
            assert!(
                wi > 3.0 * di && wi > 4.0 / 255.0,
                "{}: wrong-pose intensity {wi} vs {di}",
                kind.name()
            );
            assert!(
                wd > 10.0 * dd && wd > 2e-3,
                "{}: wrong-pose depth {wd} vs {dd}",
                kind.name()
            );
            eprintln!(
                "{}: {} px, intensity {di:.5} (wrong {wi:.5}), depth {dd:.2e} (wrong {wd:.2e})",
                kind.name(),
                pixels.len()
            );
        }
    }
}
