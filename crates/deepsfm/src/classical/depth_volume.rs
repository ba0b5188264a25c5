//! The depth cost volume with fixed features, for the conventional plane sweep (Collins, "A space-sweep
//! approach to true multi-image matching", CVPR 1996) that gives every frame its initial depth, and for the
//! classical aggregator of the refinement loop. Following the D-CV of DeepSFM (Wei et al., ECCV 2020, §3.2)
//! each of L fronto-parallel planes, uniform in inverse depth, warps every source frame into the reference;
//! the photometric part is the windowed zero-mean normalised cross-correlation (ZNCC) of the grey images,
//! and, when the sources have depth maps, the geometric part compares the plane's depth seen from the
//! source with the source's depth at the warped pixel, `|z_plane - z_source| / z_plane`. Per pixel the score
//! of a plane is the mean over the best `top_k_sources` sources (robust to occlusion, as in COLMAP's
//! multi-view photometric term). The same volume can instead test per-pixel inverse depths around a
//! current estimate (`Slices::AroundInverseDepth`), each pixel of a ZNCC window warped at its own depth:
//! the refinement's finer search.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use sfm_core::image::{sample_bilinear, zncc};
use sfm_core::{DepthMap, PinholeCamera};

use crate::box_filter::box_mean;
use crate::frame::Frame;

/// Cost-volume options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SweepOptions {
    /// Depth planes, uniform in inverse depth over the frame's depth range (default 64, the paper's L).
    pub num_planes: usize,
    /// ZNCC window radius, pixels (default 3: a 7x7 window).
    pub window_radius: usize,
    /// Sources averaged per pixel, the best-scoring first (default 2).
    pub top_k_sources: usize,
    /// Weight of the geometric term against ZNCC (default 0.5; only with source depths).
    pub geometric_weight: f32,
    /// Relative depth difference at which the geometric term saturates (default 0.05).
    pub geometric_tau: f32,
}

impl Default for SweepOptions {
    fn default() -> Self {
        Self {
            num_planes: 64,
            window_radius: 3,
            top_k_sources: 2,
            geometric_weight: 0.5,
            geometric_tau: 0.05,
        }
    }
}

/// A search around each pixel's current inverse depth in steps finer than the plane sweep's: the
/// sub-plane precision a parabola through three planes 1.4-14 % of depth apart cannot give.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LocalSearchOptions {
    /// Half-width of the search, in plane steps of the frame's sweep (default 1).
    pub half_range_planes: f32,
    /// Hypotheses per pixel, uniform in inverse depth (default 9: quarter-plane steps).
    pub num_hypotheses: usize,
}

impl Default for LocalSearchOptions {
    fn default() -> Self {
        Self {
            half_range_planes: 1.0,
            num_hypotheses: 9,
        }
    }
}

impl LocalSearchOptions {
    /// Inverse-depth offsets for a sweep whose planes are `plane_step` apart.
    pub fn offsets(&self, plane_step: f32) -> Vec<f32> {
        let n = self.num_hypotheses.max(3);
        let half = self.half_range_planes * plane_step;
        (0..n)
            .map(|k| -half + 2.0 * half * k as f32 / (n - 1) as f32)
            .collect()
    }
}

/// Scores (higher is better, ZNCC scale: at most 1) of every plane at every pixel of a reference frame.
#[derive(Clone, Debug, PartialEq)]
pub struct CostVolume {
    /// Width of the reference.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Inverse depth of each slice, increasing: of each plane, or the offset added to the pixel's
    /// `base_inv_depth`.
    pub inv_depths: Vec<f32>,
    /// For a search around per-pixel inverse depths: those (0 where the pixel has none).
    pub base_inv_depth: Option<Vec<f32>>,
    /// `planes x height x width` scores; `f32::NEG_INFINITY` where no source sees the pixel.
    pub scores: Vec<f32>,
    /// With the geometric term: the photometric (ZNCC) part of `scores`, same layout and sources.
    pub photometric: Option<Vec<f32>>,
    /// Standard deviation of the reference's grey values in each pixel's window (texture measure).
    pub texture_std: Vec<f32>,
}

/// The inverse depths a cost volume tests, one slice each.
#[derive(Clone, Copy, Debug)]
pub enum Slices<'a> {
    /// Fronto-parallel planes at these inverse depths (the plane sweep).
    Planes(&'a [f32]),
    /// Per pixel, its inverse depth `base[i]` plus each of `offsets` (a local search; pixels with
    /// `base[i] <= 0` get no score).
    AroundInverseDepth {
        /// Inverse depth per reference pixel, row-major.
        base: &'a [f32],
        /// Offsets, increasing, one slice each.
        offsets: &'a [f32],
    },
}

