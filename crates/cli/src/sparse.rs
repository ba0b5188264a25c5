//! Photos to sparse poses: SIFT features per image, putative matching of the selected pairs, geometric
//! verification, and the incremental mapper; when the first model leaves views unregistered or explains
//! too little of the verified matches, once more with guided matching (COLMAP's `guided_matching`) and
//! then with simulated tilts (ASIFT-style, `sfm_features::affine`).
//! Each step is a function over plain types so the pipeline, the stage subcommands and the benchmarks share
//! them.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Point2};
use rayon::prelude::*;
use sfm_core::{Camera, CameraId, Features, ImageF32, Match, PairMatches, VerifiedPair, ViewId};
use sfm_features::{
    append, automatic_pairs, detect_and_describe, match_descriptors, match_guided, same_points,
    simulate_tilt, AutomaticPairsOptions, FeatureOptions, MatchOptions, SamePoints,
};
use sfm_init::{
    estimate_focal_length, reconstruct_sparse, verify_pair, FocalEstimateOptions, MapperInput,
    MapperOptions, MapperView, PairFundamental, SparseReport, TwoViewGeometry, TwoViewModel,
    VerifyOptions,
};

use crate::progress::Progress;

/// One image at the working resolution.
#[derive(Clone, Debug)]
pub struct WorkingImage {
    /// File name.
    pub name: String,
    /// Camera id.
    pub camera_id: CameraId,
    /// RGB in [0, 1].
    pub rgb: ImageF32,
    /// Where features may be (`--masks`); `None`: everywhere.
    pub mask: Option<sfm_core::Mask>,
}

/// The working images of loaded photos, with the camera id of each (from [`crate::photos::assign_cameras`]).
pub fn working_images(
    photos: &[crate::photos::Photo],
    camera_of: &[CameraId],
    masks: Option<&crate::photos::Masks>,
) -> Vec<WorkingImage> {
    photos
        .iter()
        .zip(camera_of)
        .map(|(p, &c)| WorkingImage {
            name: p.name.clone(),
            camera_id: c,
            rgb: p.rgb.clone(),
            mask: masks.and_then(|m| m.get(&p.name)).cloned(),
        })
        .collect()
}

/// `features` without the keypoints (and their descriptors) that `mask` ignores, for an image of
/// `width` x `height`.
fn masked(features: Features, mask: &sfm_core::Mask, (width, height): (u32, u32)) -> Features {
    let dim = features.descriptors.dim;
    let mut keypoints = Vec::with_capacity(features.keypoints.len());
    let mut data = Vec::with_capacity(features.descriptors.data.len());
    for (i, k) in features.keypoints.iter().enumerate() {
        if mask.keeps(f64::from(k.x), f64::from(k.y), width, height) {
            keypoints.push(*k);
            data.extend_from_slice(features.descriptors.row(i));
        }
    }
    Features {
        keypoints,
        descriptors: sfm_core::Descriptors { dim, data },
    }
}

/// Options of the sparse stages.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SparseOptions {
    /// Feature detection.
    pub features: FeatureOptions,
    /// Pair selection.
    pub pairs: AutomaticPairsOptions,
    /// Descriptor matching.
    pub matching: MatchOptions,
    /// Geometric verification.
    pub verify: VerifyOptions,
    /// The mapper.
    pub mapper: MapperOptions,
    /// Which mapper (default incremental; the global one is not yet good enough for the command, see
    /// [`sfm_init::reconstruct_global`]).
    pub mapper_kind: sfm_init::MapperKind,
    /// When verified pairs are re-matched along their epipolar geometry (default
    /// [`GuidedMatching::WhenUnregistered`]).
    pub guided_matching: GuidedMatching,
    /// When the model (after the guided round) still calls for another round, describe every image once
    /// more squeezed horizontally by 1/t ([`sfm_features::affine`]), match, verify and map again (default
    /// √2; see [`map_views`]). Not run when [`FeatureOptions::horizontal_tilt`] already simulates a tilt.
    pub tilt_when_unregistered: Option<f32>,
}

