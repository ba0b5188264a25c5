//! The refinement loop over all frames (DeepSFM, Wei et al., ECCV 2020, §3.4 "iterative refinement"): an
//! initial depth per frame from a conventional plane sweep over its depth range (the paper's suggestion
//! when no DeMoN is at hand), then K iterations that update every frame's depth from its depth cost volume
//! — whose geometric part uses the sources' depths of the previous iteration — feeding each iteration's
//! output to the next. Each iteration is scored by one aggregator: the classical one ([`crate::classical`]:
//! the planes swept again with the geometric term, a finer search around every pixel's new depth, the
//! consistency filter, the optional pose search) or the learned networks ([`crate::learned`]).

use std::collections::BTreeMap;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sfm_core::{DepthMap, ImageF32, Mask, Reconstruction, ViewId};

use crate::classical::consistency::{consistent_depths, ConsistencyOptions};
use crate::classical::depth_volume::{LocalSearchOptions, ReadoutOptions, SweepOptions};
use crate::classical::pose_search::PoseSearchOptions;
use crate::classical::pose_step::update_poses;
use crate::classical::sweep::sweep_all;
use crate::error::Result;
use crate::frame::{frames_from_reconstruction, mask_at, select_sources, Frame};
use crate::learned::{self, bounded, confident, learned_pose_step};
use crate::nn::Networks;
use crate::pose_graph::PoseAveragingOptions;

/// Refinement options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineOptions {
    /// Largest side of the working resolution, pixels (default 320: 320x240 for 4:3 photos).
    pub max_size: u32,
    /// Source frames per reference (default 2, as the paper trains with).
    pub num_sources: usize,
    /// Refinement iterations after the initial sweep (default 2; 0 keeps the initial depth).
    pub iterations: usize,
    /// Cost-volume settings of the initial sweep and of the iterations.
    pub sweep: SweepOptions,
    /// Readout of the initial sweep (winner-take-all with sub-plane fit).
    pub initial_readout: ReadoutOptions,
    /// Readout of the iterations (default as the initial sweep's).
    pub refine_readout: ReadoutOptions,
    /// After each iteration's sweep, a finer search around every pixel's new depth (same cost, same
    /// readout; `None` skips it).
    pub local_search: Option<LocalSearchOptions>,
    /// Multi-view consistency check applied to every frame's depth after each sweep (`None` keeps every
    /// pixel).
    pub consistency: Option<ConsistencyOptions>,
    /// Keep every iteration's depth maps in [`RefineOutput::history`] (default false; for benchmarks).
    pub keep_history: bool,
    /// Classical pose update of every frame after its depth update in each iteration (the P-CV step with
    /// fixed features; with [`Aggregator::Learned`] only when its pose subnet is not used); `None` keeps
    /// the input poses (default).
    pub pose: Option<PoseSearchOptions>,
    /// With a pose update (classical or learned): search every frame's pose against each of its sources
    /// alone, as a measurement of the pair's relative pose, and replace the poses by the ones that agree
    /// best with all pairs (`pose_graph`); `None` corrects each frame against all its sources at once
    /// (default). From poses a degree off it helps walks along a scene (room, facade) and not an orbit
    /// around an object (README, "Pose averaging"), and it searches twice per frame with two sources.
    pub pose_averaging: Option<PoseAveragingOptions>,
    /// With [`Aggregator::Learned`]: pixels with a lower confidence (the probability mass the depth net
    /// puts within [`Self::learned_confidence_window`] hypotheses of its most likely one) are left out of
    /// each iteration's depth maps and of the pose update; the next iteration still starts from every
    /// pixel (default 0.8; 0 keeps every pixel).
    pub min_learned_confidence: f32,
    /// Half-width, in hypotheses, of the window whose probability mass is the learned confidence
    /// (default 2, about ±1.7 % of depth with the shipped weights' 24 hypotheses over ±10 %; 0: the most
    /// likely hypothesis's probability alone).
    pub learned_confidence_window: usize,
    /// With [`Aggregator::Learned`] and the poses held (no pose update in the loop): from the second
    /// iteration on, every pixel's depth stays within ±this, in log depth, of the first iteration's output
    /// (default 0.1, the shipped weights' hypothesis half-range, so it mostly binds from the third
    /// iteration on; `f32::INFINITY` leaves the depth free). With poses that are off and held, re-centring the
    /// hypotheses on the net's own output lets the depth creep away from the truth with no photometric
    /// sign of it; the bound stops most of that creep at little cost where the poses are right. When the
    /// loop updates the poses the depth has to follow them, so it is not bounded (`README.md`, "Bounding
    /// the later iterations").
    pub learned_max_log_change: f32,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            max_size: 320,
            num_sources: 2,
            iterations: 2,
            sweep: SweepOptions::default(),
            initial_readout: ReadoutOptions::default(),
            refine_readout: ReadoutOptions::default(),
            local_search: Some(LocalSearchOptions::default()),
            consistency: Some(ConsistencyOptions::default()),
            keep_history: false,
            pose: None,
            pose_averaging: None,
            min_learned_confidence: 0.8,
            learned_confidence_window: 2,
            learned_max_log_change: 0.1,
        }
    }
}

