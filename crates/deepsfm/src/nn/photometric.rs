//! A classical photometric channel for the learned D-CV (our hybrid; not in DeepSFM): per source and
//! per-pixel depth hypothesis, the windowed zero-mean normalised cross-correlation (ZNCC) of the reference's
//! grey image with the source warped at each pixel's own hypothesis depth, at the image's full resolution —
//! the score of plane-sweep stereo (Collins, CVPR 1996; COLMAP's patch-match photometric term) that
//! [`crate::cost_volume`] uses for the classical aggregator. The learned D-CV sees its features at 1/4
//! resolution, where errors of a per cent of depth are a fraction of a feature pixel (MODEL.md); this
//! channel carries the full-resolution evidence. [`zncc_pose_volume`] scores pose hypotheses the same way
//! for the pose subnet's P-CV.
//!
//! Three window shapes ([`ZnccWindow`]): every window pixel at its own hypothesis depth (the window
//! follows the current depth map, so its noise shapes the evidence and feeds back over the loop's passes);
//! the whole window on the fronto-parallel plane through its centre's hypothesis, as in the plane sweep, so
//! a pixel's evidence does not depend on its neighbours' current depths; or that plane tilted to the
//! smoothed slope of the current depth.

use candle_core::{Result, Tensor};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::volume::RelPose;
use crate::box_filter::box_mean;

/// How the photometric channel warps a ZNCC window.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ZnccWindow {
    /// Every window pixel at its own hypothesis depth (cheap: one warp per pixel and box sums; the
    /// weight files from before this option).
    #[default]
    FollowsDepth,
    /// The window on the fronto-parallel plane through its centre pixel's hypothesis depth (a warp per
    /// window pixel, the plane sweep's window); pixels whose window leaves the reference get no evidence.
    FrontoParallel,
    /// As `FrontoParallel`, with the window tilted to the slope of the current log depth smoothed over
    /// the window (slanted support windows, Bleyer et al., BMVC 2011): slanted surfaces match as with
    /// `FollowsDepth`, while a pixel's own noise does not shape its window.
    Slanted,
}

impl std::str::FromStr for ZnccWindow {
    type Err = String;

    /// `follows`, `fronto` or `slanted` (the command-line spelling).
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "follows" => Ok(Self::FollowsDepth),
            "fronto" => Ok(Self::FrontoParallel),
            "slanted" => Ok(Self::Slanted),
            _ => Err(format!(
                "unknown ZNCC window '{s}' (follows|fronto|slanted)"
            )),
        }
    }
}

/// Grey values (the mean of the channels) of a `1 x C x H x W` image tensor, row-major.
///
/// # Errors
/// A tensor that is not 4-D.
pub fn gray_of(image: &Tensor) -> Result<Vec<f32>> {
    image.mean_keepdim(1)?.flatten_all()?.to_vec1::<f32>()
}