impl Default for SparseOptions {
    fn default() -> Self {
        Self {
            features: FeatureOptions::default(),
            pairs: AutomaticPairsOptions::default(),
            matching: MatchOptions::default(),
            verify: VerifyOptions::default(),
            mapper: MapperOptions::default(),
            mapper_kind: sfm_init::MapperKind::default(),
            guided_matching: GuidedMatching::default(),
            tilt_when_unregistered: Some(std::f32::consts::SQRT_2),
        }
    }
}

/// When each verified pair is re-matched along its epipolar geometry and verified again (COLMAP's
/// `guided_matching`, off there by default).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GuidedMatching {
    /// Never.
    Off,
    /// Every pair, before the mapper: three times the verification time; median rotation error 0.052° →
    /// 0.039° on the 20-view room walk, 0.015° → 0.018–0.028° on the orbits (`examples/bench_sparse
    /// --guided`, 2026-12-15).
    Always,
    /// Only when the mapper leaves views unregistered that share a verified pair of at least 100 inliers
    /// with another view: every putative pair is then verified again with guided matching and the mapper
    /// rerun, and the model with more registered views kept. The 12-view
    /// orbit (30° apart) goes from 8/12 views at a 36° median error to 12/12 at 0.07°.
    #[default]
    WhenUnregistered,
}

/// Features of every image, in order (rayon over images).
///
/// # Errors
/// The first image the detector rejects (empty or non-finite), named.
pub fn extract_features(
    images: &[WorkingImage],
    options: &FeatureOptions,
    progress: &Progress,
) -> crate::Result<Vec<Features>> {
    let task = progress.stage("features", images.len());
    images
        .par_iter()
        .map(|im| {
            let f = detect_and_describe(&im.rgb, options)
                .map(|f| match &im.mask {
                    Some(m) => masked(f, m, (im.rgb.width, im.rgb.height)),
                    None => f,
                })
                .map_err(|e| crate::Error::Stage {
                    stage: "features",
                    reason: format!("{}: {e}", im.name),
                });
            task.inc();
            f
        })
        .collect()
}

/// Putative matches of the selected pairs (view ids are indices + 1 into `features`).
pub fn match_features(
    features: &[Features],
    options: &SparseOptions,
    progress: &Progress,
) -> Vec<PairMatches> {
    let ids: Vec<ViewId> = (1..=features.len() as ViewId).collect();
    let descriptors: Vec<_> = features.iter().map(|f| &f.descriptors).collect();
    let pairs = automatic_pairs(&ids, &descriptors, &options.pairs);
    match_pairs(features, &pairs, options, progress)
}

/// Putative matches of the given `pairs` (view ids are indices + 1 into `features`).
pub fn match_pairs(
    features: &[Features],
    pairs: &[(ViewId, ViewId)],
    options: &SparseOptions,
    progress: &Progress,
) -> Vec<PairMatches> {
    let same = same_points_of(features, options);
    let task = progress.stage("match", pairs.len());
    pairs
        .par_iter()
        .map(|&(a, b)| {
            let (i, j) = (a as usize - 1, b as usize - 1);
            let (fa, fb) = (&features[i], &features[j]);
            let m = match_descriptors(
                &fa.descriptors,
                &fb.descriptors,
                pair_of(&same, i, j),
                &options.matching,
            );
            task.inc();
            PairMatches {
                view1: a,
                view2: b,
                matches: m,
            }
        })
        .collect()
}

/// With simulated tilts, which keypoints of each image are one point ([`same_points`]).
fn same_points_of(features: &[Features], options: &SparseOptions) -> Option<Vec<Vec<u32>>> {
    options
        .features
        .horizontal_tilt
        .map(|_| features.iter().map(|f| same_points(&f.keypoints)).collect())
}

fn pair_of(same: &Option<Vec<Vec<u32>>>, i: usize, j: usize) -> Option<SamePoints<'_>> {
    same.as_ref().map(|s| SamePoints {
        first: &s[i],
        second: &s[j],
    })
}

fn points(f: &Features) -> Vec<Point2<f64>> {
    f.keypoints
        .iter()
        .map(|k| Point2::new(f64::from(k.x), f64::from(k.y)))
        .collect()
}

