//! Bundle adjustment of a whole [`Reconstruction`] as the mapper left it, with camera-centre priors: what
//! a GPS prior needs once the model is in the frame of the measurements (COLMAP's pose-prior
//! adjustment after its alignment to the priors).

use std::collections::BTreeMap;

use nalgebra::Vector3;
use sfm_core::{CameraId, Reconstruction, ViewId};

use crate::bundle_adjustment::{
    bundle_adjust, BaObservation, BundleConfig, BundleOptions, BundleProblem, BundleReport,
    IntrinsicsRefinement,
};
use crate::position_prior::PositionPrior;

/// Adjusts every registered view, every camera's `intrinsics` and every point of `model` in place, with
/// each view of `priors` (its camera centre measured in the model's frame, within `std_m` per axis)
/// pulled to its measurement. With priors the gauge is theirs: three or more, not on one line, are
/// needed, else the adjustment holds the first view as usual. Points' reprojection errors are updated.
/// `None` (the model untouched) when it has nothing to adjust or `std_m` is not positive.
pub fn adjust_with_position_priors(
    model: &mut Reconstruction,
    priors: &BTreeMap<ViewId, Vector3<f64>>,
    std_m: f64,
    intrinsics: IntrinsicsRefinement,
    options: &BundleOptions,
) -> Option<BundleReport> {
    if !(std_m > 0.0 && std_m.is_finite()) {
        return None;
    }
    let views: Vec<ViewId> = model.registered_views().map(|(id, _, _)| id).collect();
    let view_index: BTreeMap<ViewId, usize> =
        views.iter().enumerate().map(|(i, &v)| (v, i)).collect();
    let mut camera_ids: Vec<CameraId> = views
        .iter()
        .filter_map(|v| model.views.get(v).map(|x| x.camera_id))
        .collect();
    camera_ids.sort_unstable();
    camera_ids.dedup();
    let mut problem = BundleProblem {
        cameras: camera_ids
            .iter()
            .map(|c| model.cameras.get(c).copied())
            .collect::<Option<Vec<_>>>()?,
        view_cameras: views
            .iter()
            .map(|v| {
                let c = model.views.get(v).map(|x| x.camera_id)?;
                camera_ids.binary_search(&c).ok()
            })
            .collect::<Option<Vec<_>>>()?,
        poses: views
            .iter()
            .map(|v| model.views.get(v).and_then(|x| x.cam_from_world))
            .collect::<Option<Vec<_>>>()?,
        points: Vec::new(),
        observations: Vec::new(),
        position_priors: priors
            .iter()
            .filter_map(|(v, &position)| {
                Some(PositionPrior {
                    view: *view_index.get(v)?,
                    position,
                    std_m,
                })
            })
            .collect(),
    };
    let mut point_ids = Vec::new();
    for (&pid, p) in &model.points {
        let pi = problem.points.len();
        let before = problem.observations.len();
        for e in &p.track {
            let (Some(&vi), Some(o)) = (
                view_index.get(&e.view_id),
                model
                    .views
                    .get(&e.view_id)
                    .and_then(|v| v.observations.get(e.observation_idx as usize)),
            ) else {
                continue;
            };
            problem.observations.push(BaObservation {
                view: vi,
                point: pi,
                xy: o.xy,
            });
        }
        if problem.observations.len() > before {
            problem.points.push(p.position);
            point_ids.push(pid);
        }
    }
    if problem.observations.is_empty() {
        return None;
    }
    // Too few priors to fix the gauge: the usual one (the first view held).
    if problem.position_priors.len() < 3 {
        problem.position_priors.clear();
    }
    let config = BundleConfig {
        intrinsics,
        ..Default::default()
    };
    let report = bundle_adjust(&mut problem, &config, options);
    write_back(model, &problem, (&views, &camera_ids, &point_ids));
    Some(report)
}

/// The adjusted poses, cameras and points (with their mean reprojection errors) into `model`.
fn write_back(
    model: &mut Reconstruction,
    problem: &BundleProblem,
    (views, camera_ids, point_ids): (&[ViewId], &[CameraId], &[u64]),
) {
    for (v, pose) in views.iter().zip(&problem.poses) {
        if let Some(view) = model.views.get_mut(v) {
            view.cam_from_world = Some(*pose);
        }
    }
    for (c, camera) in camera_ids.iter().zip(&problem.cameras) {
        model.cameras.insert(*c, *camera);
    }
    let mut errors = vec![(0.0, 0usize); problem.points.len()];
    for o in &problem.observations {
        let pc = problem.poses[o.view].transform_vector_point(&problem.points[o.point]);
        if let Some(px) = problem.cameras[problem.view_cameras[o.view]].project(&pc) {
            errors[o.point].0 += (px - o.xy).norm();
            errors[o.point].1 += 1;
        }
    }
    for ((pid, x), (sum, n)) in point_ids.iter().zip(&problem.points).zip(errors) {
        if let Some(p) = model.points.get_mut(pid) {
            p.position = *x;
            if n > 0 {
                p.error_px = sum / n as f64;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::rng::Rng;
    use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};
    use sfm_core::Rigid3;

    #[test]
    fn priors_pull_a_scaled_shifted_model_onto_the_measured_centres() {
        let scene = generate_point_scene(&PointSceneOptions {
            num_views: 8,
            num_points: 300,
            noise_px: 0.5,
            seed: 4,
            ..Default::default()
        });
        let truth = scene.ground_truth;
        let centre = |m: &Reconstruction, v: ViewId| {
            m.views[&v].cam_from_world.map(|p| p.inverse().translation)
        };
        // The model as a GPS fit leaves it: 3 % small, shifted by 10 cm.
        let mut model = truth.clone();
        model.transform_world(
            0.97,
            &Rigid3::new(Default::default(), Vector3::new(0.1, 0.0, -0.05)),
        );
        let mut rng = Rng::new(9);
        let priors: BTreeMap<ViewId, Vector3<f64>> = truth
            .views
            .keys()
            .map(|&v| {
                let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01;
                (v, centre(&truth, v).unwrap() + noise)
            })
            .collect();
        let report = adjust_with_position_priors(
            &mut model,
            &priors,
            0.01,
            IntrinsicsRefinement::default(),
            &BundleOptions::default(),
        )
        .unwrap();
        let worst = truth
            .views
            .keys()
            .map(|&v| (centre(&model, v).unwrap() - centre(&truth, v).unwrap()).norm())
            .fold(0.0, f64::max);
        assert!(worst < 0.02, "largest centre error {worst} m");
        assert!(report.final_rmse_px < 0.8, "{report:?}");
        let p = model.points.values().next().unwrap();
        assert!(p.error_px > 0.0 && p.error_px < 2.0, "{}", p.error_px);
        // Without usable priors the model keeps its frame (the first view held).
        let mut plain = truth.clone();
        plain.transform_world(0.97, &Rigid3::identity());
        let first = *truth.views.keys().next().unwrap();
        let before = centre(&plain, first).unwrap();
        let two: BTreeMap<_, _> = priors.into_iter().take(2).collect();
        adjust_with_position_priors(
            &mut plain,
            &two,
            0.01,
            IntrinsicsRefinement::default(),
            &BundleOptions::default(),
        )
        .unwrap();
        assert!((centre(&plain, first).unwrap() - before).norm() < 1e-9);
    }
}