/// Bilinear sample of a `w` x `h` plane at (u, v) with pixel centres at integers; `None` outside.
fn sample(data: &[f32], w: usize, h: usize, u: f64, v: f64) -> Option<f32> {
    if !(u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (u.floor() as usize, v.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = ((u - x0 as f64) as f32, (v - y0 as f64) as f32);
    let top = data[y0 * w + x0] * (1.0 - fx) + data[y0 * w + x1] * fx;
    let bottom = data[y1 * w + x0] * (1.0 - fx) + data[y1 * w + x1] * fx;
    Some(top * (1.0 - fy) + bottom * fy)
}

/// The reference's rays and window statistics, shared by every hypothesis.
struct Reference<'a> {
    gray: &'a [f32],
    rays: Vec<Vector3<f64>>,
    mean: Vec<f32>,
    var: Vec<f32>,
    size: (usize, usize),
    radius: usize,
}

impl<'a> Reference<'a> {
    fn new(gray: &'a [f32], (h, w): (usize, usize), k: &Matrix3<f64>, radius: usize) -> Self {
        let n = h * w;
        let kinv = k.try_inverse().unwrap_or_else(Matrix3::identity);
        let rays = (0..n)
            .map(|i| kinv * Vector3::new((i % w) as f64, (i / w) as f64, 1.0))
            .collect();
        let mut scratch = vec![0.0f32; n];
        let mut mean = gray.to_vec();
        box_mean(&mut mean, w, h, radius, &mut scratch);
        let mut var: Vec<f32> = gray.iter().map(|v| v * v).collect();
        box_mean(&mut var, w, h, radius, &mut scratch);
        for (v, m) in var.iter_mut().zip(&mean) {
            *v = (*v - m * m).max(0.0);
        }
        Self {
            gray,
            rays,
            mean,
            var,
            size: (h, w),
            radius,
        }
    }

    /// One hypothesis: every pixel i warped at depth `depth(i)` with `pose`, its window's pixels at
    /// their own depths; the ZNCC into `slice` (0 where the window leaves the source or is flat).
    fn score(
        &self,
        source: &[f32],
        k: &Matrix3<f64>,
        pose: &RelPose,
        depth: impl Fn(usize) -> f64,
        slice: &mut [f32],
    ) {
        let (h, w) = self.size;
        let n = h * w;
        let (kr, kt) = (k * pose.r, k * pose.t);
        let mut warped = vec![0.0f32; n];
        let mut valid = vec![0.0f32; n];
        for i in 0..n {
            let z = depth(i);
            let p = kr * (self.rays[i] * z) + kt;
            let s = if z > 0.0 && p.z > 1e-9 {
                sample(source, w, h, p.x / p.z, p.y / p.z)
            } else {
                None
            };
            if let Some(v) = s {
                warped[i] = v;
                valid[i] = 1.0;
            }
        }
        let mut ww: Vec<f32> = warped.iter().map(|v| v * v).collect();
        let mut rw: Vec<f32> = warped.iter().zip(self.gray).map(|(a, b)| a * b).collect();
        let mut scratch = vec![0.0f32; n];
        for plane in [&mut warped, &mut valid, &mut ww, &mut rw] {
            box_mean(plane, w, h, self.radius, &mut scratch);
        }
        for i in 0..n {
            let var_w = (ww[i] - warped[i] * warped[i]).max(0.0);
            let denom = self.var[i] * var_w;
            if valid[i] < 0.999 || denom < 1e-10 {
                continue;
            }
            slice[i] = ((rw[i] - self.mean[i] * warped[i]) / denom.sqrt()).clamp(-1.0, 1.0);
        }
    }
}

/// ZNCC in [−1, 1] per hypothesis and pixel (`factors.len() x h x w`, row-major) of `reference` against
/// `source` (grey, both `h x w`), each reference pixel warped at depth `centre[i]·factors[l]` (network
/// units; `k` with pixel centres at integers, `pose` = source_from_reference), its window shaped by
/// `window`:
/// - [`ZnccWindow::FollowsDepth`]: the window's pixels at their own depths `centre[j]·factors[l]`;
/// - [`ZnccWindow::FrontoParallel`]: the window on the plane z = `centre[i]·factors[l]`, whatever its
///   neighbours' depths;
/// - [`ZnccWindow::Slanted`]: the window on the surface through `centre[i]·factors[l]` whose log depth has
///   the slope of `log centre` smoothed over the window (central differences, at most 5 % per pixel).
///
/// 0 (no evidence) where the window is not wholly inside the source (with planar windows, also the
/// reference) or is flat.
#[allow(clippy::too_many_arguments)]
pub fn zncc_volume(
    reference: &[f32],
    source: &[f32],
    (h, w): (usize, usize),
    centre: &[f32],
    factors: &[f64],
    k: &Matrix3<f64>,
    pose: &RelPose,
    radius: usize,
    window: ZnccWindow,
) -> Vec<f32> {
    let n = h * w;
    let planar = |slopes: Option<&[[f32; 2]]>| {
        planar_windows(
            reference,
            source,
            (h, w),
            centre,
            slopes,
            factors,
            k,
            pose,
            radius,
        )
    };
    match window {
        ZnccWindow::FrontoParallel => return planar(None),
        ZnccWindow::Slanted => return planar(Some(&log_depth_slopes(centre, (h, w), radius))),
        ZnccWindow::FollowsDepth => {}
    }
    let r = Reference::new(reference, (h, w), k, radius);
    let mut out = vec![0.0f32; factors.len() * n];
    out.par_chunks_mut(n)
        .zip(factors.par_iter())
        .for_each(|(slice, &factor)| {
            r.score(source, k, pose, |i| f64::from(centre[i]) * factor, slice);
        });
    out
}

/// Per pixel the slope of `log depth` per pixel in x and y, smoothed over the (2·radius+1)² window and
/// clamped to ±0.05 (0 at the border and where there is no depth).
fn log_depth_slopes(centre: &[f32], (h, w): (usize, usize), radius: usize) -> Vec<[f32; 2]> {
    let mut log: Vec<f32> = centre
        .iter()
        .map(|&d| if d > 0.0 { d.ln() } else { 0.0 })
        .collect();
    let mut scratch = vec![0.0f32; log.len()];
    box_mean(&mut log, w, h, radius, &mut scratch);
    (0..h * w)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            if x == 0 || y == 0 || x + 1 >= w || y + 1 >= h || centre[i] <= 0.0 {
                return [0.0, 0.0];
            }
            let gx = (log[i + 1] - log[i - 1]) / 2.0;
            let gy = (log[i + w] - log[i - w]) / 2.0;
            [gx.clamp(-0.05, 0.05), gy.clamp(-0.05, 0.05)]
        })
        .collect()
}