/// Geometric verification of every putative pair (with [`GuidedMatching::Always`], then one guided
/// re-matching along the verified epipolar geometry, [`Guide::rematch`]); returns the pairs that are not
/// degenerate, each with its inlier matches and the fundamental matrix of a calibrated or uncalibrated
/// pair.
pub fn verify_matches(
    cameras: &BTreeMap<CameraId, Camera>,
    camera_of: &[CameraId],
    features: &[Features],
    putative: &[PairMatches],
    options: &SparseOptions,
    progress: &Progress,
) -> Vec<VerifiedPair> {
    let kps: Vec<Vec<Point2<f64>>> = features.iter().map(points).collect();
    // Only guided matching matches descriptors here.
    let guide = (options.guided_matching == GuidedMatching::Always)
        .then(|| Guide::new(features, &kps, options));
    let task = progress.stage("verify", putative.len());
    let verified: Vec<Option<VerifiedPair>> = putative
        .par_iter()
        .map(|p| {
            task.inc();
            let (i, j) = (p.view1 as usize - 1, p.view2 as usize - 1);
            let (c1, c2) = (cameras.get(&camera_of[i])?, cameras.get(&camera_of[j])?);
            let g = verify_pair(c1, &kps[i], c2, &kps[j], &p.matches, &options.verify);
            if g.model == TwoViewModel::Degenerate {
                return None;
            }
            let fundamental = epipolar_fundamental(&g);
            let (matches, fundamental) = match (&guide, fundamental) {
                (Some(guide), Some(f)) => guide.rematch((c1, c2), (i, j), g.inliers, f),
                _ => (g.inliers, fundamental),
            };
            Some(VerifiedPair {
                matches: PairMatches {
                    view1: p.view1,
                    view2: p.view2,
                    matches,
                },
                fundamental,
            })
        })
        .collect();
    verified.into_iter().flatten().collect()
}

/// The fundamental matrix of a pair verified as calibrated or uncalibrated (planar and degenerate pairs
/// have no reliable epipolar geometry to guide matching).
fn epipolar_fundamental(g: &TwoViewGeometry) -> Option<Matrix3<f64>> {
    match g.model {
        TwoViewModel::Calibrated | TwoViewModel::Uncalibrated => g.fundamental,
        TwoViewModel::PlanarOrPanoramic | TwoViewModel::Degenerate => None,
    }
}

/// What guided matching needs of every image: its features, its keypoints as points, and with simulated
/// tilts which of its keypoints are one point.
struct Guide<'a> {
    features: &'a [Features],
    points: &'a [Vec<Point2<f64>>],
    same: Option<Vec<Vec<u32>>>,
    options: &'a SparseOptions,
}

impl<'a> Guide<'a> {
    fn new(
        features: &'a [Features],
        points: &'a [Vec<Point2<f64>>],
        options: &'a SparseOptions,
    ) -> Self {
        Self {
            features,
            points,
            same: same_points_of(features, options),
            options,
        }
    }

    /// Guided matching of images `i` and `j` (COLMAP's `guided_matching`): every keypoint re-matched
    /// within the verification threshold of its epipolar line under `fundamental`, and the result verified
    /// again. Returns those inliers and their fundamental matrix ([`epipolar_fundamental`]) if they are not
    /// degenerate and more than `inliers`, else `inliers` and `fundamental`.
    fn rematch(
        &self,
        (c1, c2): (&Camera, &Camera),
        (i, j): (usize, usize),
        inliers: Vec<Match>,
        fundamental: Matrix3<f64>,
    ) -> (Vec<Match>, Option<Matrix3<f64>>) {
        let (f1, f2) = (&self.features[i], &self.features[j]);
        let guided = match_guided(
            &f1.keypoints,
            &f1.descriptors,
            &f2.keypoints,
            &f2.descriptors,
            (&fundamental, self.options.verify.ransac.max_error),
            pair_of(&self.same, i, j),
            &self.options.matching,
        );
        if guided.len() > inliers.len() {
            let (k1, k2) = (&self.points[i], &self.points[j]);
            let again = verify_pair(c1, k1, c2, k2, &guided, &self.options.verify);
            if again.model != TwoViewModel::Degenerate && again.inliers.len() > inliers.len() {
                let f = epipolar_fundamental(&again);
                return (again.inliers, f);
            }
        }
        (inliers, Some(fundamental))
    }
}

