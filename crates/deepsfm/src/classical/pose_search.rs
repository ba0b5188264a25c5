//! The pose cost volume with fixed features, for the classical aggregator (after DeepSFM's P-CV, Wei et al.,
//! ECCV 2020, §3.3): hypotheses of the reference's pose around its current estimate — rotations within
//! +-`rotation_range_deg` about each axis, translations within +-`translation_range` of the baseline to the
//! nearest source along each axis — each scored by warping the sources into the reference with the
//! reference's current depth: photometric cost `1 - ZNCC` of small patches at sampled pixels plus the
//! geometric term `|z_source(X) - D_source(x)| / z` as in the D-CV. Instead of the paper's full 6-D grid
//! (P hypotheses scored by a network), the classical search scores one axis at a time (a 1-D slice of the
//! volume), takes the soft-argmin over the slice, and repeats with shrinking ranges; the result is kept only if
//! it lowers the total cost. With a [`DepthProfile`] each patch is scored at the best of a few scales of its
//! depth (a profile likelihood over depth), so a depth swept at the wrong pose does not pin the pose there.
//! With `both_directions` the sources' patches, at their own depths, are warped into the reference as well
//! (a symmetric cost, as in forward-backward image alignment). With `orbit_axes` the search also slides
//! along rotations about the scene point at the median depth ahead, where a rotation and a sideways
//! translation explain the same image motion and a one-axis search would crawl.

use nalgebra::{Matrix3, Vector3, Vector6};
use sfm_core::image::{sample_bilinear, zncc};
use sfm_core::{DepthMap, Rigid3};

use crate::frame::Frame;

/// Pose-search options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseSearchOptions {
    /// Half-range of the rotation hypotheses per axis, degrees (default 1).
    pub rotation_range_deg: f64,
    /// Half-range of the translation hypotheses per axis, as a fraction of the baseline (default 0.1).
    pub translation_range: f64,
    /// Hypotheses per axis and round (odd; default 7).
    pub hypotheses: usize,
    /// Rounds; each shrinks the ranges by 1/3 (default 3).
    pub rounds: usize,
    /// Patch centres sampled from pixels with a valid depth (default 1500).
    pub samples: usize,
    /// Patch radius (default 2: 5x5).
    pub patch_radius: usize,
    /// Soft-argmin temperature on the cost (default 0.005).
    pub temperature: f64,
    /// Weight of the geometric term (default 0.5).
    pub geometric_weight: f64,
    /// Relative depth difference at which the geometric term saturates (default 0.05).
    pub geometric_tau: f64,
    /// Depths each hypothesis is scored at (default: the current depth and +-2 %, 3 scales).
    pub depth_profile: DepthProfile,
    /// Also score patches of each source at its own depth, projected into the reference (default true;
    /// each source gets `samples / sources` patch centres). The reference's depth was swept at the pose
    /// being corrected and favours it; the sources' depths were not.
    pub both_directions: bool,
    /// Also search rotations about x and y around the point at the reference's median depth on its optical
    /// axis (the rotation with the translation that holds that point): the direction along which a
    /// rotation and a sideways translation shift the image alike, which one axis at a time crawls along
    /// (default true; false: the six axes alone, as before 2026-12-21).
    pub orbit_axes: bool,
}

/// Scales of a patch's depths at which a pose hypothesis is scored; the lowest cost counts (a profile over
/// depth). At the current depth only, the depth that was swept at the current pose favours that pose; scored
/// at its best depth, a hypothesis is judged by what depth cannot explain, the offset across the epipolar
/// lines.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthProfile {
    /// Scales per patch (odd; 1 = the current depth only).
    pub steps: usize,
    /// Largest log-scale: the scales are e^o for o evenly spaced in +-`log_range`.
    pub log_range: f64,
}

impl DepthProfile {
    /// The current depth only.
    pub const CURRENT: Self = Self {
        steps: 1,
        log_range: 0.0,
    };

    fn scales(&self) -> Vec<f64> {
        let m = self.steps.max(1) | 1;
        if m == 1 {
            return vec![1.0];
        }
        (0..m)
            .map(|k| (self.log_range * (2.0 * k as f64 / (m - 1) as f64 - 1.0)).exp())
            .collect()
    }
}

impl Default for PoseSearchOptions {
    fn default() -> Self {
        Self {
            rotation_range_deg: 1.0,
            translation_range: 0.1,
            hypotheses: 7,
            rounds: 3,
            samples: 1500,
            patch_radius: 2,
            temperature: 0.005,
            geometric_weight: 0.5,
            geometric_tau: 0.05,
            depth_profile: DepthProfile {
                steps: 3,
                log_range: 0.02,
            },
            both_directions: true,
            orbit_axes: true,
        }
    }
}