/// The planar windows of [`zncc_volume`] (`slopes` = None: fronto-parallel): per pixel the window's log
/// depth rises by `slopes[i]` per pixel in x and y about its centre's hypothesis.
#[allow(clippy::too_many_arguments)]
fn planar_windows(
    reference: &[f32],
    source: &[f32],
    (h, w): (usize, usize),
    centre: &[f32],
    slopes: Option<&[[f32; 2]]>,
    factors: &[f64],
    k: &Matrix3<f64>,
    pose: &RelPose,
    radius: usize,
) -> Vec<f32> {
    let n = h * w;
    let r = Reference::new(reference, (h, w), k, radius);
    // A reference pixel q = (x, y, 1) on the plane z goes to z·M·q + K·t in the source; within a window
    // the projection is taken as affine about its centre (the homography's curvature over a 7x7 window
    // is below 0.01 px for rotations under 15°).
    let kinv = k.try_inverse().unwrap_or_else(Matrix3::identity);
    let m = (k * pose.r * kinv).cast::<f32>();
    let kt = (k * pose.t).cast::<f32>();
    let (mx, my) = (m.column(0).into_owned(), m.column(1).into_owned());
    let side = 2 * radius + 1;
    let count = (side * side) as f32;
    let rad = radius as f32;
    let mut out = vec![0.0f32; factors.len() * n];
    if h <= 2 * radius || w <= 2 * radius || h < 2 || w < 2 {
        return out;
    }
    let (umax, vmax) = ((w - 1) as f32, (h - 1) as f32);
    out.par_chunks_mut(n)
        .zip(factors.par_iter())
        .for_each(|(slice, &factor)| {
            for y in radius..h - radius {
                for x in radius..w - radius {
                    let i = y * w + x;
                    let z = centre[i] * factor as f32;
                    if z.is_nan() || z <= 0.0 || r.var[i] < 1e-10 {
                        continue;
                    }
                    let c = m * Vector3::new(x as f32, y as f32, 1.0);
                    let p = c * z + kt;
                    if p.z <= 1e-6 {
                        continue;
                    }
                    let (u, v) = (p.x / p.z, p.y / p.z);
                    // d(u, v) / d(x, y) at the centre; the depth z·exp(gx·dx + gy·dy) adds gx·z·c.
                    let [gx, gy] = slopes.map_or([0.0, 0.0], |s| s[i]);
                    let (ex, ey) = ((mx + c * gx) * z, (my + c * gy) * z);
                    let (dux, duy) = ((ex.x - u * ex.z) / p.z, (ey.x - u * ey.z) / p.z);
                    let (dvx, dvy) = ((ex.y - v * ex.z) / p.z, (ey.y - v * ey.z) / p.z);
                    let (su, sv) = (rad * (dux.abs() + duy.abs()), rad * (dvx.abs() + dvy.abs()));
                    if !(u - su >= 0.0 && v - sv >= 0.0 && u + su <= umax && v + sv <= vmax) {
                        continue;
                    }
                    let (mut sw, mut sww, mut srw) = (0.0f32, 0.0f32, 0.0f32);
                    for dy in 0..side {
                        let oy = dy as f32 - rad;
                        let (mut uu, mut vv) = (u + duy * oy - dux * rad, v + dvy * oy - dvx * rad);
                        let row = &reference[(y + dy - radius) * w + x - radius..][..side];
                        for &rv in row {
                            let val = bilinear_inside(source, w, h, uu, vv);
                            sw += val;
                            sww += val * val;
                            srw += val * rv;
                            uu += dux;
                            vv += dvx;
                        }
                    }
                    let mean_w = sw / count;
                    let var_w = (sww / count - mean_w * mean_w).max(0.0);
                    let denom = r.var[i] * var_w;
                    if denom < 1e-10 {
                        continue;
                    }
                    slice[i] = ((srw / count - r.mean[i] * mean_w) / denom.sqrt()).clamp(-1.0, 1.0);
                }
            }
        });
    out
}