/// Guided re-matching of verified pairs (the guided round of [`map_views`]): [`Guide::rematch`] along each
/// pair's fundamental matrix, which gives what [`verify_matches`] with [`GuidedMatching::Always`] gives
/// without matching and verifying every putative pair again. Pairs without one keep their matches.
pub fn guided_rematch(
    cameras: &BTreeMap<CameraId, Camera>,
    camera_of: &[CameraId],
    features: &[Features],
    verified: &[VerifiedPair],
    options: &SparseOptions,
    progress: &Progress,
) -> Vec<VerifiedPair> {
    let kps: Vec<Vec<Point2<f64>>> = features.iter().map(points).collect();
    let guide = Guide::new(features, &kps, options);
    let task = progress.stage("verify (guided)", verified.len());
    verified
        .par_iter()
        .map(|v| {
            task.inc();
            let p = &v.matches;
            let (i, j) = (p.view1 as usize - 1, p.view2 as usize - 1);
            let cams = cameras.get(&camera_of[i]).zip(cameras.get(&camera_of[j]));
            let (Some(cams), Some(f)) = (cams, v.fundamental) else {
                return v.clone();
            };
            let (matches, fundamental) = guide.rematch(cams, (i, j), p.matches.clone(), f);
            VerifiedPair {
                matches: PairMatches {
                    view1: p.view1,
                    view2: p.view2,
                    matches,
                },
                fundamental,
            }
        })
        .collect()
}

/// Colour of each keypoint, sampled from the image.
fn keypoint_colors(image: &ImageF32, f: &Features) -> Vec<[u8; 3]> {
    f.keypoints
        .iter()
        .map(|k| {
            let c = |ch: u32| {
                let v = image
                    .sample_bilinear(
                        f64::from(k.x) - 0.5,
                        f64::from(k.y) - 0.5,
                        ch.min(image.channels - 1),
                    )
                    .unwrap_or(0.5);
                (v.clamp(0.0, 1.0) * 255.0).round() as u8
            };
            [c(0), c(1), c(2)]
        })
        .collect()
}

/// The matches of verified pairs.
pub fn matches_of(verified: &[VerifiedPair]) -> Vec<PairMatches> {
    verified.iter().map(|v| v.matches.clone()).collect()
}

/// The mapper input for these images, features and verified matches (view ids are indices + 1).
pub fn mapper_input(
    images: &[WorkingImage],
    cameras: &BTreeMap<CameraId, Camera>,
    features: &[Features],
    verified: Vec<PairMatches>,
) -> MapperInput {
    MapperInput {
        cameras: cameras.clone(),
        views: images
            .iter()
            .zip(features)
            .enumerate()
            .map(|(i, (im, f))| {
                (
                    i as ViewId + 1,
                    MapperView {
                        name: im.name.clone(),
                        camera_id: im.camera_id,
                        keypoints: points(f),
                        colors: keypoint_colors(&im.rgb, f),
                    },
                )
            })
            .collect(),
        pairs: verified,
    }
}

/// An unregistered view calls for another mapping round only with a verified pair of at least this many
/// inliers (see [`needs_another_round`]).
const RERUN_MIN_PAIR_INLIERS: usize = 100;

/// A camera's focal length moved by more than this fraction in self-calibration triggers a second mapping
/// from the refined intrinsics (see [`map_views`]).
const SELF_CALIBRATION_RERUN_FRACTION: f64 = 0.01;

/// What [`map_views`] ran beyond the first mapping and kept (the model is from that round).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Rematch {
    /// Matched again with the simulated tilt ([`SparseOptions::tilt_when_unregistered`]; this model
    /// replaces any guided one).
    pub tilted: bool,
    /// Matched again along the verified epipolar geometry ([`GuidedMatching::WhenUnregistered`]).
    pub guided: bool,
}

/// What SfM's further matching rounds gave the model [`map_views`] kept, for the workspace to record with
/// the matching it belongs to (empty when the first round's model was kept).
#[derive(Clone, Debug, Default)]
pub struct FurtherRounds {
    /// The verified pairs of the kept round (guided or tilted).
    pub verified: Option<Vec<VerifiedPair>>,
    /// The features with the simulated tilt, when the kept round used them.
    pub features: Option<Vec<Features>>,
    /// Seconds spent matching in the further rounds (whether their model was kept or not).
    pub matching_seconds: f64,
}