/// Patch centres of a frame: pixels with a valid depth whose neighbourhood is textured.
struct Samples {
    centers: Vec<(usize, usize)>,
}

/// The reference's patch centres and, with [`PoseSearchOptions::both_directions`], each source's.
struct SampleSet {
    reference: Samples,
    sources: Vec<Samples>,
}

impl SampleSet {
    fn pick(
        reference: &Frame,
        depth: &DepthMap,
        sources: &[(&Frame, &DepthMap)],
        options: &PoseSearchOptions,
    ) -> Self {
        let per_source = options.samples / sources.len().max(1);
        Self {
            reference: pick_samples(reference, depth, options.samples, options.patch_radius),
            sources: if options.both_directions {
                sources
                    .iter()
                    .map(|(f, d)| pick_samples(f, d, per_source, options.patch_radius))
                    .collect()
            } else {
                Vec::new()
            },
        }
    }
}

fn pick_samples(frame: &Frame, depth: &DepthMap, samples: usize, r: usize) -> Samples {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let mut candidates = Vec::new();
    for y in r..h.saturating_sub(r) {
        for x in r..w.saturating_sub(r) {
            if depth.depth[y * w + x] > 0.0 {
                candidates.push((x, y));
            }
        }
    }
    let step = (candidates.len() / samples.max(1)).max(1);
    let g = &frame.gray.data;
    let centers = candidates
        .into_iter()
        .step_by(step)
        .filter(|&(x, y)| {
            let (mut s, mut s2, mut n) = (0.0f32, 0.0f32, 0.0f32);
            for yy in y - r..=y + r {
                for xx in x - r..=x + r {
                    let v = g[yy * w + xx];
                    s += v;
                    s2 += v * v;
                    n += 1.0;
                }
            }
            (s2 / n - (s / n).powi(2)).max(0.0).sqrt() > 0.01
        })
        .collect();
    Samples { centers }
}

/// Photometric cost `1 - ZNCC` (2 when too few pixels project) and saturated geometric term (`None` when the
/// centre has no source depth) of the patch at `(x, y)`, its depths scaled by `scale`, in one source
/// (`source_from_ref` as rotation matrix and translation).
fn patch_cost(
    (reference, depth): (&Frame, &DepthMap),
    (rm, t): &(Matrix3<f64>, Vector3<f64>),
    (src, src_depth): (&Frame, &DepthMap),
    (x, y): (usize, usize),
    scale: f64,
    options: &PoseSearchOptions,
) -> (f64, Option<f64>) {
    let c = reference.camera;
    let w = depth.width as usize;
    let r = options.patch_radius as i64;
    let cs = src.camera;
    let (sw, sh) = (src.gray.width as usize, src.gray.height as usize);
    let mut a = Vec::with_capacity(25);
    let mut b = Vec::with_capacity(25);
    let mut geo = None;
    for dy in -r..=r {
        for dx in -r..=r {
            let (xx, yy) = ((x as i64 + dx) as usize, (y as i64 + dy) as usize);
            let d = f64::from(depth.depth[yy * w + xx]) * scale;
            if d <= 0.0 {
                continue;
            }
            let p = Vector3::new(
                (xx as f64 + 0.5 - c.cx) / c.fx * d,
                (yy as f64 + 0.5 - c.cy) / c.fy * d,
                d,
            );
            let q = rm * p + t;
            if q.z <= 1e-9 {
                continue;
            }
            let (u, v) = (cs.fx * q.x / q.z + cs.cx, cs.fy * q.y / q.z + cs.cy);
            let Some(val) = sample_bilinear(&src.gray.data, (sw, sh), 1, 0, u, v) else {
                continue;
            };
            a.push(reference.gray.data[yy * w + xx]);
            b.push(val);
            if dx == 0 && dy == 0 {
                let (ui, vi) = (u as u32, v as u32);
                if ui < src_depth.width && vi < src_depth.height {
                    if let Some(zs) = src_depth.get(ui, vi) {
                        let rel_err = (q.z - f64::from(zs)).abs() / q.z / options.geometric_tau;
                        geo = Some(rel_err.min(1.0));
                    }
                }
            }
        }
    }
    let photometric = if a.len() >= 9 {
        let n = a.len() as f32;
        let (ma, mb) = (a.iter().sum::<f32>() / n, b.iter().sum::<f32>() / n);
        let (mut sab, mut saa, mut sbb) = (0.0f32, 0.0f32, 0.0f32);
        for (p, q) in a.iter().zip(&b) {
            sab += (p - ma) * (q - mb);
            saa += (p - ma) * (p - ma);
            sbb += (q - mb) * (q - mb);
        }
        1.0 - f64::from(zncc(sab, saa, sbb))
    } else {
        2.0
    };
    (photometric, geo)
}