/// Bilinear sample at (u, v) known to lie within `[0, w-1] x [0, h-1]` (`w, h >= 2`).
#[inline]
fn bilinear_inside(data: &[f32], w: usize, h: usize, u: f32, v: f32) -> f32 {
    let (x0, y0) = ((u as usize).min(w - 2), (v as usize).min(h - 2));
    let (fx, fy) = (u - x0 as f32, v - y0 as f32);
    let i = y0 * w + x0;
    let (a, b, c, d) = (data[i], data[i + 1], data[i + w], data[i + w + 1]);
    (a + (b - a) * fx) * (1.0 - fy) + (c + (d - c) * fx) * fy
}

/// ZNCC per pose hypothesis and pixel (`poses.len() x h x w`) of `reference` against `source`, each
/// reference pixel warped at its depth `depth[i]` (network units; 0 = none, no evidence) with each
/// hypothesis `source_from_reference` — the photometric score of a pose cost volume.
pub fn zncc_pose_volume(
    reference: &[f32],
    source: &[f32],
    (h, w): (usize, usize),
    depth: &[f32],
    poses: &[RelPose],
    k: &Matrix3<f64>,
    radius: usize,
) -> Vec<f32> {
    let n = h * w;
    let r = Reference::new(reference, (h, w), k, radius);
    let mut out = vec![0.0f32; poses.len() * n];
    out.par_chunks_mut(n)
        .zip(poses.par_iter())
        .for_each(|(slice, pose)| {
            r.score(source, k, pose, |i| f64::from(depth[i]), slice);
        });
    out
}