/// A model explaining less of its verified matches than this calls for another round (see
/// [`explained_fraction`]).
const MIN_EXPLAINED_FRACTION: f64 = 0.5;

/// The fraction of the keypoints in verified matches that the model observes. Where coherent false matches
/// (repeated texture) built the model, most true matches fit nowhere: 0.14–0.32 on the orbits of 10–14
/// views whose first mapping went wrong (the 14-view one registered 14/14 at a 32° median), 0.73–0.92 on
/// the correct models of the orbits, room walks and facade (`examples/bench_sparse`, 2026-12-18).
fn explained_fraction(report: &SparseReport, pairs: &[PairMatches]) -> f64 {
    let matched: std::collections::HashSet<(ViewId, u32)> = pairs
        .iter()
        .flat_map(|p| {
            p.matches
                .iter()
                .flat_map(|m| [(p.view1, m.idx1), (p.view2, m.idx2)])
        })
        .collect();
    let observed: usize = report
        .reconstruction
        .points
        .values()
        .map(|p| p.track.len())
        .sum();
    observed as f64 / matched.len().max(1) as f64
}

/// Whether the model calls for another round: some unregistered view clearly overlaps the others (a
/// verified pair of at least 100 inliers; an unrelated photo added to the example set gets at most 69
/// spurious verified inliers, the unregistered orbit-12 views 152-373), or the model explains less than
/// [`MIN_EXPLAINED_FRACTION`] of its verified matches.
fn needs_another_round(report: &SparseReport, pairs: &[PairMatches]) -> bool {
    let overlapping = report.unregistered.iter().any(|v| {
        pairs
            .iter()
            .any(|p| (p.view1 == *v || p.view2 == *v) && p.matches.len() >= RERUN_MIN_PAIR_INLIERS)
    });
    overlapping || explained_fraction(report, pairs) < MIN_EXPLAINED_FRACTION
}

/// Whether a round's model `(report, pairs)` is better than the kept one: more registered views, or as
/// many and a larger explained fraction.
fn better(
    (report, pairs): (&SparseReport, &[PairMatches]),
    (kept, kept_pairs): (&SparseReport, &[PairMatches]),
) -> bool {
    let (n, k) = (
        report.reconstruction.num_registered(),
        kept.reconstruction.num_registered(),
    );
    n > k || (n == k && explained_fraction(report, pairs) > explained_fraction(kept, kept_pairs))
}

/// Every image's features with the simulated view of `tilt` appended ([`sfm_features::simulate_tilt`]);
/// `None` if an image fails (it did not before, so only on a backend failure, which is logged).
fn with_simulated_tilt(
    images: &[WorkingImage],
    features: &[Features],
    tilt: f32,
    options: &FeatureOptions,
    progress: &Progress,
) -> Option<Vec<Features>> {
    let task = progress.stage("features (tilted)", images.len());
    images
        .par_iter()
        .zip(features)
        .map(|(im, f)| {
            let mut out = f.clone();
            let simulated = simulate_tilt(&im.rgb, tilt, options)
                .map_err(|e| tracing::warn!("{}: simulated tilt: {e}", im.name))
                .ok()?;
            append(&mut out, simulated);
            task.inc();
            Some(out)
        })
        .collect()
}

