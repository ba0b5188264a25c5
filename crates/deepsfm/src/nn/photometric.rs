//! A classical photometric channel for the learned D-CV (our hybrid; not in DeepSFM): per source and
//! per-pixel depth hypothesis, the windowed zero-mean normalised cross-correlation (ZNCC) of the reference's
//! grey image with the source warped at each pixel's own hypothesis depth, at the image's full resolution —
//! the score of plane-sweep stereo (Collins, CVPR 1996; COLMAP's patch-match photometric term) that
//! [`crate::classical::depth_volume`] uses for the classical aggregator. The learned D-CV sees its features at 1/4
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
use sfm_core::image::{zncc, ZNCC_MIN_VARIANCE_PRODUCT};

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

/// The reference's window statistics and inverse intrinsics, shared by every hypothesis.
struct Reference<'a> {
    gray: &'a [f32],
    kinv: Matrix3<f64>,
    mean: Vec<f32>,
    var: Vec<f32>,
    size: (usize, usize),
    radius: usize,
}

impl<'a> Reference<'a> {
    fn new(gray: &'a [f32], (h, w): (usize, usize), k: &Matrix3<f64>, radius: usize) -> Self {
        let n = h * w;
        let kinv = k.try_inverse().unwrap_or_else(Matrix3::identity);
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
            kinv,
            mean,
            var,
            size: (h, w),
            radius,
        }
    }

    /// One hypothesis: every pixel i warped at depth `depth(i)` with `pose` into the source (`pairs`: its
    /// pixels with their right neighbours, [`neighbour_pairs`]), its window's pixels at their own depths;
    /// the ZNCC into `slice` (0 where the window leaves the source or is flat; `slice` holds zeros on
    /// entry; no evidence in an image under 2 pixels wide or high).
    ///
    /// Streams the image row by row: each warped row's four planes (warped value, valid, square, product
    /// with the reference) are summed over the window's width into a ring of the last 2r + 2 rows, and
    /// running column sums over that ring give every window's sums, so the work stays in a few
    /// kilobytes and every pass but the warp runs over contiguous rows.
    fn score(
        &self,
        pairs: &[[f32; 2]],
        k: &Matrix3<f64>,
        pose: &RelPose,
        depth: impl Fn(usize) -> f32,
        slice: &mut [f32],
    ) {
        let (h, w) = self.size;
        let r = self.radius;
        if h < 2 || w < 2 {
            return;
        }
        // Pixel (x, y) at depth z lands at z·(M·(x, y, 1)) + K·t, M = K·R·K⁻¹ (in f32: a thousandth of
        // a pixel at most, far below the bilinear sample's resolution).
        let m = (k * pose.r * self.kinv).cast::<f32>();
        let kt = (k * pose.t).cast::<f32>();
        let (wmax, hmax) = ((w - 1) as f32, (h - 1) as f32);
        let (xmax, ymax) = ((w - 2) as f32, (h - 2) as f32);
        let slots = 2 * r + 2;
        // Planes: warped, valid, warped², warped·reference; `ring[(plane·slots + slot)·w + x]`.
        let mut raw = vec![0.0f32; 4 * w];
        let mut ring = vec![0.0f32; 4 * slots * w];
        let mut acc = vec![0.0f32; 4 * w];
        let (mut cell, mut fx, mut fy) = (vec![0u32; w], vec![0.0f32; w], vec![0.0f32; w]);
        let (mut top, mut bottom) = (vec![[0.0f32; 2]; w], vec![[0.0f32; 2]; w]);
        let count_x: Vec<f32> = (0..w)
            .map(|x| ((x + r).min(w - 1) + 1 - x.saturating_sub(r)) as f32)
            .collect();
        let mut added = 0;
        for y in 0..h {
            let last = (y + r).min(h - 1);
            while added <= last {
                let yr = added;
                let (warped, rest) = raw.split_at_mut(w);
                let (valid, rest) = rest.split_at_mut(w);
                let (ww, rw) = rest.split_at_mut(w);
                let row = m * Vector3::new(0.0, yr as f32, 1.0);
                let gray = &self.gray[yr * w..][..w];
                // Three passes, so that the first and last vectorise: the bilinear cells, the loads,
                // the blends.
                for x in 0..w {
                    let z = depth(yr * w + x);
                    let xf = x as f32;
                    let pz = z * (row.z + m[(2, 0)] * xf) + kt.z;
                    let inv = 1.0 / pz;
                    let u = (z * (row.x + m[(0, 0)] * xf) + kt.x) * inv;
                    let v = (z * (row.y + m[(1, 0)] * xf) + kt.y) * inv;
                    let inside =
                        z > 0.0 && pz > 1e-9 && u >= 0.0 && v >= 0.0 && u <= wmax && v <= hmax;
                    let (uu, vv) = if inside { (u, v) } else { (0.0, 0.0) };
                    let (x0, y0) = (uu.floor().min(xmax), vv.floor().min(ymax));
                    cell[x] = small_index(y0) * w as u32 + small_index(x0);
                    fx[x] = uu - x0;
                    fy[x] = vv - y0;
                    valid[x] = if inside { 1.0 } else { 0.0 };
                }
                for x in 0..w {
                    let i = cell[x] as usize;
                    (top[x], bottom[x]) = (pairs[i], pairs[i + w]);
                }
                for x in 0..w {
                    let ([a, b], [c, d]) = (top[x], bottom[x]);
                    let s = ((a + (b - a) * fx[x]) * (1.0 - fy[x]) + (c + (d - c) * fx[x]) * fy[x])
                        * valid[x];
                    warped[x] = s;
                    ww[x] = s * s;
                    rw[x] = s * gray[x];
                }
                let slot = yr % slots;
                for p in 0..4 {
                    let out = &mut ring[(p * slots + slot) * w..][..w];
                    row_window_sums(&raw[p * w..][..w], r, out);
                    for (a, v) in acc[p * w..][..w].iter_mut().zip(out.iter()) {
                        *a += v;
                    }
                }
                added += 1;
            }
            if y > r {
                let slot = (y - r - 1) % slots;
                for p in 0..4 {
                    let old = &ring[(p * slots + slot) * w..][..w];
                    for (a, v) in acc[p * w..][..w].iter_mut().zip(old) {
                        *a -= v;
                    }
                }
            }
            let count_y = (last + 1 - y.saturating_sub(r)) as f32;
            let (sw, rest) = acc.split_at(w);
            let (sv, rest) = rest.split_at(w);
            let (sww, srw) = rest.split_at(w);
            let (mean_r, var_r) = (&self.mean[y * w..][..w], &self.var[y * w..][..w]);
            let out = &mut slice[y * w..][..w];
            // Branch-free, so that it vectorises.
            for x in 0..w {
                let count = count_x[x] * count_y;
                let inv = 1.0 / count;
                let mean_w = sw[x] * inv;
                let var_w = (sww[x] * inv - mean_w * mean_w).max(0.0);
                let score = zncc(srw[x] * inv - mean_r[x] * mean_w, var_r[x], var_w);
                let whole = sv[x] >= count - 0.5 && var_r[x] * var_w >= ZNCC_MIN_VARIANCE_PRODUCT;
                out[x] = if whole { score } else { 0.0 };
            }
        }
    }
}