/// Mean cost of the reference posed at `cam_from_world` against the sources: per reference patch, the
/// lowest over the depth profile's scales of its cost summed over the sources; per source patch (both
/// directions), the lowest of its cost in the reference.
fn cost(
    reference: &Frame,
    depth: &DepthMap,
    cam_from_world: &Rigid3,
    sources: &[(&Frame, &DepthMap)],
    samples: &SampleSet,
    options: &PoseSearchOptions,
) -> f64 {
    if sources.is_empty() || samples.reference.centers.is_empty() {
        return f64::INFINITY;
    }
    let world_from_ref = cam_from_world.inverse();
    let rels: Vec<(Matrix3<f64>, Vector3<f64>)> = sources
        .iter()
        .map(|(src, _)| {
            let rel = src.cam_from_world * world_from_ref;
            (rel.rotation_matrix(), rel.translation)
        })
        .collect();
    let scales = options.depth_profile.scales();
    let mut total = 0.0;
    for &center in &samples.reference.centers {
        let mut best = f64::INFINITY;
        for &scale in &scales {
            let mut sum = 0.0;
            for ((src, src_depth), rel) in sources.iter().zip(&rels) {
                let (photometric, geo) = patch_cost(
                    (reference, depth),
                    rel,
                    (src, src_depth),
                    center,
                    scale,
                    options,
                );
                sum += photometric + options.geometric_weight * geo.unwrap_or(1.0);
            }
            best = best.min(sum);
        }
        total += best;
    }
    let mut n = samples.reference.centers.len() * sources.len();
    for (((src, src_depth), (rm, t)), ss) in sources.iter().zip(&rels).zip(&samples.sources) {
        let ref_from_src = (rm.transpose(), -(rm.transpose() * t));
        for &center in &ss.centers {
            let mut best = f64::INFINITY;
            for &scale in &scales {
                let (photometric, geo) = patch_cost(
                    (src, src_depth),
                    &ref_from_src,
                    (reference, depth),
                    center,
                    scale,
                    options,
                );
                best = best.min(photometric + options.geometric_weight * geo.unwrap_or(1.0));
            }
            total += best;
        }
        n += ss.centers.len();
    }
    total / n as f64
}

/// What the pose search did for one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseUpdate {
    /// The refined pose (the input pose when the search did not lower the cost).
    pub cam_from_world: Rigid3,
    /// Cost before.
    pub cost_before: f64,
    /// Cost after.
    pub cost_after: f64,
}