/// The incremental mapper on the verified matches, then, while the model leaves views unregistered that
/// clearly overlap the others or explains too little of the verified matches ([`needs_another_round`]),
/// once more on each of these, keeping a round's model when it is [`better`]:
/// - with [`GuidedMatching::WhenUnregistered`], every pair re-verified with guided matching (the 12-view
///   orbit, 30° apart, goes from 8/12 views at a 36° median error to 12/12 at 0.07°);
/// - with [`SparseOptions::tilt_when_unregistered`], every image also described with the simulated tilt,
///   matched and verified again (the 10-view orbit, 36° apart, goes from 4/10 views at a 7.4° median
///   error to 10/10 at 0.07°). It comes second because it costs more: matching twice the keypoints;
/// - when the intrinsics are refined and a focal length moved by more than 1 %, once more from the refined
///   cameras (kept if it registers at least as many views): the early registrations, made with the prior
///   focal length (1.2 x width), are then made with nearly the right one. On the 12-view orbit with unknown
///   focal length this turns 12/12 views at a 9.3° median error (one view 125° off) into 12/12 at 0.07°.
///
/// Returns the report and which further rounds its model is from.
pub fn map_views(
    images: &[WorkingImage],
    cameras: &BTreeMap<CameraId, Camera>,
    features: &[Features],
    verified: Vec<VerifiedPair>,
    options: &SparseOptions,
    progress: &Progress,
) -> (SparseReport, Rematch, FurtherRounds) {
    let map = |cameras: &BTreeMap<CameraId, Camera>,
               features: &[Features],
               pairs: Vec<PairMatches>,
               label: &'static str| {
        let task = progress.stage(label, images.len());
        let input = mapper_input(images, cameras, features, pairs);
        let report = match options.mapper_kind {
            sfm_init::MapperKind::Incremental => reconstruct_sparse(&input, &options.mapper),
            sfm_init::MapperKind::Global => sfm_init::reconstruct_global(&input, &options.mapper),
        };
        task.set(report.reconstruction.num_registered());
        (report, input.pairs)
    };
    let camera_of: Vec<CameraId> = images.iter().map(|i| i.camera_id).collect();
    let (mut report, mut pairs) = map(cameras, features, matches_of(&verified), "init");
    let mut rematch = Rematch::default();
    let mut further = FurtherRounds::default();
    if options.guided_matching == GuidedMatching::WhenUnregistered
        && needs_another_round(&report, &pairs)
    {
        tracing::info!(
            "{} of {} views unregistered, {:.0} % of the verified keypoints explained: matching again \
             along the verified epipolar geometry",
            report.unregistered.len(),
            images.len(),
            100.0 * explained_fraction(&report, &pairs)
        );
        let t = std::time::Instant::now();
        let rematched = guided_rematch(cameras, &camera_of, features, &verified, options, progress);
        further.matching_seconds += t.elapsed().as_secs_f64();
        let (second, second_pairs) =
            map(cameras, features, matches_of(&rematched), "init (guided)");
        if better((&second, &second_pairs), (&report, &pairs)) {
            (report, pairs) = (second, second_pairs);
            rematch.guided = true;
            further.verified = Some(rematched);
        }
    }
    // The features the kept model is from.
    let mut tilted_features: Option<Vec<Features>> = None;
    if let (Some(t), None) = (
        options.tilt_when_unregistered,
        options.features.horizontal_tilt,
    ) {
        if needs_another_round(&report, &pairs) {
            tracing::info!(
                "{} of {} views unregistered, {:.0} % of the verified keypoints explained: matching \
                 again with a simulated tilt of {t}",
                report.unregistered.len(),
                images.len(),
                100.0 * explained_fraction(&report, &pairs)
            );
            let tilted = SparseOptions {
                features: FeatureOptions {
                    horizontal_tilt: Some(t),
                    ..options.features
                },
                ..*options
            };
            let started = std::time::Instant::now();
            if let Some(extended) =
                with_simulated_tilt(images, features, t, &options.features, progress)
            {
                let putative = match_features(&extended, &tilted, progress);
                let rematched =
                    verify_matches(cameras, &camera_of, &extended, &putative, &tilted, progress);
                further.matching_seconds += started.elapsed().as_secs_f64();
                let (third, third_pairs) =
                    map(cameras, &extended, matches_of(&rematched), "init (tilted)");
                if better((&third, &third_pairs), (&report, &pairs)) {
                    (report, pairs) = (third, third_pairs);
                    tilted_features = Some(extended);
                    further.verified = Some(rematched);
                    rematch = Rematch {
                        tilted: true,
                        guided: false,
                    };
                }
            }
        }
    }
    let features = tilted_features.as_deref().unwrap_or(features);
    let refined = &report.reconstruction.cameras;
    let moved = cameras.iter().any(|(id, c)| {
        refined.get(id).is_some_and(|r| {
            let (f0, f1) = (c.focal_lengths().0, r.focal_lengths().0);
            (f1 - f0).abs() > SELF_CALIBRATION_RERUN_FRACTION * f0
        })
    });
    if options.mapper.refine_intrinsics.focal_length && moved {
        tracing::info!("mapping again from the self-calibrated focal length");
        let start: BTreeMap<CameraId, Camera> = cameras
            .iter()
            .map(|(id, c)| (*id, refined.get(id).copied().unwrap_or(*c)))
            .collect();
        let (second, _) = map(&start, features, pairs, "init (calibrated)");
        if second.reconstruction.num_registered() >= report.reconstruction.num_registered() {
            report = second;
        }
    }
    further.features = tilted_features;
    (report, rematch, further)
}