/// Per pixel of `row`, the sum over the 2r + 1 pixels about it (clipped at the ends) into `out`.
fn row_window_sums(row: &[f32], r: usize, out: &mut [f32]) {
    let w = row.len();
    let direct = |x: usize| {
        row[x.saturating_sub(r)..=(x + r).min(w - 1)]
            .iter()
            .sum::<f32>()
    };
    if w <= 2 * r {
        for (x, o) in out.iter_mut().enumerate() {
            *o = direct(x);
        }
        return;
    }
    // The interior as 2r + 1 shifted contiguous adds, which vectorise.
    let inner = &mut out[r..w - r];
    inner.copy_from_slice(&row[..w - 2 * r]);
    for shift in 1..=2 * r {
        for (o, v) in inner.iter_mut().zip(&row[shift..][..w - 2 * r]) {
            *o += v;
        }
    }
    for x in (0..r).chain(w - r..w) {
        out[x] = direct(x);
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
    let pairs = neighbour_pairs(source);
    let mut out = vec![0.0f32; factors.len() * n];
    out.par_chunks_mut(n)
        .zip(factors.par_iter())
        .for_each(|(slice, &factor)| {
            r.score(&pairs, k, pose, |i| centre[i] * factor as f32, slice);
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
///
/// Row by row, every window offset is sampled for the whole row at once ([`RowWindows`]), so that the
/// sums run over contiguous arrays.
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
    let mut out = vec![0.0f32; factors.len() * n];
    if h <= 2 * radius || w <= 2 * radius || h < 2 || w < 2 {
        return out;
    }
    let r = Reference::new(reference, (h, w), k, radius);
    // A reference pixel q = (x, y, 1) on the plane z goes to z·M·q + K·t in the source; within a window
    // the projection is taken as affine about its centre (the homography's curvature over a 7x7 window
    // is below 0.01 px for rotations under 15°).
    let kinv = k.try_inverse().unwrap_or_else(Matrix3::identity);
    let m = (k * pose.r * kinv).cast::<f32>();
    let kt = (k * pose.t).cast::<f32>();
    let (mx, my) = (m.column(0).into_owned(), m.column(1).into_owned());
    let rad = radius as f32;
    let count = ((2 * radius + 1) * (2 * radius + 1)) as f32;
    let (umax, vmax) = ((w - 1) as f32, (h - 1) as f32);
    let x_range = radius..w - radius;
    let pairs = neighbour_pairs(source);
    out.par_chunks_mut(n)
        .zip(factors.par_iter())
        .for_each(|(slice, &factor)| {
            let mut row = RowWindows::new(x_range.len());
            for y in radius..h - radius {
                let mut any = false;
                for (j, x) in x_range.clone().enumerate() {
                    let i = y * w + x;
                    row.inside[j] = false;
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
                    row.inside[j] = true;
                    (row.u[j], row.v[j]) = (u, v);
                    (row.dux[j], row.duy[j], row.dvx[j], row.dvy[j]) = (dux, duy, dvx, dvy);
                    any = true;
                }
                if !any {
                    continue;
                }
                for sums in [&mut row.sw, &mut row.sww, &mut row.srw] {
                    sums.iter_mut().for_each(|s| *s = 0.0);
                }
                for dy in 0..=2 * radius {
                    let ref_row = &reference[(y + dy - radius) * w..][..w];
                    for dx in 0..=2 * radius {
                        let offset = [dx as f32 - rad, dy as f32 - rad];
                        row.accumulate(&pairs, (h, w), offset, &ref_row[dx..][..x_range.len()]);
                    }
                }
                for (j, x) in x_range.clone().enumerate() {
                    let i = y * w + x;
                    let (sw, sww, srw) = (row.sw[j], row.sww[j], row.srw[j]);
                    let mean_w = sw / count;
                    let var_w = (sww / count - mean_w * mean_w).max(0.0);
                    if !row.inside[j] || r.var[i] * var_w < ZNCC_MIN_VARIANCE_PRODUCT {
                        continue;
                    }
                    slice[i] = zncc(srw / count - r.mean[i] * mean_w, r.var[i], var_w);
                }
            }
        });
    out
}

/// One reference row's planar windows at one hypothesis, per pixel (one array per quantity, so that
/// the passes over a row vectorise): the window centre (u, v) in the source, the affine map's
/// derivatives, and the running window sums of the warped source, its square and its product with the
/// reference.
struct RowWindows {
    inside: Vec<bool>,
    u: Vec<f32>,
    v: Vec<f32>,
    dux: Vec<f32>,
    duy: Vec<f32>,
    dvx: Vec<f32>,
    dvy: Vec<f32>,
    sw: Vec<f32>,
    sww: Vec<f32>,
    srw: Vec<f32>,
    /// One offset's bilinear cells: the top-left source index, the fractions, and the cell's top and
    /// bottom pairs of source values.
    cell: Vec<u32>,
    fx: Vec<f32>,
    fy: Vec<f32>,
    top: Vec<[f32; 2]>,
    bottom: Vec<[f32; 2]>,
}

impl RowWindows {
    fn new(len: usize) -> Self {
        let zeros = || vec![0.0f32; len];
        Self {
            inside: vec![false; len],
            u: zeros(),
            v: zeros(),
            dux: zeros(),
            duy: zeros(),
            dvx: zeros(),
            dvy: zeros(),
            sw: zeros(),
            sww: zeros(),
            srw: zeros(),
            cell: vec![0; len],
            fx: zeros(),
            fy: zeros(),
            top: vec![[0.0; 2]; len],
            bottom: vec![[0.0; 2]; len],
        }
    }

    /// Adds every pixel's window sample at `offset` (pixels from its centre) to its sums (`pairs`: the
    /// source's pixels with their right neighbours, [`neighbour_pairs`]); `reference`
    /// holds the reference's values at that offset, pixel by pixel. Pixels whose window is not inside
    /// the source sample a clamped position and are discarded by the caller.
    fn accumulate(
        &mut self,
        pairs: &[[f32; 2]],
        (h, w): (usize, usize),
        [ox, oy]: [f32; 2],
        reference: &[f32],
    ) {
        let n = self.u.len();
        let (umax, vmax) = ((w - 1) as f32, (h - 1) as f32);
        let (xmax, ymax) = ((w - 2) as f32, (h - 2) as f32);
        let (u, v, dux, duy, dvx, dvy) = (
            &self.u[..n],
            &self.v[..n],
            &self.dux[..n],
            &self.duy[..n],
            &self.dvx[..n],
            &self.dvy[..n],
        );
        let (cell, fx, fy) = (&mut self.cell[..n], &mut self.fx[..n], &mut self.fy[..n]);
        // Three passes, so that the first and last vectorise across pixels: cells, loads, sums.
        for j in 0..n {
            let uu = (u[j] + dux[j] * ox + duy[j] * oy).clamp(0.0, umax);
            let vv = (v[j] + dvx[j] * ox + dvy[j] * oy).clamp(0.0, vmax);
            let (x0, y0) = (uu.floor().min(xmax), vv.floor().min(ymax));
            cell[j] = small_index(y0) * w as u32 + small_index(x0);
            fx[j] = uu - x0;
            fy[j] = vv - y0;
        }
        let (top, bottom) = (&mut self.top[..n], &mut self.bottom[..n]);
        for j in 0..n {
            let i = cell[j] as usize;
            (top[j], bottom[j]) = (pairs[i], pairs[i + w]);
        }
        let (sw, sww, srw) = (&mut self.sw[..n], &mut self.sww[..n], &mut self.srw[..n]);
        let reference = &reference[..n];
        for j in 0..n {
            let ([a, b], [c, d]) = (top[j], bottom[j]);
            let val = (a + (b - a) * fx[j]) * (1.0 - fy[j]) + (c + (d - c) * fx[j]) * fy[j];
            sw[j] += val;
            sww[j] += val * val;
            srw[j] += val * reference[j];
        }
    }
}

/// Every value with the next one (the last with itself): a bilinear cell's top or bottom in one load.
fn neighbour_pairs(data: &[f32]) -> Vec<[f32; 2]> {
    data.iter()
        .zip(data.iter().skip(1).chain(data.last()))
        .map(|(&a, &b)| [a, b])
        .collect()
}

/// `x` (a whole number in [0, 2^23)) as an integer: `x + 2^23` holds it in its mantissa. A bit cast,
/// where `as` would be a saturating conversion that keeps the loop from vectorising.
#[inline]
fn small_index(x: f32) -> u32 {
    (x + 8_388_608.0).to_bits() - 0x4B00_0000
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
    let pairs = neighbour_pairs(source);
    let mut out = vec![0.0f32; poses.len() * n];
    out.par_chunks_mut(n)
        .zip(poses.par_iter())
        .for_each(|(slice, pose)| {
            r.score(&pairs, k, pose, |i| depth[i], slice);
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

    /// The ZNCC of two equally long lists of samples.
    fn direct_zncc(a: &[f32], b: &[f32]) -> f32 {
        let count = a.len() as f32;
        let (ma, mb) = (a.iter().sum::<f32>() / count, b.iter().sum::<f32>() / count);
        let cov: f32 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
        let va: f32 = a.iter().map(|x| (x - ma).powi(2)).sum();
        let vb: f32 = b.iter().map(|y| (y - mb).powi(2)).sum();
        cov / (va * vb).sqrt()
    }

    /// Two unrelated smooth textures (`h x w`), so that scores spread over [−1, 1], and a slanted
    /// surface (about 0.5 % of log depth per pixel) with a ripple, so that slopes vary.
    fn unrelated_textures_on_a_rippled_slant((h, w): (usize, usize)) -> [Vec<f32>; 3] {
        let texture = |a: f32, b: f32, i: usize| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            (a * x + 0.3 * y).sin() + (0.2 * x - b * y).cos() * 0.7
        };
        let reference: Vec<f32> = (0..h * w).map(|i| texture(0.45, 0.35, i)).collect();
        let source: Vec<f32> = (0..h * w).map(|i| texture(0.31, 0.52, i)).collect();
        let centre: Vec<f32> = (0..h * w)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                2.0 * (0.005 * x - 0.003 * y + 0.01 * (0.3 * x).sin()).exp()
            })
            .collect();
        [reference, source, centre]
    }

    /// Windows that follow the depth (the pose channel's, and `ZnccWindow::FollowsDepth`'s) against a
    /// direct warp: each window pixel at its own depth, projected through the pose in f64, sampled
    /// bilinearly and correlated with the reference.
    #[test]
    fn windows_that_follow_the_depth_match_a_direct_warp() {
        let (h, w) = (40usize, 56usize);
        let k = Matrix3::new(50.0, 0.0, 27.5, 0.0, 52.0, 19.5, 0.0, 0.0, 1.0);
        let pose = RelPose {
            r: *nalgebra::Rotation3::new(Vector3::new(0.02, -0.05, 0.03)).matrix(),
            t: Vector3::new(-0.2, 0.05, 0.03),
        };
        let [reference, source, depth] = unrelated_textures_on_a_rippled_slant((h, w));
        let radius = 3;
        let scores = zncc_pose_volume(&reference, &source, (h, w), &depth, &[pose], &k, radius);
        let kinv = k.try_inverse().unwrap_or_else(|| panic!("K"));
        let project = |j: usize| {
            let ray = kinv * Vector3::new((j % w) as f64, (j / w) as f64, 1.0);
            let p = k * (pose.r * (ray * f64::from(depth[j])) + pose.t);
            (p.x / p.z, p.y / p.z)
        };
        let (mut compared, mut worst) = (0, 0.0f32);
        let mut border = 0;
        for (i, &got) in scores.iter().enumerate() {
            let (x, y) = (i % w, i / w);
            // Windows are clipped at the image's border.
            let (xs, ys) = (
                x.saturating_sub(radius)..=(x + radius).min(w - 1),
                y.saturating_sub(radius)..=(y + radius).min(h - 1),
            );
            let window: Vec<usize> = ys
                .flat_map(|qy| xs.clone().map(move |qx| qy * w + qx))
                .collect();
            let warped: Vec<Option<f32>> = window
                .iter()
                .map(|&j| {
                    let (u, v) = project(j);
                    sample(&source, w, h, u, v)
                })
                .collect();
            let Some(warped) = warped.into_iter().collect::<Option<Vec<f32>>>() else {
                // f32 may keep a sample a hair inside where f64 puts it outside.
                continue;
            };
            let own: Vec<f32> = window.iter().map(|&j| reference[j]).collect();
            compared += 1;
            border += usize::from(window.len() < 49);
            worst = worst.max((got - direct_zncc(&own, &warped)).abs());
        }
        assert!(compared > 800, "only {compared} scores compared");
        assert!(
            border > 50,
            "only {border} clipped windows of {compared} compared"
        );
        assert!(worst < 1e-3, "largest difference {worst}");
    }

    /// The row-wise planar windows against a direct warp: every window pixel's ray cut with the window's
    /// surface (log depth with the window's slope, not its linearisation) and projected into the source
    /// through the pose, sampled bilinearly, and correlated with the reference. Both images are
    /// unrelated smooth textures, so the scores spread over [−1, 1] and any misplaced sample shows.
    #[test]
    fn planar_windows_match_a_direct_warp_of_each_window_pixel() {
        let (h, w) = (40usize, 56usize);
        let k = Matrix3::new(50.0, 0.0, 27.5, 0.0, 52.0, 19.5, 0.0, 0.0, 1.0);
        let pose = RelPose {
            r: *nalgebra::Rotation3::new(Vector3::new(0.02, -0.05, 0.03)).matrix(),
            t: Vector3::new(-0.2, 0.05, 0.03),
        };
        let [reference, source, centre] = unrelated_textures_on_a_rippled_slant((h, w));
        let radius = 3;
        let factors = [0.95, 1.0, 1.08];
        let kinv = k.try_inverse().unwrap_or_else(|| panic!("K"));
        for window in [ZnccWindow::FrontoParallel, ZnccWindow::Slanted] {
            let scores = zncc_volume(
                &reference,
                &source,
                (h, w),
                &centre,
                &factors,
                &k,
                &pose,
                radius,
                window,
            );
            let slopes = log_depth_slopes(&centre, (h, w), radius);
            let (mut compared, mut worst) = (0, 0.0f32);
            for (l, factor) in factors.iter().enumerate() {
                for i in 0..h * w {
                    let (x, y) = (i % w, i / w);
                    if x < radius || y < radius || x + radius >= w || y + radius >= h {
                        assert_eq!(scores[l * h * w + i], 0.0);
                        continue;
                    }
                    let [gx, gy] = match window {
                        ZnccWindow::Slanted => slopes[i],
                        _ => [0.0, 0.0],
                    };
                    let z = f64::from(centre[i]) * factor;
                    let mut pairs = Vec::new();
                    let r = radius as i32;
                    for oy in -r..=r {
                        for ox in -r..=r {
                            let (qx, qy) = (x as i32 + ox, y as i32 + oy);
                            let depth = z * f64::from(gx * ox as f32 + gy * oy as f32).exp();
                            let ray = kinv * Vector3::new(f64::from(qx), f64::from(qy), 1.0);
                            let p = k * (pose.r * (ray * depth) + pose.t);
                            let (u, v) = (p.x / p.z, p.y / p.z);
                            let margin = u.min(v).min((w - 1) as f64 - u).min((h - 1) as f64 - v);
                            pairs.push((reference[qy as usize * w + qx as usize], margin, (u, v)));
                        }
                    }
                    let got = scores[l * h * w + i];
                    let margin = pairs.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
                    // The affine window is within a few hundredths of a pixel of the exact one, so
                    // windows near the source's border may fall either way.
                    if margin < -0.05 {
                        assert_eq!(got, 0.0, "{window:?}: the window at {i} leaves the source");
                    }
                    if margin < 1.0 {
                        continue;
                    }
                    let warped: Vec<f32> = pairs
                        .iter()
                        .filter_map(|&(_, _, (u, v))| sample(&source, w, h, u, v))
                        .collect();
                    assert!(got != 0.0, "{window:?}: no score at {i}");
                    let own: Vec<f32> = pairs.iter().map(|p| p.0).collect();
                    let want = direct_zncc(&own, &warped);
                    compared += 1;
                    worst = worst.max((got - want).abs());
                }
            }
            eprintln!("{window:?}: {compared} scores compared, largest difference {worst}");
            assert!(
                compared > 3000,
                "{window:?}: only {compared} scores compared"
            );
            assert!(worst < 0.01, "{window:?}: largest difference {worst}");
        }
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