/// What one iteration changed.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    /// 0 = the initial sweep.
    pub iteration: usize,
    /// Mean over frames of the fraction of pixels with a valid depth.
    pub valid_fraction: f64,
    /// Median over frames of the median relative depth change from the previous iteration.
    pub median_relative_change: f64,
    /// Mean best score (ZNCC scale) over valid pixels.
    pub mean_score: f64,
    /// Median over frames of the rotation change of the pose update, degrees (0 without pose updates).
    pub median_rotation_change_deg: f64,
    /// Mean relative decrease of the pose cost over frames.
    pub mean_pose_cost_decrease: f64,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// The refined frames: working-resolution frames (pinhole cameras, images), depth per frame, and the
/// per-iteration report.
#[derive(Clone, Debug)]
pub struct RefineOutput {
    /// Frames, in view-id order.
    pub frames: Vec<Frame>,
    /// Depth of each frame, same order.
    pub depths: Vec<DepthMap>,
    /// The reconstruction with the refined poses.
    pub reconstruction: Reconstruction,
    /// One entry per iteration, the initial sweep first.
    pub iterations: Vec<IterationReport>,
    /// With `keep_history`: the depth maps after the initial sweep and after each iteration.
    pub history: Vec<Vec<DepthMap>>,
}

/// Refines every registered view of `reconstruction` that has an image in `images` (RGB, any resolution).
///
/// # Errors
/// [`crate::Error::Invalid`] when a view's camera is missing or
/// [`RefineOptions::learned_max_log_change`] is negative or NaN.
pub fn refine(
    reconstruction: &Reconstruction,
    images: &BTreeMap<ViewId, ImageF32>,
    options: &RefineOptions,
) -> Result<RefineOutput> {
    refine_with(
        reconstruction,
        images,
        &BTreeMap::new(),
        options,
        &Aggregator::Classical,
        &|| {},
    )
}

/// What scores the cost volumes of the iterations (the initial depth is always the classical sweep).
pub enum Aggregator<'a> {
    /// Fixed ZNCC features plus the geometric term, soft-argmin over planes; the pose step is the
    /// classical P-CV search when [`RefineOptions::pose`] is set.
    Classical,
    /// The learned networks: the depth subnet for every frame's depth, and with `pose` the pose subnet
    /// for every frame's pose (without it, the classical pose search when [`RefineOptions::pose`] is
    /// set).
    Learned {
        /// The networks.
        nets: &'a Networks,
        /// Whether the pose subnet updates the poses.
        pose: bool,
    },
}

/// [`refine`] with the given aggregator and `masks` (by view, each its photo's; views without one keep
/// every pixel), calling `tick` once per frame and sweep (frames x (iterations + 1) times in all). A
/// masked pixel loses its depth after every sweep, so it never feeds the next iteration's geometric term,
/// the pose search or the output.
///
/// # Errors
/// As [`refine`]; [`crate::Error::Invalid`] when the learned networks cannot run on the frames, or when
/// [`RefineOptions::learned_max_log_change`] is negative or NaN.
pub fn refine_with(
    reconstruction: &Reconstruction,
    images: &BTreeMap<ViewId, ImageF32>,
    masks: &BTreeMap<ViewId, Mask>,
    options: &RefineOptions,
    aggregator: &Aggregator,
    tick: &(dyn Fn() + Sync),
) -> Result<RefineOutput> {
    if options.learned_max_log_change.is_nan() || options.learned_max_log_change < 0.0 {
        return Err(crate::Error::Invalid(format!(
            "learned_max_log_change must be at least 0 (or infinite), got {}",
            options.learned_max_log_change
        )));
    }
    let mut frames = frames_from_reconstruction(reconstruction, images, options.max_size)?;
    let keep = kept_pixels(reconstruction, &frames, masks)?;
    let index: BTreeMap<ViewId, usize> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| (f.view_id, i))
        .collect();
    let sources: Vec<Vec<usize>> = frames
        .iter()
        .map(|f| {
            select_sources(reconstruction, f.view_id, options.num_sources)
                .into_iter()
                .filter_map(|id| index.get(&id).copied())
                .collect()
        })
        .collect();
    let mut reports = Vec::new();
    let t = std::time::Instant::now();
    let (depths, scores) = sweep_all(
        &frames,
        &sources,
        None,
        &options.sweep,
        &options.initial_readout,
        None,
        tick,
    );
    let mut depths = consistent_depths(&frames, &depths, &sources, options.consistency.as_ref());
    cut_masked(&keep, &mut depths);
    let mut history = Vec::new();
    if options.keep_history {
        history.push(depths.clone());
    }
    reports.push(report(0, &depths, None, &scores, t.elapsed().as_secs_f64()));
    // With the learned aggregator, what the next iteration starts from: every pixel of its last output,
    // confident or not (`None`: the depths).
    let mut start: Option<Vec<DepthMap>> = None;
    // With the learned aggregator and the poses held, the first iteration's output (every pixel), which
    // bounds the later ones (`None`: no bound).
    let mut first: Option<Vec<DepthMap>> = None;
    for k in 1..=options.iterations {
        let t = std::time::Instant::now();
        let step = match aggregator {
            Aggregator::Classical => {
                classical_iteration(&mut frames, &sources, &keep, &depths, options, tick)
            }
            Aggregator::Learned { nets, pose } => {
                let previous = start.as_deref().unwrap_or(&depths);
                let step = learned_iteration(
                    &mut frames,
                    (&sources, &keep),
                    previous,
                    first.as_deref(),
                    (nets, *pose),
                    options,
                    tick,
                )?;
                let holds_poses = !*pose && options.pose.is_none();
                if k == 1 && holds_poses && options.learned_max_log_change.is_finite() {
                    first = step.start.clone();
                }
                step
            }
        };
        let Iteration {
            depths: next,
            start: next_start,
            scores,
            rotation_change_deg: rot_change,
            pose_cost_decrease: cost_decrease,
        } = step;
        let mut r = report(k, &next, Some(&depths), &scores, t.elapsed().as_secs_f64());
        r.median_rotation_change_deg = rot_change;
        r.mean_pose_cost_decrease = cost_decrease;
        reports.push(r);
        depths = next;
        start = next_start;
        if options.keep_history {
            history.push(depths.clone());
        }
    }
    let mut refined = reconstruction.clone();
    for f in &frames {
        if let Some(v) = refined.views.get_mut(&f.view_id) {
            v.cam_from_world = Some(f.cam_from_world);
        }
    }
    Ok(RefineOutput {
        frames,
        depths,
        reconstruction: refined,
        iterations: reports,
        history,
    })
}

