//! A global mapper after GLOMAP (Pan et al., ECCV 2024): every verified pair's relative pose (the
//! essential matrix of its matches under the current intrinsics), every view's rotation at once
//! ([`crate::rotation_averaging`]), then every camera centre and point at once from the tracks' rays
//! ([`crate::global_positioning`]), then the tracks triangulated at those poses and bundle adjustment
//! with the poses free — the mapper's known-poses mode ([`crate::triangulate_known_poses`]).
//!
//! Where a pair's matches lie on one plane (a floor, a façade, the ground under a drone) its essential
//! matrix is one of two poses that explain them equally; the homography's other pose goes in as the
//! alternative and the loops of three pairs choose ([`crate::rotation_averaging::resolve_by_loops`]).
//!
//! `sfm --mapper global`; not the default: docs/benchmarks.md ("The global mapper") compares it with the
//! incremental mapper on the photoreal scenes.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Point2, Rotation3, Vector3};
use rayon::prelude::*;
use sfm_core::{PairMatches, Rigid3, ViewId};

use crate::essential::EssentialSolver;
use crate::global_positioning::{position_globally, TrackRay};
use crate::homography::HomographyEstimator;
use crate::homography_pose::poses_from_homography;
use crate::mapper::{triangulate_known_poses, MapperInput, MapperOptions, SparseReport};
use crate::ransac::{ransac, required_iterations, RansacOptions};
use crate::relative_pose::{estimate_relative_pose, inlier_correspondences, refine_relative_pose};
use crate::rotation_averaging::{average_rotations, RelativeRotation, RotationAveragingOptions};
use crate::tracks::build_tracks;

/// Which mapper builds the sparse model.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MapperKind {
    /// Incremental ([`crate::reconstruct_sparse`]; default).
    #[default]
    Incremental,
    /// Global ([`reconstruct_global`]).
    Global,
}

/// Pairs with fewer essential-matrix inliers than this do not enter the averaging. Chosen on the
/// photoreal tuning half: at GLOMAP's 30 two views of the drone survey kept only planar pairs that no loop
/// of three pairs checked, and took the wrong pose of one (median rotation error 1.04° against 0.15°).
const MIN_PAIR_INLIERS: usize = 20;

/// A homography with at least this fraction of the essential matrix's inliers makes a pair planar (as
/// verification's default, [`crate::VerifyOptions::max_h_inlier_ratio`]).
const PLANAR_INLIER_RATIO: f64 = 0.8;

/// Pairs whose relative rotation is further than this from the averaged rotations do not give tracks to
/// global positioning, degrees (GLOMAP's `max_rotation_error`).
const MAX_ROTATION_RESIDUAL_DEG: f64 = 10.0;

/// Two candidates closer than this are one, degrees.
const DISTINCT_CANDIDATES_DEG: f64 = 1.0;

/// Levenberg-Marquardt iterations that refine a plane's alternative pose.
const REFINE_ITERATIONS: usize = 20;

/// A verified pair's relative pose candidates, `cam2_from_cam1` with unit translation (zero for a pure
/// rotation): the essential matrix's decomposition, then, for a plane, the other of its two (see
/// [`crate::homography_pose`]).
#[derive(Clone, Debug)]
struct PairPoses {
    view1: ViewId,
    view2: ViewId,
    poses: Vec<Rigid3>,
    inliers: usize,
}

/// Runs global SfM on `input`: the views that the pairs connect (the largest connected set) are
/// registered, the others reported unregistered. Geometric failure (no usable pair) is a report with no
/// registered view.
pub fn reconstruct_global(input: &MapperInput, options: &MapperOptions) -> SparseReport {
    let poses = global_poses(input, &relative_poses(input, options)).unwrap_or_default();
    triangulate_known_poses(input, &poses, true, options)
}

