//! Photos to sparse poses: SIFT features per image, putative matching of the selected pairs, geometric
//! verification with one round of guided matching (COLMAP's `guided_matching`), and the incremental mapper.
//! Each step is a function over plain types so the pipeline, the stage subcommands and the benchmarks share
//! them.

use std::collections::BTreeMap;

use nalgebra::Point2;
use rayon::prelude::*;
use sfm_core::{Camera, CameraId, Features, ImageF32, PairMatches, ViewId};
use sfm_features::{
    automatic_pairs, detect_and_describe, match_descriptors, match_guided, AutomaticPairsOptions,
    FeatureOptions, MatchOptions,
};
use sfm_init::{
    reconstruct_sparse, verify_pair, MapperInput, MapperOptions, MapperView, SparseReport,
    TwoViewModel, VerifyOptions,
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
}

/// The working images of loaded photos, with the camera id of each (from [`crate::photos::assign_cameras`]).
pub fn working_images(
    photos: &[crate::photos::Photo],
    camera_of: &[CameraId],
) -> Vec<WorkingImage> {
    photos
        .iter()
        .zip(camera_of)
        .map(|(p, &c)| WorkingImage {
            name: p.name.clone(),
            camera_id: c,
            rgb: p.rgb.clone(),
        })
        .collect()
}

/// Options of the sparse stages.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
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
    /// Re-match each verified pair along its epipolar geometry and verify again (default false, as in
    /// COLMAP: on the 20-view room walk it adds about 10 % inliers and moves the median rotation error from
    /// 0.048 to 0.039 degrees, for three times the verification time; `examples/bench_sparse --guided`).
    pub guided_matching: bool,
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
            let f = detect_and_describe(&im.rgb, options).map_err(|e| crate::Error::Stage {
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
    let task = progress.stage("match", pairs.len());
    pairs
        .par_iter()
        .map(|&(a, b)| {
            let (fa, fb) = (&features[a as usize - 1], &features[b as usize - 1]);
            let m = match_descriptors(&fa.descriptors, &fb.descriptors, &options.matching);
            task.inc();
            PairMatches {
                view1: a,
                view2: b,
                matches: m,
            }
        })
        .collect()
}

fn points(f: &Features) -> Vec<Point2<f64>> {
    f.keypoints
        .iter()
        .map(|k| Point2::new(f64::from(k.x), f64::from(k.y)))
        .collect()
}

/// Geometric verification of every putative pair, with one guided re-matching along the verified epipolar
/// geometry; returns the inlier matches of the pairs that are not degenerate.
pub fn verify_matches(
    cameras: &BTreeMap<CameraId, Camera>,
    camera_of: &[CameraId],
    features: &[Features],
    putative: &[PairMatches],
    options: &SparseOptions,
    progress: &Progress,
) -> Vec<PairMatches> {
    let kps: Vec<Vec<Point2<f64>>> = features.iter().map(points).collect();
    let task = progress.stage("verify", putative.len());
    let verified: Vec<Option<PairMatches>> = putative
        .par_iter()
        .map(|p| {
            task.inc();
            let (i, j) = (p.view1 as usize - 1, p.view2 as usize - 1);
            let (c1, c2) = (cameras.get(&camera_of[i])?, cameras.get(&camera_of[j])?);
            let g = verify_pair(c1, &kps[i], c2, &kps[j], &p.matches, &options.verify);
            if g.model == TwoViewModel::Degenerate {
                return None;
            }
            let mut inliers = g.inliers;
            if let (true, Some(f), TwoViewModel::Calibrated | TwoViewModel::Uncalibrated) =
                (options.guided_matching, g.fundamental, g.model)
            {
                let guided = match_guided(
                    &features[i].keypoints,
                    &features[i].descriptors,
                    &features[j].keypoints,
                    &features[j].descriptors,
                    &f,
                    options.verify.ransac.max_error,
                    &options.matching,
                );
                if guided.len() > inliers.len() {
                    let again = verify_pair(c1, &kps[i], c2, &kps[j], &guided, &options.verify);
                    if again.model != TwoViewModel::Degenerate
                        && again.inliers.len() > inliers.len()
                    {
                        inliers = again.inliers;
                    }
                }
            }
            Some(PairMatches {
                view1: p.view1,
                view2: p.view2,
                matches: inliers,
            })
        })
        .collect();
    verified.into_iter().flatten().collect()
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

/// Runs features, matching, verification and mapping on `images`.
///
/// # Errors
/// As [`extract_features`].
pub fn sparse_from_images(
    images: &[WorkingImage],
    cameras: &BTreeMap<CameraId, Camera>,
    options: &SparseOptions,
    progress: &Progress,
) -> crate::Result<SparseReport> {
    let features = extract_features(images, &options.features, progress)?;
    let putative = match_features(&features, options, progress);
    let camera_of: Vec<CameraId> = images.iter().map(|i| i.camera_id).collect();
    let verified = verify_matches(cameras, &camera_of, &features, &putative, options, progress);
    let input = mapper_input(images, cameras, &features, verified);
    let task = progress.stage("init", images.len());
    let report = reconstruct_sparse(&input, &options.mapper);
    task.set(report.reconstruction.num_registered());
    Ok(report)
}