/// What one iteration of the loop produced.
struct Iteration {
    /// The depth maps after it (for the learned aggregator: its confident, consistent pixels).
    depths: Vec<DepthMap>,
    /// With the learned aggregator, every pixel of its output: what the next iteration starts from.
    start: Option<Vec<DepthMap>>,
    /// Per frame and pixel, the score of the chosen depth (the readout's, or the net's confidence).
    scores: Vec<Vec<f32>>,
    /// Median rotation change of the poses, degrees (0 when they are held).
    rotation_change_deg: f64,
    /// Mean decrease of the pose search's cost (0 without it).
    pose_cost_decrease: f64,
}

/// One classical iteration: every frame's depth from its D-CV around the current depth, filtered for
/// consistency, then the pose search when [`RefineOptions::pose`] is set.
fn classical_iteration(
    frames: &mut [Frame],
    sources: &[Vec<usize>],
    keep: &[Option<Vec<bool>>],
    depths: &[DepthMap],
    options: &RefineOptions,
    tick: &(dyn Fn() + Sync),
) -> Iteration {
    let (next, scores) = sweep_all(
        frames,
        sources,
        Some(depths),
        &options.sweep,
        &options.refine_readout,
        options.local_search.as_ref(),
        tick,
    );
    let mut next = consistent_depths(frames, &next, sources, options.consistency.as_ref());
    cut_masked(keep, &mut next);
    let (rot, dec) = match &options.pose {
        Some(p) => update_poses(frames, &next, sources, p, options.pose_averaging.as_ref()),
        None => (0.0, 0.0),
    };
    Iteration {
        depths: next,
        start: None,
        scores,
        rotation_change_deg: rot,
        pose_cost_decrease: dec,
    }
}

/// One learned iteration: every frame's depth from the depth subnet on `previous` (bounded by `first`,
/// the first iteration's output, when given), filtered for consistency and cut to the confident pixels;
/// then the poses by the pose subnet (`nets.1`) or the classical search on the net's depths.
fn learned_iteration(
    frames: &mut [Frame],
    (sources, keep): (&[Vec<usize>], &[Option<Vec<bool>>]),
    previous: &[DepthMap],
    first: Option<&[DepthMap]>,
    (nets, pose_subnet): (&Networks, bool),
    options: &RefineOptions,
    tick: &(dyn Fn() + Sync),
) -> Result<Iteration> {
    let features = learned::frame_features(frames, nets, pose_subnet)?;
    let mut raw = Vec::with_capacity(frames.len());
    let mut scores = Vec::with_capacity(frames.len());
    for (i, src) in sources.iter().enumerate() {
        let (d, c) = learned::learned_depth(
            frames,
            &features,
            previous,
            i,
            src,
            nets,
            options.learned_confidence_window,
        )?;
        let d = match first {
            Some(a) => bounded(d, &a[i], options.learned_max_log_change),
            None => d,
        };
        raw.push(d);
        scores.push(c);
        tick();
    }
    cut_masked(keep, &mut raw);
    let all = consistent_depths(frames, &raw, sources, options.consistency.as_ref());
    let next: Vec<DepthMap> = all
        .iter()
        .zip(&scores)
        .map(|(d, c)| confident(d, c, options.min_learned_confidence))
        .collect();
    let (rot, dec) = if pose_subnet {
        // The pose subnet gets the depth net's whole output, as in training: cut to the consistent,
        // confident pixels (a fifth of the frame at 1°-off poses) it did not move the room walk's
        // rotation (0.940° → 0.934°, 2026-12-23).
        (
            learned_pose_step(
                frames,
                sources,
                &features,
                &raw,
                nets,
                options.pose_averaging.as_ref(),
            )?,
            0.0,
        )
    } else {
        match &options.pose {
            // The pose subnet is not used: the classical pose search on the net's depths.
            Some(p) => update_poses(frames, &next, sources, p, options.pose_averaging.as_ref()),
            None => (0.0, 0.0),
        }
    };
    Ok(Iteration {
        depths: next,
        start: Some(all),
        scores,
        rotation_change_deg: rot,
        pose_cost_decrease: dec,
    })
}