/// Every view's `cam_from_world` from the pairs' relative poses: rotations averaged over the largest
/// connected set, then the centres by global positioning from the tracks of the pairs whose rotation
/// agrees with the average.
fn global_poses(input: &MapperInput, relative: &[PairPoses]) -> Option<BTreeMap<ViewId, Rigid3>> {
    let edges: Vec<(ViewId, ViewId)> = relative.iter().map(|p| (p.view1, p.view2)).collect();
    let views = largest_component(&edges);
    let index: BTreeMap<ViewId, usize> = views.iter().enumerate().map(|(i, &v)| (v, i)).collect();
    let usable: Vec<&PairPoses> = relative
        .iter()
        .filter(|p| index.contains_key(&p.view1) && index.contains_key(&p.view2))
        .collect();
    let pairs: Vec<RelativeRotation> = usable
        .iter()
        .map(|p| RelativeRotation {
            i: index[&p.view1],
            j: index[&p.view2],
            rotation: p.poses[0].rotation.to_rotation_matrix(),
            alternative: p.poses.get(1).map(|q| q.rotation.to_rotation_matrix()),
            weight: p.inliers as f64,
        })
        .collect();
    let rotations = average_rotations(views.len(), &pairs, &RotationAveragingOptions::default())?;
    // The pairs whose chosen candidate agrees with the average; their matches make the tracks.
    let kept: std::collections::BTreeSet<(ViewId, ViewId)> = usable
        .iter()
        .zip(&pairs)
        .filter(|(_, r)| r.nearest(&rotations).1.to_degrees() <= MAX_ROTATION_RESIDUAL_DEG)
        .map(|(p, _)| (p.view1, p.view2))
        .collect();
    let rotation_of = |v: &ViewId| rotations[index[v]];
    let (placed, centres) = centres_from_tracks(input, &kept, &rotation_of)?;
    let placed_rotations: Vec<Rotation3<f64>> = placed.iter().map(rotation_of).collect();
    Some(poses_from(&placed, &placed_rotations, &centres))
}

/// Rays of one track that global positioning uses at most.
const MAX_RAYS_PER_TRACK: usize = 12;

/// Tracks per view that global positioning uses at most, the longest first.
const MAX_TRACKS_PER_VIEW: usize = 300;

/// The centres of the largest set of views that the tracks of the `kept` pairs' matches connect, from
/// global positioning ([`position_globally`]) with each view's rotation from `rotation_of`. A track
/// enters while one of its views has fewer than [`MAX_TRACKS_PER_VIEW`].
fn centres_from_tracks(
    input: &MapperInput,
    kept: &std::collections::BTreeSet<(ViewId, ViewId)>,
    rotation_of: &dyn Fn(&ViewId) -> Rotation3<f64>,
) -> Option<(Vec<ViewId>, Vec<Vector3<f64>>)> {
    let ray = |view: ViewId, idx: u32| -> Option<Vector3<f64>> {
        let v = input.views.get(&view)?;
        let camera = input.cameras.get(&v.camera_id)?;
        let x = camera.cam_from_img(*v.keypoints.get(idx as usize)?);
        Some((rotation_of(&view).inverse() * Vector3::new(x.x, x.y, 1.0)).normalize())
    };
    let pairs: Vec<PairMatches> = input
        .pairs
        .iter()
        .filter(|p| kept.contains(&(p.view1, p.view2)))
        .cloned()
        .collect();
    let mut used: BTreeMap<ViewId, usize> = BTreeMap::new();
    let mut tracks: Vec<Vec<(ViewId, Vector3<f64>)>> = Vec::new();
    for track in build_tracks(&pairs, 2) {
        let all: Vec<(ViewId, Vector3<f64>)> = track
            .iter()
            .filter_map(|e| Some((e.view_id, ray(e.view_id, e.observation_idx)?)))
            .collect();
        // A long track's point is fixed by a few of its rays: keep evenly spread ones.
        let rays: Vec<(ViewId, Vector3<f64>)> = all
            .iter()
            .step_by(all.len().div_ceil(MAX_RAYS_PER_TRACK).max(1))
            .copied()
            .collect();
        if rays.len() < 2
            || rays
                .iter()
                .all(|(v, _)| used.get(v).copied().unwrap_or(0) >= MAX_TRACKS_PER_VIEW)
        {
            continue;
        }
        for (v, _) in &rays {
            *used.entry(*v).or_insert(0) += 1;
        }
        tracks.push(rays);
    }
    let links: Vec<(ViewId, ViewId)> = tracks
        .iter()
        .flat_map(|t| t.windows(2).map(|w| (w[0].0, w[1].0)))
        .collect();
    let placed = largest_component(&links);
    let local: BTreeMap<ViewId, usize> = placed.iter().enumerate().map(|(i, &v)| (v, i)).collect();
    let mut rays = Vec::new();
    let mut num_points = 0;
    for track in &tracks {
        let inside: Vec<TrackRay> = track
            .iter()
            .filter_map(|(v, direction)| {
                Some(TrackRay {
                    view: *local.get(v)?,
                    point: num_points,
                    direction: *direction,
                })
            })
            .collect();
        if inside.len() >= 2 {
            rays.extend(inside);
            num_points += 1;
        }
    }
    let positions = position_globally(placed.len(), num_points, &rays)?;
    Some((placed, positions.centres))
}