impl Slices<'_> {
    fn values(&self) -> &[f32] {
        match self {
            Slices::Planes(p) => p,
            Slices::AroundInverseDepth { offsets, .. } => offsets,
        }
    }

    fn base(&self) -> Option<&[f32]> {
        match self {
            Slices::Planes(_) => None,
            Slices::AroundInverseDepth { base, .. } => Some(base),
        }
    }
}

/// `num` inverse depths uniform between `1/far` and `1/near`.
pub fn inverse_depth_planes(near: f32, far: f32, num: usize) -> Vec<f32> {
    let (a, b) = (1.0 / far.max(1e-6), 1.0 / near.max(1e-6));
    let n = num.max(2);
    (0..n)
        .map(|l| a + (b - a) * l as f32 / (n - 1) as f32)
        .collect()
}

fn k_inverse(c: &PinholeCamera) -> Matrix3<f64> {
    Matrix3::new(
        1.0 / c.fx,
        0.0,
        -c.cx / c.fx,
        0.0,
        1.0 / c.fy,
        -c.cy / c.fy,
        0.0,
        0.0,
        1.0,
    )
}

/// The source-from-reference transform of one source: `x_s ~ K_s R ray + rho K_s t` for a reference ray
/// (z = 1) on the plane of inverse depth `rho`.
struct SourceWarp {
    kr: Matrix3<f64>,
    kt: Vector3<f64>,
    r: Matrix3<f64>,
    t: Vector3<f64>,
}

impl SourceWarp {
    fn new(reference: &Frame, source: &Frame) -> Self {
        let rel = source.cam_from_world * reference.cam_from_world.inverse();
        let k = source.camera.k_matrix();
        let rm = rel.rotation_matrix();
        Self {
            kr: k * rm,
            kt: k * rel.translation,
            r: rm,
            t: rel.translation,
        }
    }
}

/// What every slice shares: the reference's rays and window statistics, the sources' warps.
struct SliceScorer<'a> {
    width: usize,
    height: usize,
    /// Rays of the reference pixels (z = 1).
    rays: Vec<Vector3<f64>>,
    /// The reference's grey values, their window means and variances.
    gray: &'a [f32],
    mean: Vec<f32>,
    variance: Vec<f32>,
    sources: &'a [&'a Frame],
    warps: Vec<SourceWarp>,
    source_depths: Option<&'a [&'a DepthMap]>,
    /// Per-pixel base inverse depth of a local search.
    base: Option<&'a [f32]>,
    /// How many of the best sources are averaged (1..=4).
    top_k: usize,
    options: &'a SweepOptions,
}

/// The per-slice buffers of one source, `width x height` each.
struct SliceBuffers {
    warped: Vec<f32>,
    valid: Vec<f32>,
    warped_sq: Vec<f32>,
    cross: Vec<f32>,
    geometric: Vec<f32>,
    scratch: Vec<f32>,
}