/// Per frame, the pixels its view's mask keeps at the working resolution (`None`: no mask, all).
fn kept_pixels(
    reconstruction: &Reconstruction,
    frames: &[Frame],
    masks: &BTreeMap<ViewId, Mask>,
) -> Result<Vec<Option<Vec<bool>>>> {
    frames
        .iter()
        .map(|f| {
            let Some(mask) = masks.get(&f.view_id) else {
                return Ok(None);
            };
            let camera = reconstruction
                .views
                .get(&f.view_id)
                .and_then(|v| reconstruction.cameras.get(&v.camera_id))
                .ok_or_else(|| crate::Error::Invalid(format!("view {} has no camera", f.name)))?;
            Ok(Some(mask_at(mask, camera, f.camera.width, f.camera.height)))
        })
        .collect()
}

/// No depth where a frame's mask ignores the pixel.
fn cut_masked(keep: &[Option<Vec<bool>>], depths: &mut [DepthMap]) {
    for (k, d) in keep.iter().zip(depths) {
        if let Some(k) = k {
            for (v, &kept) in d.depth.iter_mut().zip(k) {
                if !kept {
                    *v = 0.0;
                }
            }
        }
    }
}

fn report(
    iteration: usize,
    depths: &[DepthMap],
    previous: Option<&[DepthMap]>,
    scores: &[Vec<f32>],
    seconds: f64,
) -> IterationReport {
    let valid: Vec<f64> = depths
        .iter()
        .map(|d| d.valid_count() as f64 / d.depth.len().max(1) as f64)
        .collect();
    let mut changes: Vec<f64> = Vec::new();
    if let Some(prev) = previous {
        for (a, b) in depths.iter().zip(prev) {
            let mut rel: Vec<f64> = a
                .depth
                .par_iter()
                .zip(&b.depth)
                .filter(|(x, y)| **x > 0.0 && **y > 0.0)
                .map(|(x, y)| f64::from((x - y).abs() / y))
                .collect();
            if !rel.is_empty() {
                rel.sort_by(f64::total_cmp);
                changes.push(rel[rel.len() / 2]);
            }
        }
    }
    let (mut ssum, mut scount) = (0.0, 0usize);
    for (d, s) in depths.iter().zip(scores) {
        for (x, c) in d.depth.iter().zip(s) {
            if *x > 0.0 {
                ssum += f64::from(*c);
                scount += 1;
            }
        }
    }
    IterationReport {
        iteration,
        valid_fraction: valid.iter().sum::<f64>() / valid.len().max(1) as f64,
        median_relative_change: sfm_core::alignment::median(&changes),
        mean_score: ssum / scount.max(1) as f64,
        seconds,
        ..Default::default()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::Point2;
    use sfm_core::synthetic::dataset::ground_truth_model;
    use sfm_core::synthetic::{RenderedView, SceneKind, SceneOptions, SyntheticScene};
    use sfm_core::{Observation, Point3D, TrackElement};

    #[test]
    fn an_iteration_report_reads_back_from_json_exactly() {
        // A reused stage reports what was stored, so printing and parsing must be exact: without
        // serde_json's float_roundtrip, 1.8345706069999999 parses as 1.834570607 (one ulp off).
        let report = IterationReport {
            iteration: 1,
            valid_fraction: 0.703748067220052,
            median_relative_change: 0.0031172261806204915,
            mean_score: 0.8658465575305456,
            median_rotation_change_deg: 1e-300,
            mean_pose_cost_decrease: -0.1,
            seconds: 1.8345706069999999,
        };
        let text = serde_json::to_string(&report).unwrap();
        let back: IterationReport = serde_json::from_str(&text).unwrap();
        assert_eq!(back, report);
    }

    /// The rendered views' images keyed by view id (1-based, in order).
    pub(crate) fn images_by_view(rendered: &[RenderedView]) -> BTreeMap<ViewId, ImageF32> {
        rendered
            .iter()
            .enumerate()
            .map(|(i, r)| (i as u32 + 1, r.image.clone()))
            .collect()
    }

    /// A rendered scene with its true model, plus sparse points sampled from the true depth (every
    /// `step`-th pixel of every view, observed by each view that sees it unoccluded).
    pub(crate) fn scene_with_points(
        kind: SceneKind,
        views: usize,
        step: u32,
    ) -> (Reconstruction, Vec<RenderedView>) {
        let o = SceneOptions {
            views,
            width: 320,
            height: 240,
            ..Default::default()
        };
        let scene = SyntheticScene::preset(kind, &o).unwrap();
        let rendered = scene.render_all().unwrap();
        let mut rec = ground_truth_model(&scene);
        let mut next = 1u64;
        for (i, rv) in rendered.iter().enumerate() {
            for y in (step / 2..rv.depth.height).step_by(step as usize) {
                for x in (step / 2..rv.depth.width).step_by(step as usize) {
                    let Some(pc) = rv.depth.point_in_cam(x, y, &rv.camera) else {
                        continue;
                    };
                    let pw = rv.cam_from_world.inverse().transform_vector_point(&pc);
                    let mut track = Vec::new();
                    for (j, other) in rendered.iter().enumerate() {
                        let q = other.cam_from_world.transform_vector_point(&pw);
                        let Some(px) = other.camera.project(&q) else {
                            continue;
                        };
                        if !other.camera.contains(&px) {
                            continue;
                        }
                        let d = other.depth.get(px.x as u32, px.y as u32);
                        if d.is_some_and(|d| (f64::from(d) - q.z).abs() < 0.01 * q.z) {
                            let v = rec.views.get_mut(&(j as u32 + 1)).unwrap();
                            v.observations.push(Observation {
                                xy: Point2::new(px.x, px.y),
                                point_id: Some(next),
                            });
                            track.push(TrackElement {
                                view_id: j as u32 + 1,
                                observation_idx: v.observations.len() as u32 - 1,
                            });
                        }
                    }
                    let _ = i;
                    if track.len() >= 2 {
                        rec.points.insert(
                            next,
                            Point3D {
                                position: pw,
                                color: [128; 3],
                                error_px: 0.0,
                                track,
                            },
                        );
                        next += 1;
                    }
                }
            }
        }
        (rec, rendered)
    }

    /// Median absolute relative error over pixels valid in both, and the fraction of truth pixels covered.
    #[test]
    fn the_iterations_improve_on_the_initial_sweep_of_a_rendered_orbit() {
        let (rec, rendered) = scene_with_points(SceneKind::Orbit, 16, 40);
        let images = images_by_view(&rendered);
        let options = RefineOptions {
            keep_history: true,
            ..Default::default()
        };
        let out = refine(&rec, &images, &options).unwrap();
        // Mean over frames of the median abs_rel, and of the coverage, per iteration.
        let scores: Vec<(f64, f64)> = out
            .history
            .iter()
            .map(|depths| {
                let s = out
                    .frames
                    .iter()
                    .zip(depths)
                    .map(|(f, d)| abs_rel(d, &rendered[f.view_id as usize - 1].depth));
                let (e, c) = s.fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
                (e / out.frames.len() as f64, c / out.frames.len() as f64)
            })
            .collect();
        eprintln!("{scores:?}");
        let (sweep, last) = (scores[0], scores[scores.len() - 1]);
        // Measured 2026-12-15: median abs_rel 0.0060 -> 0.0037, coverage 0.377 -> 0.350.
        assert!(
            last.0 < 0.75 * sweep.0,
            "median abs_rel {} after, {} before",
            last.0,
            sweep.0
        );
        assert!(
            last.1 > 0.85 * sweep.1,
            "coverage {} after, {} before",
            last.1,
            sweep.1
        );
    }

    #[test]
    fn a_mask_removes_depth_from_its_frame_after_every_iteration() {
        let (rec, rendered) = scene_with_points(SceneKind::Orbit, 6, 40);
        let images = images_by_view(&rendered);
        // View 1's photo: its left half ignored.
        let (w, h) = (images[&1].width, images[&1].height);
        let mask = Mask {
            width: w,
            height: h,
            keep: (0..w * h).map(|i| i % w >= w / 2).collect(),
        };
        let options = RefineOptions {
            max_size: 160,
            iterations: 1,
            keep_history: true,
            ..Default::default()
        };
        let masks = BTreeMap::from([(1, mask)]);
        let out = refine_with(
            &rec,
            &images,
            &masks,
            &options,
            &Aggregator::Classical,
            &|| {},
        )
        .unwrap();
        let plain = refine(&rec, &images, &options).unwrap();
        let half = |d: &DepthMap, left: bool| {
            let w = d.width as usize;
            d.depth
                .iter()
                .enumerate()
                .filter(|(i, v)| (i % w < w / 2) == left && **v > 0.0)
                .count()
        };
        for (depths, unmasked) in out.history.iter().zip(&plain.history) {
            assert_eq!(
                half(&depths[0], true),
                0,
                "no depth where the mask ignores view 1"
            );
            // The kept half keeps (nearly) what the unmasked run finds there.
            let (kept, before) = (half(&depths[0], false), half(&unmasked[0], false));
            assert!(
                before > 300 && kept as f64 > 0.9 * before as f64,
                "{kept} of {before}"
            );
            let (other, before) = (half(&depths[1], true), half(&unmasked[1], true));
            assert!(
                before > 100 && other as f64 > 0.9 * before as f64,
                "view 2: {other} of {before}"
            );
        }
    }

    #[test]
    fn a_mask_is_resampled_to_the_frame() {
        // An 8x4 mask keeping its right half, at a 4x2 pinhole frame.
        let mask = Mask {
            width: 8,
            height: 4,
            keep: (0..32).map(|i| i % 8 >= 4).collect(),
        };
        let camera = sfm_core::Camera::Pinhole(sfm_core::PinholeCamera {
            width: 8,
            height: 4,
            fx: 8.0,
            fy: 8.0,
            cx: 4.0,
            cy: 2.0,
        });
        let keep = mask_at(&mask, &camera, 4, 2);
        assert_eq!(keep, [false, false, true, true, false, false, true, true]);
    }

    pub(crate) fn abs_rel(est: &DepthMap, truth: &DepthMap) -> (f64, f64) {
        let t = truth.resized_nearest(est.width, est.height);
        let mut rel = Vec::new();
        let mut total = 0usize;
        for (e, g) in est.depth.iter().zip(&t.depth) {
            if *g > 0.0 {
                total += 1;
                if *e > 0.0 {
                    rel.push(f64::from((e - g).abs() / g));
                }
            }
        }
        let covered = rel.len() as f64 / total.max(1) as f64;
        (sfm_core::alignment::median(&rel), covered)
    }

    #[test]
    fn plane_sweep_and_refinement_recover_the_true_depth_of_a_rendered_room() {
        let (rec, rendered) = scene_with_points(SceneKind::Room, 6, 40);
        let images = images_by_view(&rendered);
        let out = refine(&rec, &images, &RefineOptions::default()).unwrap();
        assert_eq!(out.depths.len(), 6);
        let mut worst: f64 = 0.0;
        let mut coverage = 0.0;
        for (f, d) in out.frames.iter().zip(&out.depths) {
            let truth = &rendered[f.view_id as usize - 1].depth;
            let (e, c) = abs_rel(d, truth);
            worst = worst.max(e);
            coverage += c / 6.0;
        }
        eprintln!(
            "{:?} worst median abs_rel {worst} coverage {coverage}",
            out.iterations
        );
        assert!(worst < 0.02, "median abs_rel {worst}");
        assert!(coverage > 0.5, "coverage {coverage}");
    }

    /// The learned refiner without its pose subnet runs the classical pose search on the net's depths when
    /// `RefineOptions::pose` is set, and leaves the poses alone when it is not.
    #[test]
    fn the_learned_refiner_corrects_a_turned_pose_with_the_classical_search() {
        let (mut rec, rendered) = scene_with_points(SceneKind::Room, 4, 40);
        let images = images_by_view(&rendered);
        let id = *rec.views.keys().nth(1).unwrap();
        let truth = rec.views[&id].cam_from_world.unwrap();
        let turn = nalgebra::UnitQuaternion::from_euler_angles(0.004, -0.006, 0.003);
        let turned = sfm_core::Rigid3::new(turn * truth.rotation, truth.translation);
        rec.views.get_mut(&id).unwrap().cam_from_world = Some(turned);
        let (nets, _) = Networks::embedded(&candle_core::Device::Cpu).unwrap();
        let aggregator = Aggregator::Learned {
            nets: &nets,
            pose: false,
        };
        let error = |options: &RefineOptions| {
            let out = refine_with(
                &rec,
                &images,
                &BTreeMap::new(),
                options,
                &aggregator,
                &|| {},
            )
            .unwrap();
            out.reconstruction.views[&id]
                .cam_from_world
                .unwrap()
                .rotation_angle_deg_to(&truth)
        };
        // Held: one iteration shows it.
        let fixed = RefineOptions {
            iterations: 1,
            ..RefineOptions::default()
        };
        let before = turned.rotation_angle_deg_to(&truth);
        assert!((error(&fixed) - before).abs() < 1e-9);
        let refined = error(&RefineOptions {
            iterations: 2,
            pose: Some(PoseSearchOptions::default()),
            ..fixed
        });
        // Measured 0.448 -> 0.276 degrees.
        assert!(refined < 0.7 * before, "{before} -> {refined} deg");
    }

    /// Six views of `kind`, each rotated by its own 0.6° or so about the world origin (the scene's
    /// centre, as `bench_refine --init noisy` does), with the true reconstruction and the images.
    fn scene_with_every_view_off(
        kind: SceneKind,
    ) -> (Reconstruction, Reconstruction, BTreeMap<ViewId, ImageF32>) {
        let (mut rec, rendered) = scene_with_points(kind, 6, 40);
        let images = images_by_view(&rendered);
        let truth = rec.clone();
        let mut rng = sfm_core::rng::Rng::new(11);
        for v in rec.views.values_mut() {
            let p = v.cam_from_world.as_mut().unwrap();
            let w = nalgebra::Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.006;
            *p = sfm_core::Rigid3::new(
                nalgebra::UnitQuaternion::from_scaled_axis(w) * p.rotation,
                p.translation,
            );
        }
        (rec, truth, images)
    }

    /// With every view off by its own error, correcting each frame against its sources moves it to the
    /// mean of their errors; averaging the pair searches over the view graph goes further.
    #[test]
    fn averaging_the_pair_searches_corrects_views_that_are_all_off() {
        let (rec, truth, images) = scene_with_every_view_off(SceneKind::Room);
        let error = |pose_averaging: Option<PoseAveragingOptions>| {
            let options = RefineOptions {
                iterations: 1,
                pose: Some(PoseSearchOptions::default()),
                pose_averaging,
                ..RefineOptions::default()
            };
            let out = refine(&rec, &images, &options).unwrap();
            sfm_core::alignment::median(
                &sfm_core::alignment::pose_errors(&out.reconstruction, &truth).pair_rotation_deg,
            )
        };
        let before = sfm_core::alignment::median(
            &sfm_core::alignment::pose_errors(&rec, &truth).pair_rotation_deg,
        );
        let (per_frame, averaged) = (error(None), error(Some(PoseAveragingOptions::default())));
        eprintln!("pair rotation {before} -> per frame {per_frame}, averaged {averaged}");
        // Measured after one iteration: pair rotation median 0.733 -> 0.711 deg per frame, 0.523 averaged
        // (after two: 0.628, 0.429).
        assert!(
            averaged < 0.8 * per_frame,
            "{before} -> per frame {per_frame}, averaged {averaged}"
        );
    }

    /// The median pair rotation (degrees) before and after 2 learned iterations at 192x144, pose subnet
    /// on, with the shipped weights file `file` (whose pose subnet turns about the pivot or not, as
    /// `pivot` says) on six views of `kind` that are all off.
    fn shipped_pose_subnet_pair_rotation(
        kind: SceneKind,
        file: &str,
        pivot: bool,
        pose_averaging: Option<PoseAveragingOptions>,
    ) -> (f64, f64) {
        let (rec, truth, images) = scene_with_every_view_off(kind);
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("weights")
            .join(file);
        let (nets, _) = Networks::load(&path, &candle_core::Device::Cpu).unwrap();
        assert_eq!(nets.config.pose.pivot, pivot, "{file}");
        let aggregator = Aggregator::Learned {
            nets: &nets,
            pose: true,
        };
        let options = RefineOptions {
            max_size: 192,
            iterations: 2,
            pose_averaging,
            ..RefineOptions::default()
        };
        let out = refine_with(
            &rec,
            &images,
            &BTreeMap::new(),
            &options,
            &aggregator,
            &|| {},
        )
        .unwrap();
        let pair_rotation = |r: &Reconstruction| {
            sfm_core::alignment::median(
                &sfm_core::alignment::pose_errors(r, &truth).pair_rotation_deg,
            )
        };
        let (before, after) = (pair_rotation(&rec), pair_rotation(&out.reconstruction));
        eprintln!("{file}: pair rotation {before} -> {after}");
        (before, after)
    }

    /// The embedded pose subnet, with its rotation hypotheses about the median depth
    /// (`PoseNetConfig::pivot`; trained as `weights/lite-pivot-pose.safetensors` and fine-tuned), corrects
    /// a facade's views, each off by a rotation about the scene's centre, per frame.
    #[test]
    fn the_embedded_pose_subnet_corrects_views_off_by_a_turn_about_the_scene_per_frame() {
        let (before, after) =
            shipped_pose_subnet_pair_rotation(SceneKind::Facade, "lite.safetensors", true, None);
        // Measured 0.740 -> 0.412 deg (its first 600 steps: 0.379; at 320x240 0.380, where a subnet
        // trained per pair with its rotations about the camera gave 0.625).
        assert!(
            after < 0.65 * before,
            "pair rotation {before} -> {after} deg"
        );
    }

    /// The learned output leaves out the pixels where the depth net is unsure, and those are its worst:
    /// the mean abs_rel falls faster than the coverage.
    #[test]
    fn the_learned_refiner_leaves_out_its_unconfident_pixels() {
        let (rec, rendered) = scene_with_points(SceneKind::Room, 5, 40);
        let images = images_by_view(&rendered);
        let (nets, _) = Networks::embedded(&candle_core::Device::Cpu).unwrap();
        let aggregator = Aggregator::Learned {
            nets: &nets,
            pose: false,
        };
        let score = |min_learned_confidence: f32| {
            let options = RefineOptions {
                iterations: 1,
                min_learned_confidence,
                ..RefineOptions::default()
            };
            let out = refine_with(
                &rec,
                &images,
                &BTreeMap::new(),
                &options,
                &aggregator,
                &|| {},
            )
            .unwrap();
            let (mut sum, mut n, mut total) = (0.0, 0usize, 0usize);
            for (f, d) in out.frames.iter().zip(&out.depths) {
                let t = rendered[f.view_id as usize - 1]
                    .depth
                    .resized_nearest(d.width, d.height);
                for (e, g) in d.depth.iter().zip(&t.depth) {
                    if *g > 0.0 {
                        total += 1;
                        if *e > 0.0 {
                            sum += f64::from((e - g).abs() / g);
                            n += 1;
                        }
                    }
                }
            }
            (sum / n.max(1) as f64, n as f64 / total.max(1) as f64)
        };
        let (all, confident) = (
            score(0.0),
            score(RefineOptions::default().min_learned_confidence),
        );
        eprintln!("every pixel {all:?}, confident {confident:?}");
        assert!(
            confident.1 < all.1 && confident.1 > 0.9 * all.1,
            "{all:?} {confident:?}"
        );
        // Measured: mean abs_rel 0.0148 -> 0.0109 (-27 %), coverage 0.618 -> 0.597 (-3 %).
        assert!(confident.0 < 0.85 * all.0, "{all:?} {confident:?}");
    }

    /// From its second iteration on, the learned refiner keeps every pixel within
    /// `learned_max_log_change` of its first iteration's output; with poses a degree off and held, the
    /// unbounded iterations go further.
    #[test]
    fn the_learned_iterations_stay_within_their_bound_of_the_first() {
        let (mut rec, rendered) = scene_with_points(SceneKind::Facade, 4, 40);
        let images = images_by_view(&rendered);
        for (k, v) in rec.views.values_mut().enumerate() {
            let p = v.cam_from_world.as_mut().unwrap();
            let s = if k % 2 == 0 { 1.0 } else { -1.0 };
            let turn = nalgebra::UnitQuaternion::from_euler_angles(0.012 * s, -0.012 * s, 0.0);
            *p = sfm_core::Rigid3::new(turn * p.rotation, p.translation);
        }
        let (nets, _) = Networks::embedded(&candle_core::Device::Cpu).unwrap();
        let aggregator = Aggregator::Learned {
            nets: &nets,
            pose: false,
        };
        // The largest |log change| from iteration 1 to iteration 3 over the pixels both have (iteration 2's
        // hypotheses, centred on iteration 1's output, reach only the bound).
        let largest_change = |learned_max_log_change: f32| {
            let options = RefineOptions {
                max_size: 192,
                iterations: 3,
                keep_history: true,
                learned_max_log_change,
                ..RefineOptions::default()
            };
            let out = refine_with(
                &rec,
                &images,
                &BTreeMap::new(),
                &options,
                &aggregator,
                &|| {},
            )
            .unwrap();
            let mut largest = 0.0f32;
            for (a, b) in out.history[1].iter().zip(&out.history[3]) {
                for (x, y) in a.depth.iter().zip(&b.depth) {
                    if *x > 0.0 && *y > 0.0 {
                        largest = largest.max((y / x).ln().abs());
                    }
                }
            }
            largest
        };
        let bound = RefineOptions::default().learned_max_log_change;
        // Measured at 192x144: bounded 0.100, free 0.489.
        let (bounded, free) = (largest_change(bound), largest_change(f32::INFINITY));
        eprintln!("largest log change: bounded {bounded}, free {free}");
        assert!(bounded <= bound + 1e-6, "{bounded} > {bound}");
        assert!(free > 1.5 * bound, "the bound never binds here: {free}");
    }

    #[test]
    fn a_negative_or_nan_bound_is_an_error() {
        let (rec, rendered) = scene_with_points(SceneKind::Room, 2, 40);
        let images = images_by_view(&rendered);
        for bad in [-0.1, f32::NAN] {
            let options = RefineOptions {
                learned_max_log_change: bad,
                ..RefineOptions::default()
            };
            let err = refine(&rec, &images, &options).unwrap_err().to_string();
            assert!(err.contains("learned_max_log_change"), "{err}");
        }
    }

    /// Scaling the whole scene by 10 scales the refined depths and camera centres by 10 and leaves the
    /// rotations unchanged, for the classical and the learned aggregator (random lite weights: the
    /// normalisation, not the weights, is under test).
    #[test]
    fn refinement_is_scale_invariant() {
        let (rec, rendered) = scene_with_points(SceneKind::Room, 4, 40);
        let images = images_by_view(&rendered);
        let mut scaled = rec.clone();
        for v in scaled.views.values_mut() {
            if let Some(p) = v.cam_from_world.as_mut() {
                p.translation *= 10.0;
            }
        }
        for p in scaled.points.values_mut() {
            p.position *= 10.0;
        }
        let options = RefineOptions {
            max_size: 192,
            iterations: 1,
            pose: Some(PoseSearchOptions::default()),
            ..RefineOptions::default()
        };
        // The shipped weights: fixed values (candle's generator behind `Networks::fresh` cannot be seeded,
        // and some random draws left under 1000 valid pixels).
        let (nets, _) = Networks::embedded(&candle_core::Device::Cpu).unwrap();
        for (name, aggregator) in [
            ("classical", Aggregator::Classical),
            (
                "learned",
                Aggregator::Learned {
                    nets: &nets,
                    pose: true,
                },
            ),
        ] {
            let a = refine_with(
                &rec,
                &images,
                &BTreeMap::new(),
                &options,
                &aggregator,
                &|| {},
            )
            .unwrap();
            let b = refine_with(
                &scaled,
                &images,
                &BTreeMap::new(),
                &options,
                &aggregator,
                &|| {},
            )
            .unwrap();
            let mut rel = Vec::new();
            let mut only_one = 0usize;
            for (da, db) in a.depths.iter().zip(&b.depths) {
                for (x, y) in da.depth.iter().zip(&db.depth) {
                    if *x > 0.0 && *y > 0.0 {
                        rel.push(f64::from((y / 10.0 - x).abs() / x));
                    } else if (*x > 0.0) != (*y > 0.0) {
                        only_one += 1;
                    }
                }
            }
            rel.sort_by(f64::total_cmp);
            let p99 = rel[rel.len() * 99 / 100];
            let worst = rel[rel.len() - 1];
            assert!(rel.len() > 1000, "{} pixels compared", rel.len());
            // f32 rounding of the planes, features and sampled grey values: the same depth to 2e-4 at the
            // 99th percentile (measured 1.3e-4 classical; 1.4e-4 learned, whose photometric channel's
            // gain·ZNCC term, like the classical search, turns sampling differences into depth). The worst
            // pixel: a sweep pixel that rounding moves across the consistency threshold becomes a hole in
            // one run only, and the push-pull fill of the holes around it (learned net's centres, classical
            // finer search's warps) differs (1.5-1.6 %).
            let (max_p99, max_worst) = if name == "learned" {
                (2e-4, 3e-2)
            } else {
                (2e-4, 1e-2)
            };
            assert!(
                p99 < max_p99 && worst < max_worst,
                "{name}: relative depth change p99 {p99}, max {worst}"
            );
            assert!(
                only_one * 100 < rel.len(),
                "{only_one} pixels valid in only one of the two"
            );
            for (fa, fb) in a.frames.iter().zip(&b.frames) {
                let (ca, cb) = (
                    fa.cam_from_world.camera_center(),
                    fb.cam_from_world.camera_center(),
                );
                // f32 image sampling inside the pose search: centres agree to 1e-3 of the scene size.
                assert!(
                    (cb / 10.0 - ca).norm() < 1e-3 * (1.0 + ca.norm()),
                    "{name}: {ca} vs {cb}"
                );
                let rot = fa.cam_from_world.rotation_angle_deg_to(&fb.cam_from_world);
                assert!(rot < 0.05, "{name}: rotation differs by {rot} deg");
            }
        }
    }
}