/// A camera's focal length estimated before mapping ([`self_calibrate`]).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FocalLengthEstimate {
    /// The camera.
    pub camera_id: CameraId,
    /// Its focal length before, pixels (the prior).
    pub prior_px: f64,
    /// The estimate from its pairs' fundamental matrices, pixels; `None` when they leave it unobservable
    /// (the prior is kept and bundle adjustment refines it).
    pub estimate_px: Option<f64>,
    /// Pairs of the camera's images with a fundamental matrix.
    pub pairs: usize,
    /// Of those, the pairs whose curve voted for a focal length, and the ones that agreed with the estimate
    /// (0 without an estimate).
    #[serde(default)]
    pub voting_pairs: usize,
    /// See `voting_pairs`.
    #[serde(default)]
    pub agreeing_pairs: usize,
}

/// Self-calibration before mapping: the focal length of each camera in `uncalibrated` from the fundamental
/// matrices of the verified pairs between two of its images ([`sfm_init::estimate_focal_length`]),
/// replacing the prior where the pairs determine it. Returns the cameras to map from and what was found.
pub fn self_calibrate(
    cameras: &BTreeMap<CameraId, Camera>,
    camera_of: &[CameraId],
    verified: &[VerifiedPair],
    uncalibrated: &[CameraId],
) -> (BTreeMap<CameraId, Camera>, Vec<FocalLengthEstimate>) {
    let mut out = cameras.clone();
    let mut found = Vec::new();
    for &id in uncalibrated {
        let Some(camera) = cameras.get(&id) else {
            continue;
        };
        let camera_of_view = |v: ViewId| {
            (v as usize)
                .checked_sub(1)
                .and_then(|i| camera_of.get(i))
                .copied()
        };
        let pairs: Vec<PairFundamental> = verified
            .iter()
            .filter(|p| {
                camera_of_view(p.matches.view1) == Some(id)
                    && camera_of_view(p.matches.view2) == Some(id)
            })
            .filter_map(|p| {
                p.fundamental.map(|fundamental| PairFundamental {
                    fundamental,
                    weight: p.matches.matches.len() as f64,
                })
            })
            .collect();
        let (cx, cy) = camera.principal_point();
        let (w, h) = camera.size();
        let estimate = estimate_focal_length(
            &pairs,
            Point2::new(cx, cy),
            f64::from(w.max(h)),
            &FocalEstimateOptions::default(),
        );
        let prior = camera.focal_lengths().0;
        if let Some(e) = estimate {
            tracing::info!(
                "camera {id}: focal length {:.1} px from {} agreeing of {} voting pairs' fundamental \
                 matrices (prior {prior:.1} px)",
                e.focal_px,
                e.pairs,
                e.voting_pairs
            );
            out.insert(id, camera.with_focal_length(e.focal_px));
        } else {
            tracing::info!(
                "camera {id}: the pairs leave the focal length unobservable (too few pairs with a clear \
                 minimum, or their votes disagree: pure translation, one point in view); mapping from the \
                 prior {prior:.1} px"
            );
        }
        found.push(FocalLengthEstimate {
            camera_id: id,
            prior_px: prior,
            estimate_px: estimate.map(|e| e.focal_px),
            pairs: pairs.len(),
            voting_pairs: estimate.map_or(0, |e| e.voting_pairs),
            agreeing_pairs: estimate.map_or(0, |e| e.pairs),
        });
    }
    (out, found)
}

/// Runs features, matching, verification and mapping ([`map_views`]) on `images`; returns the report and
/// which further rounds its model is from.
///
/// # Errors
/// As [`extract_features`].
pub fn sparse_from_images(
    images: &[WorkingImage],
    cameras: &BTreeMap<CameraId, Camera>,
    options: &SparseOptions,
    progress: &Progress,
) -> crate::Result<(SparseReport, Rematch)> {
    let features = extract_features(images, &options.features, progress)?;
    let putative = match_features(&features, options, progress);
    let camera_of: Vec<CameraId> = images.iter().map(|i| i.camera_id).collect();
    let verified = verify_matches(cameras, &camera_of, &features, &putative, options, progress);
    let (report, rematch, _) = map_views(images, cameras, &features, verified, options, progress);
    Ok((report, rematch))
}

