//! A global mapper: every verified pair's relative pose (the essential matrix of its matches under the
//! current intrinsics), every view's rotation at once ([`crate::rotation_averaging`]), every camera centre
//! at once ([`crate::translation_averaging`]), then the tracks triangulated at those poses and bundle
//! adjustment with the poses free — the mapper's known-poses mode ([`crate::triangulate_known_poses`]).
//! GLOMAP (Pan et al., ECCV 2024) places points and cameras jointly instead of averaging translations;
//! this is the simpler classical pipeline (as 1DSfM and OpenMVG's global SfM).
//!
//! Not yet in the `sfm` command: measured on four photoreal scenes (2026-12-25, `bench_sparse --global`,
//! known focal length) it matched the incremental mapper on a street walk (0.066° median rotation error
//! against 0.064°) but not on the table-top orbit (0.68° against 0.092°), the room (0.40° against 0.049°)
//! or the two-ring orbit (41°: the relative rotations disagree with the spanning tree by 45° at the
//! median there, so the pairs' relative poses, not the averaging, are the first suspect).

use std::collections::BTreeMap;

use nalgebra::{Point2, Rotation3};
use sfm_core::{Rigid3, ViewId};

use crate::essential::EssentialSolver;
use crate::mapper::{triangulate_known_poses, MapperInput, MapperOptions, SparseReport};
use crate::ransac::RansacOptions;
use crate::relative_pose::estimate_relative_pose;
use crate::rotation_averaging::{average_rotations, RelativeRotation, RotationAveragingOptions};
use crate::translation_averaging::{average_translations, PairDirection};

/// Which mapper builds the sparse model.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MapperKind {
    /// Incremental ([`crate::reconstruct_sparse`]; default).
    #[default]
    Incremental,
    /// Global ([`reconstruct_global`]).
    Global,
}

/// Pairs with fewer essential-matrix inliers than this do not enter the averaging.
const MIN_PAIR_INLIERS: usize = 30;

/// Runs global SfM on `input`: the views that the pairs connect (the largest connected set) are
/// registered, the others reported unregistered. Geometric failure (no usable pair) is a report with no
/// registered view.
pub fn reconstruct_global(input: &MapperInput, options: &MapperOptions) -> SparseReport {
    let relative = relative_poses(input, options);
    let views = largest_component(&relative);
    let index: BTreeMap<ViewId, usize> = views.iter().enumerate().map(|(i, &v)| (v, i)).collect();
    let usable: Vec<&(ViewId, ViewId, Rigid3, usize)> = relative
        .iter()
        .filter(|(a, b, _, _)| index.contains_key(a) && index.contains_key(b))
        .collect();
    let rotations: Vec<RelativeRotation> = usable
        .iter()
        .map(|(a, b, pose, inliers)| RelativeRotation {
            i: index[a],
            j: index[b],
            rotation: pose.rotation.to_rotation_matrix(),
            weight: *inliers as f64,
        })
        .collect();
    let poses = average_rotations(
        views.len(),
        &rotations,
        &RotationAveragingOptions::default(),
    )
    .and_then(|r| {
        // c_j − c_i = −R_jᵀ t_ij, t_ij the pair's (unit) translation.
        let directions: Vec<PairDirection> = usable
            .iter()
            .map(|(a, b, pose, _)| PairDirection {
                i: index[a],
                j: index[b],
                direction: -(r[index[b]].inverse() * pose.translation).normalize(),
            })
            .collect();
        let centres = average_translations(views.len(), &directions)?;
        Some(poses_from(&views, &r, &centres))
    })
    .unwrap_or_default();
    triangulate_known_poses(input, &poses, true, options)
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

/// Each pair's `cam2_from_cam1` (unit translation) and essential-matrix inlier count, where it has at
/// least [`MIN_PAIR_INLIERS`].
fn relative_poses(
    input: &MapperInput,
    options: &MapperOptions,
) -> Vec<(ViewId, ViewId, Rigid3, usize)> {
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
        .iter()
        .filter_map(|p| {
            let (x1, x2): (Vec<Point2<f64>>, Vec<Point2<f64>>) = p
                .matches
                .iter()
                .filter_map(|m| Some((normalized(p.view1, m.idx1)?, normalized(p.view2, m.idx2)?)))
                .unzip();
            if x1.len() < MIN_PAIR_INLIERS {
                return None;
            }
            let (pose, inliers, _) = estimate_relative_pose(
                &x1,
                &x2,
                0.5 * (focal(p.view1) + focal(p.view2)),
                EssentialSolver::FivePoint,
                &RansacOptions {
                    max_error: options.max_reproj_error_px,
                    seed: options.seed ^ (u64::from(p.view1) << 32 | u64::from(p.view2)),
                    ..Default::default()
                },
            )?;
            (inliers.len() >= MIN_PAIR_INLIERS).then_some((p.view1, p.view2, pose, inliers.len()))
        })
        .collect()
}

/// The views of the largest set the pairs connect, in id order.
fn largest_component(pairs: &[(ViewId, ViewId, Rigid3, usize)]) -> Vec<ViewId> {
    let mut adjacent: BTreeMap<ViewId, Vec<ViewId>> = BTreeMap::new();
    for (a, b, _, _) in pairs {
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
}