/// `cam_from_world` of each view from its rotation and centre.
fn poses_from(
    views: &[ViewId],
    rotations: &[Rotation3<f64>],
    centres: &[nalgebra::Vector3<f64>],
) -> BTreeMap<ViewId, Rigid3> {
    views
        .iter()
        .zip(rotations.iter().zip(centres))
        .map(|(&v, (r, c))| {
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(r);
            (v, Rigid3::new(q, -(q * c)))
        })
        .collect()
}

/// Each pair's relative pose candidates, where the essential matrix has at least [`MIN_PAIR_INLIERS`]:
/// its decomposition, and, where a homography explains [`PLANAR_INLIER_RATIO`] of as many matches, the
/// homography's pose furthest from it (refined on the essential matrix's inliers).
fn relative_poses(input: &MapperInput, options: &MapperOptions) -> Vec<PairPoses> {
    let normalized = |view: ViewId, idx: u32| -> Option<Point2<f64>> {
        let v = input.views.get(&view)?;
        let camera = input.cameras.get(&v.camera_id)?;
        Some(Point2::from(
            camera.cam_from_img(*v.keypoints.get(idx as usize)?),
        ))
    };
    let focal = |view: ViewId| {
        input
            .views
            .get(&view)
            .and_then(|v| input.cameras.get(&v.camera_id))
            .map_or(1.0, |c| c.focal_lengths().0)
    };
    input
        .pairs
        .par_iter()
        .filter_map(|p| {
            let (x1, x2): (Vec<Point2<f64>>, Vec<Point2<f64>>) = p
                .matches
                .iter()
                .filter_map(|m| Some((normalized(p.view1, m.idx1)?, normalized(p.view2, m.idx2)?)))
                .unzip();
            if x1.len() < MIN_PAIR_INLIERS {
                return None;
            }
            let scale = 0.5 * (focal(p.view1) + focal(p.view2));
            let ransac_options = RansacOptions {
                max_error: options.max_reproj_error_px,
                seed: options.seed ^ (u64::from(p.view1) << 32 | u64::from(p.view2)),
                ..Default::default()
            };
            let (pose, in1, in2) = estimate_relative_pose(
                &x1,
                &x2,
                scale,
                EssentialSolver::FivePoint,
                &ransac_options,
            )?;
            if in1.len() < MIN_PAIR_INLIERS {
                return None;
            }
            // On a plane the essential matrix's pose is one of the homography's two: the other, refined
            // on the same inliers, is the alternative.
            let alternative = plane_poses(&x1, &x2, scale, in1.len(), &ransac_options)
                .into_iter()
                .map(|q| (q.rotation_angle_deg_to(&pose), q))
                .filter(|(angle, _)| *angle > DISTINCT_CANDIDATES_DEG)
                .max_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(_, q)| refine_relative_pose(&q, &in1, &in2, REFINE_ITERATIONS));
            Some(PairPoses {
                view1: p.view1,
                view2: p.view2,
                poses: std::iter::once(pose).chain(alternative).collect(),
                inliers: in1.len(),
            })
        })
        .collect()
}