impl<'a> SliceScorer<'a> {
    fn new(
        reference: &'a Frame,
        sources: &'a [&'a Frame],
        source_depths: Option<&'a [&'a DepthMap]>,
        base: Option<&'a [f32]>,
        options: &'a SweepOptions,
    ) -> Self {
        let (w, h) = (
            reference.gray.width as usize,
            reference.gray.height as usize,
        );
        let n = w * h;
        let r = options.window_radius;
        let gray = &reference.gray.data;
        let mut scratch = vec![0.0f32; n];
        let mut mean = gray.clone();
        box_mean(&mut mean, w, h, r, &mut scratch);
        let mut mean_sq: Vec<f32> = gray.iter().map(|v| v * v).collect();
        box_mean(&mut mean_sq, w, h, r, &mut scratch);
        let variance = mean_sq
            .iter()
            .zip(&mean)
            .map(|(rr, m)| (rr - m * m).max(0.0))
            .collect();
        let kinv = k_inverse(&reference.camera);
        let rays = (0..n)
            .map(|i| kinv * Vector3::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5, 1.0))
            .collect();
        Self {
            width: w,
            height: h,
            rays,
            gray,
            mean,
            variance,
            sources,
            warps: sources
                .iter()
                .map(|s| SourceWarp::new(reference, s))
                .collect(),
            source_depths,
            base,
            top_k: options.top_k_sources.clamp(1, sources.len().max(1)).min(4),
            options,
        }
    }

    fn buffers(&self) -> SliceBuffers {
        let n = self.width * self.height;
        SliceBuffers {
            warped: vec![0.0; n],
            valid: vec![0.0; n],
            warped_sq: vec![0.0; n],
            cross: vec![0.0; n],
            geometric: vec![0.0; n],
            scratch: vec![0.0; n],
        }
    }

    /// One slice: per pixel the mean (combined score) over the best sources into `slice`, and with the
    /// geometric term their mean ZNCC into `photo_slice` (empty without it).
    fn score_slice(
        &self,
        bufs: &mut SliceBuffers,
        slice_rho: f32,
        slice: &mut [f32],
        photo_slice: &mut [f32],
    ) {
        let n = self.width * self.height;
        // Per pixel the best sources' (combined score, ZNCC), best first.
        let mut best: Vec<[(f32, f32); 4]> = vec![[(f32::NEG_INFINITY, 0.0); 4]; n];
        for si in 0..self.sources.len() {
            self.warp_source(si, slice_rho, bufs);
            self.window_means(bufs, self.depth_of(si).is_some());
            let b = &*bufs;
            for (i, best) in best.iter_mut().enumerate() {
                if b.valid[i] < 0.999 {
                    continue;
                }
                let var_w = (b.warped_sq[i] - b.warped[i] * b.warped[i]).max(0.0);
                let cov = b.cross[i] - self.mean[i] * b.warped[i];
                let z = zncc(cov, self.variance[i], var_w);
                let score = z - self.options.geometric_weight * b.geometric[i];
                insert_best(&mut best[..self.top_k], (score, z));
            }
        }
        for (i, out) in slice.iter_mut().enumerate() {
            let (mut sum, mut sum_zncc, mut count) = (0.0f32, 0.0f32, 0usize);
            for v in best[i][..self.top_k].iter().filter(|v| v.0.is_finite()) {
                sum += v.0;
                sum_zncc += v.1;
                count += 1;
            }
            if count > 0 {
                *out = sum / count as f32;
                if let Some(p) = photo_slice.get_mut(i) {
                    *p = sum_zncc / count as f32;
                }
            }
        }
    }

    fn depth_of(&self, source: usize) -> Option<&DepthMap> {
        self.source_depths.and_then(|d| d.get(source).copied())
    }

    /// Source `si`'s grey values at every reference pixel on the slice (`warped`, `valid`), the products
    /// the ZNCC needs, and with the source's depth the saturated geometric term.
    fn warp_source(&self, si: usize, slice_rho: f32, bufs: &mut SliceBuffers) {
        let SourceWarp { kr, kt, r: rm, t } = &self.warps[si];
        let src = self.sources[si];
        let size = (src.gray.width as usize, src.gray.height as usize);
        let depth_map = self.depth_of(si);
        for (i, ray) in self.rays.iter().enumerate() {
            let rho = match self.base {
                Some(b) if b[i] > 0.0 => b[i] + slice_rho,
                Some(_) => 0.0,
                None => slice_rho,
            };
            let p = kr * ray + kt * f64::from(rho);
            let (u, v) = ((p.x / p.z) as f32, (p.y / p.z) as f32);
            let s = if p.z > 1e-9 && rho > 0.0 {
                sample_bilinear(&src.gray.data, size, 1, 0, f64::from(u), f64::from(v))
            } else {
                None
            };
            bufs.warped[i] = s.unwrap_or(0.0);
            bufs.valid[i] = if s.is_some() { 1.0 } else { 0.0 };
            bufs.geometric[i] = 0.0;
            if let (Some(dm), Some(_)) = (depth_map, s) {
                // Depth of the plane point in the source frame, and the source's own depth there.
                let z_plane = ((rm * ray).z + t.z * f64::from(rho)) / f64::from(rho);
                let (xs, ys) = (u.floor() as i64, v.floor() as i64);
                let inside =
                    xs >= 0 && ys >= 0 && (xs as u32) < dm.width && (ys as u32) < dm.height;
                if let Some(zs) = inside.then(|| dm.get(xs as u32, ys as u32)).flatten() {
                    let rel = ((z_plane as f32 - zs).abs() / (z_plane as f32).max(1e-6))
                        / self.options.geometric_tau;
                    bufs.geometric[i] = rel.min(1.0);
                }
            }
        }
        for i in 0..self.rays.len() {
            bufs.warped_sq[i] = bufs.warped[i] * bufs.warped[i];
            bufs.cross[i] = bufs.warped[i] * self.gray[i];
        }
    }

    /// Every buffer replaced by its window mean (the geometric one only when it was filled).
    fn window_means(&self, bufs: &mut SliceBuffers, geometric: bool) {
        let (w, h, r) = (self.width, self.height, self.options.window_radius);
        let scratch = &mut bufs.scratch;
        box_mean(&mut bufs.warped, w, h, r, scratch);
        box_mean(&mut bufs.valid, w, h, r, scratch);
        box_mean(&mut bufs.warped_sq, w, h, r, scratch);
        box_mean(&mut bufs.cross, w, h, r, scratch);
        if geometric {
            box_mean(&mut bufs.geometric, w, h, r, scratch);
        }
    }
}