#[cfg(test)]
mod tests {

    #[test]
    fn a_mask_drops_the_keypoints_and_descriptors_it_ignores() {
        let features = Features {
            keypoints: [1.0f32, 5.0, 7.0]
                .iter()
                .map(|&x| sfm_core::Keypoint {
                    x,
                    y: 1.0,
                    scale: 1.0,
                    orientation: 0.0,
                })
                .collect(),
            descriptors: sfm_core::Descriptors::new(2, vec![1, 1, 5, 5, 7, 7]).unwrap(),
        };
        // Keeps x >= 4 of an 8x2 image; the features are of a 16x4 copy (x 1, 5, 7 map to 0.5, 2.5, 3.5).
        let mask = sfm_core::Mask {
            width: 8,
            height: 2,
            keep: (0..16).map(|i| i % 8 >= 4).collect(),
        };
        let kept = masked(features.clone(), &mask, (8, 2));
        assert_eq!(kept.keypoints.len(), 2);
        assert_eq!(kept.descriptors.data, vec![5, 5, 7, 7]);
        let kept = masked(features, &mask, (16, 4));
        assert!(kept.keypoints.is_empty() && kept.descriptors.data.is_empty());
    }

    use super::*;
    use sfm_core::{Match, Point3D, Reconstruction, TrackElement};

    fn report(tracks: &[&[(ViewId, u32)]], unregistered: &[ViewId]) -> SparseReport {
        let mut reconstruction = Reconstruction::default();
        for (i, t) in tracks.iter().enumerate() {
            reconstruction.points.insert(
                i as u64 + 1,
                Point3D {
                    position: nalgebra::Vector3::zeros(),
                    color: [0; 3],
                    error_px: 0.5,
                    track: t
                        .iter()
                        .map(|&(view_id, observation_idx)| TrackElement {
                            view_id,
                            observation_idx,
                        })
                        .collect(),
                },
            );
        }
        SparseReport {
            reconstruction,
            unregistered: unregistered.to_vec(),
            initial_pair: None,
            registration_order: Vec::new(),
            num_global_ba: 0,
            num_local_ba: 0,
        }
    }

    fn pair(view1: ViewId, view2: ViewId, n: u32) -> PairMatches {
        PairMatches {
            view1,
            view2,
            matches: (0..n).map(|i| Match { idx1: i, idx2: i }).collect(),
        }
    }

    #[test]
    fn a_model_that_explains_too_little_asks_for_another_round() {
        // 120 matches between views 1 and 2: 240 keypoints.
        let pairs = [pair(1, 2, 120)];
        let tracks: Vec<Vec<(ViewId, u32)>> = (0..70).map(|i| vec![(1, i), (2, i)]).collect();
        let refs: Vec<&[(ViewId, u32)]> = tracks.iter().map(|t| t.as_slice()).collect();
        let good = report(&refs, &[]);
        assert!((explained_fraction(&good, &pairs) - 140.0 / 240.0).abs() < 1e-12);
        assert!(!needs_another_round(&good, &pairs));
        let poor = report(&refs[..50], &[]);
        assert!(needs_another_round(&poor, &pairs), "100 of 240 observed");
        assert!(better((&good, &pairs), (&poor, &pairs)));
        assert!(!better((&poor, &pairs), (&good, &pairs)));
        // An unregistered view with a pair of 100 inliers asks too; with 99 (a spurious photo) not.
        let with_third = [pair(1, 2, 120), pair(2, 3, 100)];
        let tracks3: Vec<Vec<(ViewId, u32)>> = (0..120).map(|i| vec![(1, i), (2, i)]).collect();
        let refs3: Vec<&[(ViewId, u32)]> = tracks3.iter().map(|t| t.as_slice()).collect();
        assert!(needs_another_round(&report(&refs3, &[3]), &with_third));
        let spurious = [pair(1, 2, 120), pair(2, 3, 99)];
        assert!(!needs_another_round(&report(&refs3, &[3]), &spurious));
    }
}