/// The poses of the plane's homography (unit translation; at most two), when one explains at least
/// [`PLANAR_INLIER_RATIO`] of `essential_inliers` among the normalised correspondences; empty otherwise.
/// The homography is fitted on the points scaled by `pixel_scale`, so that its threshold is in pixels.
fn plane_poses(
    x1: &[Point2<f64>],
    x2: &[Point2<f64>],
    pixel_scale: f64,
    essential_inliers: usize,
    ransac_options: &RansacOptions,
) -> Vec<Rigid3> {
    let scaled =
        |x: &[Point2<f64>]| -> Vec<Point2<f64>> { x.iter().map(|p| p * pixel_scale).collect() };
    let (s1, s2) = (scaled(x1), scaled(x2));
    // Search only as long as a homography with the planar fraction of inliers takes to find (in a
    // general scene none has it, and an uncapped search runs to `max_iterations`), as verification does.
    let ratio = PLANAR_INLIER_RATIO * essential_inliers as f64 / x1.len().max(1) as f64;
    let capped = RansacOptions {
        max_iterations: required_iterations(ratio, 4, ransac_options.confidence)
            .clamp(ransac_options.min_iterations, ransac_options.max_iterations),
        ..*ransac_options
    };
    let report = ransac(&HomographyEstimator { x1: &s1, x2: &s2 }, &capped);
    let Some(model) = report.model else {
        return Vec::new();
    };
    if (report.num_inliers as f64) < PLANAR_INLIER_RATIO * essential_inliers as f64 {
        return Vec::new();
    }
    let unscale = Matrix3::from_diagonal(&Vector3::new(pixel_scale, pixel_scale, 1.0));
    let h = unscale.try_inverse().unwrap_or_else(Matrix3::identity) * model.h * unscale;
    let (in1, in2) = inlier_correspondences(x1, x2, &report.inliers);
    poses_from_homography(&h, &in1, &in2)
        .into_iter()
        .take(2)
        .map(|p| {
            let t = p.cam2_from_cam1.translation;
            let unit = if t.norm() > 1e-12 { t.normalize() } else { t };
            Rigid3::new(p.cam2_from_cam1.rotation, unit)
        })
        .collect()
}

/// The views of the largest set the pairs connect, in id order.
fn largest_component(pairs: &[(ViewId, ViewId)]) -> Vec<ViewId> {
    let mut adjacent: BTreeMap<ViewId, Vec<ViewId>> = BTreeMap::new();
    for (a, b) in pairs {
        adjacent.entry(*a).or_default().push(*b);
        adjacent.entry(*b).or_default().push(*a);
    }
    let mut seen = std::collections::BTreeSet::new();
    let mut best: Vec<ViewId> = Vec::new();
    for &start in adjacent.keys() {
        if seen.contains(&start) {
            continue;
        }
        let mut component = vec![start];
        seen.insert(start);
        let mut k = 0;
        while k < component.len() {
            for &n in &adjacent[&component[k]] {
                if seen.insert(n) {
                    component.push(n);
                }
            }
            k += 1;
        }
        if component.len() > best.len() {
            best = component;
        }
    }
    best.sort_unstable();
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapper::tests::input_from;
    use sfm_core::alignment::{max, median, pose_errors};
    use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};

    #[test]
    fn a_point_scene_with_outliers_is_reconstructed_globally() {
        let scene = generate_point_scene(&PointSceneOptions {
            num_views: 12,
            outlier_ratio: 0.2,
            seed: 4,
            ..Default::default()
        });
        let input = input_from(&scene);
        let report = reconstruct_global(&input, &MapperOptions::default());
        assert_eq!(report.reconstruction.num_registered(), 12);
        let e = pose_errors(&report.reconstruction, &scene.ground_truth);
        let (rot, trans) = (median(&e.rotation_deg), max(&e.pair_translation_deg));
        eprintln!("rotation median {rot:.4}°, pair translation direction max {trans:.4}°");
        assert!(rot < 0.1 && trans < 1.0, "{rot} {trans}");
    }

    #[test]
    fn a_planar_scene_is_reconstructed_globally() {
        // Every point on one plane: each pair's essential matrix is one of two poses that explain its
        // matches equally; the homography's other pose and the loops through the pairs choose.
        let scene = generate_point_scene(&PointSceneOptions {
            num_views: 12,
            depth_extent: 0.0,
            arc_deg: 70.0,
            outlier_ratio: 0.1,
            seed: 7,
            ..Default::default()
        });
        let input = input_from(&scene);
        let relative = relative_poses(&input, &MapperOptions::default());
        let ambiguous = relative.iter().filter(|p| p.poses.len() == 2).count();
        let report = reconstruct_global(&input, &MapperOptions::default());
        assert_eq!(report.reconstruction.num_registered(), 12);
        let e = pose_errors(&report.reconstruction, &scene.ground_truth);
        let (rot, trans) = (median(&e.rotation_deg), median(&e.pair_translation_deg));
        eprintln!(
            "{ambiguous} of {} pairs ambiguous; rotation median {rot:.4}°, pair translation direction \
             median {trans:.4}°",
            relative.len()
        );
        assert!(
            ambiguous * 2 > relative.len(),
            "{ambiguous} of {}",
            relative.len()
        );
        assert!(rot < 0.1 && trans < 1.0, "{rot} {trans}");
    }
}