/// Inserts `entry` into `best` (sorted by score, best first) if it beats the last one.
fn insert_best(best: &mut [(f32, f32)], entry: (f32, f32)) {
    let mut j = best.len();
    if j == 0 || entry.0 <= best[j - 1].0 {
        return;
    }
    j -= 1;
    while j > 0 && entry.0 > best[j - 1].0 {
        best[j] = best[j - 1];
        j -= 1;
    }
    best[j] = entry;
}

/// Builds the cost volume of `reference` against `sources` over `slices`; `source_depths[i]`, when
/// given, is source i's current depth map (at its frame's size) and adds the geometric term.
pub fn depth_cost_volume(
    reference: &Frame,
    sources: &[&Frame],
    source_depths: Option<&[&DepthMap]>,
    slices: Slices<'_>,
    options: &SweepOptions,
) -> CostVolume {
    let inv_depths = slices.values();
    let base = slices.base();
    let scorer = SliceScorer::new(reference, sources, source_depths, base, options);
    let n = scorer.width * scorer.height;
    let geometric = source_depths.is_some();
    let mut scores = vec![f32::NEG_INFINITY; inv_depths.len() * n];
    let mut photometric = vec![f32::NEG_INFINITY; if geometric { scores.len() } else { 0 }];
    // Without the geometric term the photometric slices are empty chunks.
    let photo_chunks: Vec<&mut [f32]> = if geometric {
        photometric.chunks_mut(n).collect()
    } else {
        (0..inv_depths.len())
            .map(|_| <&mut [f32]>::default())
            .collect()
    };
    scores
        .par_chunks_mut(n)
        .zip(photo_chunks.into_par_iter())
        .zip(inv_depths.par_iter())
        .for_each_init(
            || scorer.buffers(),
            |bufs, ((slice, photo_slice), &slice_rho)| {
                scorer.score_slice(bufs, slice_rho, slice, photo_slice);
            },
        );
    CostVolume {
        width: scorer.width as u32,
        height: scorer.height as u32,
        inv_depths: inv_depths.to_vec(),
        scores,
        photometric: geometric.then_some(photometric),
        base_inv_depth: base.map(<[f32]>::to_vec),
        texture_std: scorer.variance.iter().map(|v| v.sqrt()).collect(),
    }
}

/// How a depth is read from the volume.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReadoutOptions {
    /// Pixels whose photometric (ZNCC) score at the best plane is below this are invalid (default 0.5).
    pub min_score: f32,
    /// Pixels whose window has less grey-level standard deviation are invalid (default 0.01).
    pub min_texture_std: f32,
    /// Soft-argmax temperature on the scores within +-`soft_window` planes of the best one; `None` takes
    /// the best plane with a parabolic sub-plane fit (default `None`).
    pub soft_temperature: Option<f32>,
    /// Half-width of the soft-argmax window, planes (default 3).
    pub soft_window: usize,
}

impl Default for ReadoutOptions {
    fn default() -> Self {
        Self {
            min_score: 0.5,
            min_texture_std: 0.01,
            soft_temperature: None,
            soft_window: 3,
        }
    }
}