/// Mean of each `stride x stride` cell of an `l x h x w` volume, to `l x hs x ws` (cells clipped at the
/// border; a cell without pixels is 0).
pub fn pool_volume(
    volume: &[f32],
    l: usize,
    (h, w): (usize, usize),
    (hs, ws): (usize, usize),
    stride: usize,
) -> Vec<f32> {
    let mut out = vec![0.0f32; l * hs * ws];
    for (slice, small) in volume.chunks(h * w).zip(out.chunks_mut(hs * ws)) {
        for (j, o) in small.iter_mut().enumerate() {
            let (y0, x0) = ((j / ws) * stride, (j % ws) * stride);
            let (y1, x1) = ((y0 + stride).min(h), (x0 + stride).min(w));
            if y0 >= y1 || x0 >= x1 {
                continue;
            }
            let sum: f32 = (y0..y1)
                .map(|y| slice[y * w + x0..y * w + x1].iter().sum::<f32>())
                .sum();
            *o = sum / ((y1 - y0) * (x1 - x0)) as f32;
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A textured plane at depth 2 seen by a reference and a source 0.2 units to its right (focal length
    /// 60 px, pixel centres at integers): the grey images (`h x w`), K and source_from_reference.
    pub(crate) fn textured_plane(
        (h, w): (usize, usize),
    ) -> (Vec<f32>, Vec<f32>, Matrix3<f64>, RelPose) {
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        let k = Matrix3::new(60.0, 0.0, cx, 0.0, 60.0, cy, 0.0, 0.0, 1.0);
        let pose = RelPose {
            r: Matrix3::identity(),
            t: Vector3::new(-0.2, 0.0, 0.0),
        };
        // Texture as a function of the point on the plane z = 2.
        let tex = |x: f64, y: f64| {
            ((23.0 * x).sin() * (17.0 * y).cos() + (41.0 * x + 9.0 * y).sin()) as f32
        };
        let render = |camera_x: f64| -> Vec<f32> {
            (0..h * w)
                .map(|i| {
                    let (u, v) = ((i % w) as f64, (i / w) as f64);
                    tex((u - cx) / 60.0 * 2.0 + camera_x, (v - cy) / 60.0 * 2.0)
                })
                .collect()
        };
        (render(0.0), render(0.2), k, pose)
    }

    /// A grey image as a `1 x 3 x H x W` tensor.
    pub(crate) fn grey_image(g: &[f32], (h, w): (usize, usize)) -> Tensor {
        Tensor::from_vec(g.to_vec(), (1, 1, h, w), &candle_core::Device::Cpu)
            .and_then(|t| t.repeat((1, 3, 1, 1)))
            .unwrap_or_else(|e| panic!("{e}"))
    }

    /// Sets every variable to zero but `zncc_gain`, which becomes `gain`: a net whose learned costs are
    /// flat, so that only the photometric channel decides.
    pub(crate) fn zero_all_but_gain(varmap: &candle_nn::VarMap, gain: f32) {
        for (name, var) in varmap
            .data()
            .lock()
            .unwrap_or_else(|e| panic!("{e}"))
            .iter()
        {
            let t = var.as_tensor();
            let v = if name == "zncc_gain" {
                Tensor::full(gain, t.shape(), t.device())
            } else {
                t.zeros_like()
            };
            var.set(&v.unwrap_or_else(|e| panic!("{e}")))
                .unwrap_or_else(|e| panic!("{e}"));
        }
    }

    /// Each slice's mean over the pixels every hypothesis sees on the 48x64 plane (the left part of the reference
    /// leaves the source).
    fn inner_means(v: &[f32], (h, w): (usize, usize)) -> Vec<f32> {
        v.chunks(h * w)
            .map(|slice| {
                let inner: Vec<f32> = (0..h * w)
                    .filter(|i| i % w >= 16 && i % w < 60 && i / w >= 4 && i / w < 44)
                    .map(|i| slice[i])
                    .collect();
                inner.iter().sum::<f32>() / inner.len() as f32
            })
            .collect()
    }

    #[test]
    fn the_true_depth_scores_best() {
        let size = (48, 64);
        let (r, s, k, pose) = textured_plane(size);
        let n = size.0 * size.1;
        // Centre 5 % too far; the hypothesis 1/1.05 is the truth.
        let centre = vec![2.1f32; n];
        let factors = [0.8, 0.9, 1.0 / 1.05, 1.0, 1.1, 1.2];
        for window in [
            ZnccWindow::FollowsDepth,
            ZnccWindow::FrontoParallel,
            ZnccWindow::Slanted,
        ] {
            let v = zncc_volume(&r, &s, size, &centre, &factors, &k, &pose, 3, window);
            let scores = inner_means(&v, size);
            assert!(scores[2] > 0.99, "{scores:?}");
            for (l, s) in scores.iter().enumerate() {
                if l != 2 {
                    assert!(*s < scores[2] - 0.03, "{scores:?}");
                }
            }
        }
    }

    #[test]
    fn fronto_parallel_windows_do_not_follow_the_neighbours_depths() {
        let size = (48, 64);
        let (r, s, k, pose) = textured_plane(size);
        let n = size.0 * size.1;
        // The current depth 5 % off the plane z = 2, in alternate directions on alternate columns.
        let sign = |i: usize| if i % 2 == 0 { 1.0f32 } else { -1.0 };
        let centre: Vec<f32> = (0..n).map(|i| 2.0 * (1.0 + 0.05 * sign(i))).collect();
        // Hypothesis 0 puts the even columns on the plane.
        let factors = [1.0 / 1.05];
        let even_mean = |v: &[f32]| {
            let (h, w) = size;
            let even: Vec<f32> = (0..n)
                .filter(|i| i % 2 == 0 && i % w >= 16 && i % w < 60 && i / w >= 4 && i / w < h - 4)
                .map(|i| v[i])
                .collect();
            even.iter().sum::<f32>() / even.len() as f32
        };
        let score = |window| {
            even_mean(&zncc_volume(
                &r, &s, size, &centre, &factors, &k, &pose, 3, window,
            ))
        };
        let (fronto, follows) = (
            score(ZnccWindow::FrontoParallel),
            score(ZnccWindow::FollowsDepth),
        );
        assert!(fronto > 0.99, "fronto-parallel {fronto}");
        // Each window pixel at its own depth: the odd columns, 10 % off, blur the window (0.84).
        assert!(
            follows < fronto - 0.1,
            "follows {follows}, fronto-parallel {fronto}"
        );
    }

    #[test]
    fn slanted_windows_match_a_slanted_plane_that_fronto_parallel_ones_blur() {
        // The plane z = 2 + x (45° about the y axis), textured by its (x, y), seen from the origin and
        // from a source 0.4 to the right (f = 60 px).
        let (h, w) = (48usize, 64usize);
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        let k = Matrix3::new(60.0, 0.0, cx, 0.0, 60.0, cy, 0.0, 0.0, 1.0);
        let pose = RelPose {
            r: Matrix3::identity(),
            t: Vector3::new(-0.4, 0.0, 0.0),
        };
        let hit = |camera_x: f64, i: usize| {
            let (dx, dy) = (((i % w) as f64 - cx) / 60.0, ((i / w) as f64 - cy) / 60.0);
            // camera_x + s·dx = x and s = 2 + x on the plane.
            let s = (2.0 + camera_x) / (1.0 - dx);
            (camera_x + s * dx, s * dy, s)
        };
        let tex = |x: f64, y: f64| {
            ((23.0 * x).sin() * (17.0 * y).cos() + (41.0 * x + 9.0 * y).sin()) as f32
        };
        let render = |camera_x: f64| -> Vec<f32> {
            (0..h * w)
                .map(|i| {
                    let (x, y, _) = hit(camera_x, i);
                    tex(x, y)
                })
                .collect()
        };
        let (r, s) = (render(0.0), render(0.4));
        let depth: Vec<f32> = (0..h * w).map(|i| hit(0.0, i).2 as f32).collect();
        let inner = |v: &[f32]| {
            let vals: Vec<f32> = (0..h * w)
                .filter(|i| i % w >= 20 && i % w < 56 && i / w >= 6 && i / w < h - 6)
                .map(|i| v[i])
                .collect();
            vals.iter().sum::<f32>() / vals.len() as f32
        };
        let run = |window| {
            inner(&zncc_volume(
                &r,
                &s,
                (h, w),
                &depth,
                &[1.0],
                &k,
                &pose,
                3,
                window,
            ))
        };
        let (slanted, fronto, follows) = (
            run(ZnccWindow::Slanted),
            run(ZnccWindow::FrontoParallel),
            run(ZnccWindow::FollowsDepth),
        );
        // Slanted and following windows both match (0.977: bilinear resampling of a texture near its
        // Nyquist rate limits both); fronto-parallel ones see the texture sheared (0.84).
        assert!(
            slanted > 0.97 && (slanted - follows).abs() < 0.005,
            "slanted {slanted}, follows {follows}"
        );
        assert!(
            fronto < slanted - 0.1,
            "fronto-parallel {fronto}, slanted {slanted}"
        );
    }

    #[test]
    fn the_true_pose_scores_best() {
        let size = (48, 64);
        let (r, s, k, pose) = textured_plane(size);
        let n = size.0 * size.1;
        let depth = vec![2.0f32; n];
        // The truth, then rotations of ±1° about y and x, then a translation 25 % too long.
        let turn = |axis: Vector3<f64>| RelPose {
            r: *nalgebra::Rotation3::new(axis * 1f64.to_radians()).matrix() * pose.r,
            t: pose.t,
        };
        let hypotheses = [
            pose,
            turn(Vector3::y()),
            turn(-Vector3::y()),
            turn(Vector3::x()),
            RelPose {
                r: pose.r,
                t: pose.t * 1.25,
            },
        ];
        let v = zncc_pose_volume(&r, &s, size, &depth, &hypotheses, &k, 3);
        let scores = inner_means(&v, size);
        assert!(scores[0] > 0.99, "{scores:?}");
        for s in &scores[1..] {
            assert!(*s < scores[0] - 0.03, "{scores:?}");
        }
        // A pixel without depth has no evidence.
        let none = zncc_pose_volume(&r, &s, size, &vec![0.0; n], &hypotheses[..1], &k, 3);
        assert!(none.iter().all(|x| *x == 0.0));
    }

    #[test]
    fn pooling_averages_cells_and_clips_the_border() {
        // One 5 x 6 slice of 0..30, cells of 4: the last row and columns form partial cells.
        let v: Vec<f32> = (0..30).map(|i| i as f32).collect();
        let p = pool_volume(&v, 1, (5, 6), (2, 2), 4);
        let cell = |ys: std::ops::Range<usize>, xs: std::ops::Range<usize>| {
            let vals: Vec<f32> = ys
                .flat_map(|y| xs.clone().map(move |x| (y * 6 + x) as f32))
                .collect();
            vals.iter().sum::<f32>() / vals.len() as f32
        };
        assert_eq!(
            p,
            vec![
                cell(0..4, 0..4),
                cell(0..4, 4..6),
                cell(4..5, 0..4),
                cell(4..5, 4..6)
            ]
        );
    }
}