/// Searches the reference's pose over its pose cost volume against `sources` (with their depths).
pub fn search_pose(
    reference: &Frame,
    depth: &DepthMap,
    sources: &[(&Frame, &DepthMap)],
    options: &PoseSearchOptions,
) -> PoseUpdate {
    let start = reference.cam_from_world;
    let samples = SampleSet::pick(reference, depth, sources, options);
    let c0 = cost(reference, depth, &start, sources, &samples, options);
    let unchanged = PoseUpdate {
        cam_from_world: start,
        cost_before: c0,
        cost_after: c0,
    };
    if sources.is_empty() || samples.reference.centers.len() < 50 || !c0.is_finite() {
        return unchanged;
    }
    let baseline = sources
        .iter()
        .map(|(s, _)| (s.cam_from_world.camera_center() - start.camera_center()).norm())
        .fold(f64::INFINITY, f64::min);
    let mut pose = start;
    let mut rot = options.rotation_range_deg.to_radians();
    let mut trans = options.translation_range * baseline;
    let m = options.hypotheses.max(3) | 1;
    let mut depths: Vec<f64> = samples
        .reference
        .centers
        .iter()
        .map(|&(x, y)| f64::from(depth.depth[y * depth.width as usize + x]))
        .collect();
    depths.sort_by(f64::total_cmp);
    let z = depths.get(depths.len() / 2).copied().unwrap_or(0.0);
    let axes = if options.orbit_axes { 8 } else { 6 };
    for _ in 0..options.rounds {
        for axis in 0..axes {
            let range = if (3..6).contains(&axis) { trans } else { rot };
            let steps: Vec<f64> = (0..m)
                .map(|k| range * (2.0 * k as f64 / (m - 1) as f64 - 1.0))
                .collect();
            let hyp = |s: f64| {
                let mut d = Vector6::zeros();
                match axis {
                    // About the point (0, 0, z): R p + t = p for small rotations.
                    6 => (d[0], d[4]) = (s, s * z),
                    7 => (d[1], d[3]) = (s, -s * z),
                    _ => d[axis] = s,
                }
                // Perturbation in the reference camera's frame: rotation about its axes, translation along them.
                let delta = Rigid3::new(
                    nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2])),
                    Vector3::new(d[3], d[4], d[5]),
                );
                delta * pose
            };
            let costs: Vec<f64> = steps
                .iter()
                .map(|&s| cost(reference, depth, &hyp(s), sources, &samples, options))
                .collect();
            let best = costs.iter().copied().fold(f64::INFINITY, f64::min);
            if !best.is_finite() {
                continue;
            }
            let weights: Vec<f64> = costs
                .iter()
                .map(|c| (-(c - best) / options.temperature).exp())
                .collect();
            let wsum: f64 = weights.iter().sum();
            let s = steps.iter().zip(&weights).map(|(s, w)| s * w).sum::<f64>() / wsum;
            pose = hyp(s);
        }
        rot /= 3.0;
        trans /= 3.0;
    }
    let c1 = cost(reference, depth, &pose, sources, &samples, options);
    if c1 < c0 {
        PoseUpdate {
            cam_from_world: pose,
            cost_before: c0,
            cost_after: c1,
        }
    } else {
        unchanged
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::frames_from_reconstruction;
    use crate::refine::tests::{images_by_view, scene_with_points};
    use sfm_core::synthetic::SceneKind;

    /// A small rendered room's frames and true depths (at the working resolution: the renders are
    /// 320x240 already).
    fn room() -> (Vec<Frame>, Vec<DepthMap>) {
        let (rec, rendered) = scene_with_points(SceneKind::Room, 4, 40);
        let images = images_by_view(&rendered);
        let frames = frames_from_reconstruction(&rec, &images, 320).unwrap();
        (frames, rendered.iter().map(|r| r.depth.clone()).collect())
    }

    /// `truth` turned by 0.54 degrees and moved by 3 cm.
    fn perturbed_by_half_a_degree(truth: &Rigid3) -> Rigid3 {
        Rigid3::new(
            nalgebra::UnitQuaternion::from_euler_angles(0.004, -0.008, 0.003),
            Vector3::new(0.02, -0.01, 0.02),
        ) * *truth
    }

    #[test]
    fn the_true_pose_has_the_lowest_cost_and_a_perturbed_pose_moves_back() {
        let (frames, depths) = room();
        let options = PoseSearchOptions::default();
        let sources = [(&frames[0], &depths[0]), (&frames[2], &depths[2])];
        let truth = frames[1].cam_from_world;
        let samples = SampleSet::pick(&frames[1], &depths[1], &sources, &options);
        let at = |pose: &Rigid3| cost(&frames[1], &depths[1], pose, &sources, &samples, &options);
        let c_true = at(&truth);
        for axis in 0..3 {
            let mut w = Vector3::zeros();
            w[axis] = 0.4f64.to_radians();
            let off = Rigid3::new(
                nalgebra::UnitQuaternion::from_scaled_axis(w),
                Vector3::zeros(),
            ) * truth;
            assert!(
                at(&off) > c_true + 0.01,
                "axis {axis}: {} vs {c_true}",
                at(&off)
            );
        }
        // A 0.54 degree, 3 cm perturbation is partly undone in one call (measured 0.54 -> 0.33 degrees, the
        // same one way; 0.34 without the depth profile: the axis-wise search crawls along the
        // rotation/translation valley, so the loop calls it every iteration).
        let mut perturbed = frames[1].clone();
        perturbed.cam_from_world = perturbed_by_half_a_degree(&truth);
        let before = perturbed.cam_from_world.rotation_angle_deg_to(&truth);
        let u = search_pose(&perturbed, &depths[1], &sources, &options);
        let after = u.cam_from_world.rotation_angle_deg_to(&truth);
        assert!(u.cost_after < u.cost_before);
        assert!(
            after < 0.7 * before,
            "rotation error {before} -> {after} deg"
        );
    }

    #[test]
    fn a_depth_profile_scores_the_true_pose_at_a_scaled_depth_as_at_the_true_one() {
        let (frames, depths) = room();
        let mut scaled = depths[1].clone();
        for d in &mut scaled.depth {
            *d *= 0.98;
        }
        let sources = [(&frames[0], &depths[0]), (&frames[2], &depths[2])];
        let truth = frames[1].cam_from_world;
        let current = PoseSearchOptions {
            depth_profile: DepthProfile::CURRENT,
            both_directions: false,
            ..PoseSearchOptions::default()
        };
        let profiled = PoseSearchOptions {
            depth_profile: DepthProfile {
                steps: 5,
                log_range: 0.04,
            },
            ..current
        };
        let samples = SampleSet::pick(&frames[1], &depths[1], &sources, &current);
        let at = |depth: &DepthMap, pose: &Rigid3, o: &PoseSearchOptions| {
            cost(&frames[1], depth, pose, &sources, &samples, o)
        };
        let exact = at(&depths[1], &truth, &current);
        let off = at(&scaled, &truth, &current);
        let profile = at(&scaled, &truth, &profiled);
        // A 2 % depth error costs the true pose much at its depth, and nothing at the profile's best scale
        // (e^0.02, 1/0.98 to 1e-4).
        // Measured: 0.660 at the true depth, 1.167 at the scaled one, 0.643 with the profile.
        assert!(off > exact + 0.3, "{off} vs {exact}");
        assert!((profile - exact).abs() < 0.04, "{profile} vs {exact}");
        // The profile keeps the rotation signal: 0.4 degrees off about any axis costs more than the truth.
        for axis in 0..3 {
            let mut w = Vector3::zeros();
            w[axis] = 0.4f64.to_radians();
            let rotated = Rigid3::new(
                nalgebra::UnitQuaternion::from_scaled_axis(w),
                Vector3::zeros(),
            ) * truth;
            let c = at(&scaled, &rotated, &profiled);
            // Measured 1.140 / 0.871 / 0.776 against 0.643.
            assert!(c > profile + 0.08, "axis {axis}: {c} vs {profile}");
        }
    }

    #[test]
    fn both_directions_pin_the_pose_when_the_reference_depth_is_off() {
        let (frames, depths) = room();
        // The reference's depth 8 % short, beyond the depth profile's reach: warping the sources with it
        // no longer marks the true pose; the sources' own (true) depths still do.
        let mut short = depths[1].clone();
        for d in &mut short.depth {
            *d *= 0.92;
        }
        let sources = [(&frames[0], &depths[0]), (&frames[2], &depths[2])];
        let truth = frames[1].cam_from_world;
        let mut perturbed = frames[1].clone();
        perturbed.cam_from_world = perturbed_by_half_a_degree(&truth);
        let before = perturbed.cam_from_world.rotation_angle_deg_to(&truth);
        let error = |both_directions: bool| {
            let o = PoseSearchOptions {
                both_directions,
                ..PoseSearchOptions::default()
            };
            search_pose(&perturbed, &short, &sources, &o)
                .cam_from_world
                .rotation_angle_deg_to(&truth)
        };
        // Measured: 0.54 -> 0.50 degrees one way, 0.16 both ways.
        let (one_way, both) = (error(false), error(true));
        assert!(
            both < 0.7 * before && both < 0.8 * one_way,
            "{before} -> one way {one_way}, both {both}"
        );
    }

    #[test]
    fn orbit_axes_follow_the_valley_where_a_rotation_and_a_translation_look_alike() {
        let (frames, depths) = room();
        let sources = [(&frames[0], &depths[0]), (&frames[2], &depths[2])];
        let truth = frames[1].cam_from_world;
        // Turned 0.8 degrees about the camera's x and y axes around the point 3 m ahead: the image centre
        // stays put and the error is a slide along the valley.
        let (w, z) = (0.8f64.to_radians() / 2f64.sqrt(), 3.0);
        let mut perturbed = frames[1].clone();
        perturbed.cam_from_world = Rigid3::new(
            nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(w, w, 0.0)),
            Vector3::new(-w * z, w * z, 0.0),
        ) * truth;
        let before = perturbed.cam_from_world.rotation_angle_deg_to(&truth);
        let error = |orbit_axes: bool| {
            let o = PoseSearchOptions {
                orbit_axes,
                ..PoseSearchOptions::default()
            };
            search_pose(&perturbed, &depths[1], &sources, &o)
                .cam_from_world
                .rotation_angle_deg_to(&truth)
        };
        // Measured: 0.80 -> 0.61 degrees with the six axes, 0.044 with the orbit axes.
        let (axes, orbit) = (error(false), error(true));
        assert!(
            orbit < 0.25 * axes && orbit < 0.2 * before,
            "{before} -> six axes {axes}, orbit {orbit}"
        );
    }
}