/// Depth (0 = invalid) and the best score per pixel.
pub fn depth_from_volume(volume: &CostVolume, options: &ReadoutOptions) -> (DepthMap, Vec<f32>) {
    let n = (volume.width * volume.height) as usize;
    let l = volume.inv_depths.len();
    let mut depth = vec![0.0f32; n];
    let mut confidence = vec![0.0f32; n];
    depth
        .par_iter_mut()
        .zip(confidence.par_iter_mut())
        .enumerate()
        .for_each(|(i, (d, c))| {
            let s = |k: usize| volume.scores[k * n + i];
            let (mut best, mut bs) = (0, f32::NEG_INFINITY);
            for k in 0..l {
                if s(k) > bs {
                    bs = s(k);
                    best = k;
                }
            }
            *c = bs.max(-1.0);
            // The geometric term picks the depth; validity is photometric, so a source's wrong depth
            // cannot delete a pixel (the consistency check removes what the sources disagree with).
            let photo = volume.photometric.as_ref().map_or(bs, |p| p[best * n + i]);
            if photo < options.min_score || volume.texture_std[i] < options.min_texture_std {
                return;
            }
            let b = volume.base_inv_depth.as_ref().map_or(0.0, |b| b[i]);
            let rho = b + match options.soft_temperature {
                Some(t) => {
                    let lo = best.saturating_sub(options.soft_window);
                    let hi = (best + options.soft_window).min(l - 1);
                    let (mut num, mut den) = (0.0f32, 0.0f32);
                    for k in lo..=hi {
                        if s(k).is_finite() {
                            let p = ((s(k) - bs) / t).exp();
                            num += p * volume.inv_depths[k];
                            den += p;
                        }
                    }
                    num / den
                }
                None => {
                    let step = if l > 1 {
                        volume.inv_depths[1] - volume.inv_depths[0]
                    } else {
                        0.0
                    };
                    let mut rho = volume.inv_depths[best];
                    if best > 0
                        && best + 1 < l
                        && s(best - 1).is_finite()
                        && s(best + 1).is_finite()
                    {
                        let (a, b, cc) = (s(best - 1), bs, s(best + 1));
                        let den = a - 2.0 * b + cc;
                        if den < -1e-9 {
                            rho += step * (0.5 * (a - cc) / den).clamp(-0.5, 0.5);
                        }
                    }
                    rho
                }
            };
            if rho > 0.0 {
                *d = 1.0 / rho;
            }
        });
    (
        DepthMap {
            width: volume.width,
            height: volume.height,
            depth,
        },
        confidence,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::frames_from_reconstruction;
    use crate::refine::tests::{images_by_view, scene_with_points};
    use sfm_core::synthetic::SceneKind;

    #[test]
    fn a_search_around_a_constant_inverse_depth_equals_the_plane_sweep_there() {
        let (rec, rendered) = scene_with_points(SceneKind::Room, 3, 40);
        let images = images_by_view(&rendered);
        let frames = frames_from_reconstruction(&rec, &images, 160).unwrap();
        let sources = [&frames[1], &frames[2]];
        let offsets = [-0.02f32, 0.0, 0.03];
        let planes: Vec<f32> = offsets.iter().map(|o| 0.4 + o).collect();
        let n = (frames[0].gray.width * frames[0].gray.height) as usize;
        let base = vec![0.4f32; n];
        let o = SweepOptions::default();
        let a = depth_cost_volume(&frames[0], &sources, None, Slices::Planes(&planes), &o);
        let b = depth_cost_volume(
            &frames[0],
            &sources,
            None,
            Slices::AroundInverseDepth {
                base: &base,
                offsets: &offsets,
            },
            &o,
        );
        let finite = a.scores.iter().filter(|s| s.is_finite()).count();
        assert!(finite > a.scores.len() / 4, "{finite} scored");
        let worst = a
            .scores
            .iter()
            .zip(&b.scores)
            .map(|(x, y)| {
                if x.is_finite() {
                    (x - y).abs()
                } else {
                    f32::from(y.is_finite())
                }
            })
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "largest difference {worst}");
        let (da, _) = depth_from_volume(&a, &ReadoutOptions::default());
        let (db, _) = depth_from_volume(&b, &ReadoutOptions::default());
        let worst = da
            .depth
            .iter()
            .zip(&db.depth)
            .map(|(x, y)| (x - y).abs() / x.max(1e-6))
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "largest relative depth difference {worst}");
    }

    #[test]
    fn local_offsets_span_the_asked_plane_steps() {
        let o = LocalSearchOptions::default().offsets(0.02);
        assert_eq!(o.len(), 9);
        assert!((o[0] + 0.02).abs() < 1e-7 && (o[8] - 0.02).abs() < 1e-7 && o[4].abs() < 1e-7);
    }
}
