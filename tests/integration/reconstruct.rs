//! `sfm::reconstruct` end to end on a small rendered room walk: accuracy of poses, depth and the fused
//! cloud against the renderer's truth, and resuming from the workspace.

use std::path::PathBuf;

use sfm::photos::{CameraOptions, Intrinsics};
use sfm::{reconstruct, Quality, ReconstructOptions};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
}

fn options(out: &std::path::Path) -> ReconstructOptions {
    ReconstructOptions {
        outputs: vec![out.join("scene.ply"), out.join("scene.glb")],
        cameras: CameraOptions {
            intrinsics: Some(Intrinsics {
                fx: 393.75,
                fy: 393.75,
                cx: 240.0,
                cy: 180.0,
            }),
            ..Default::default()
        },
        quality: Quality::Draft,
        ..Default::default()
    }
}

#[test]
fn a_rendered_room_is_reconstructed_accurately_and_resumes_without_work() {
    let data = sfm_tests::small_room(&root()).unwrap();
    let out = tempfile::tempdir().unwrap();
    let opts = options(out.path());
    let first = reconstruct(&data.join("images"), &opts).unwrap();
    assert_eq!(first.report.registered, 8);
    assert!(out.path().join("scene.ply").is_file() && out.path().join("scene.glb").is_file());
    let e = sfm::eval::evaluate(&first.workspace, &data).unwrap();
    eprintln!("{}", serde_json::to_string(&e).unwrap());
    assert_eq!(e.poses.registration_rate, 1.0);
    assert!(e.poses.rotation_median_deg < 0.2, "{:?}", e.poses);
    assert!(e.poses.pair_translation_median_deg < 1.0, "{:?}", e.poses);
    let depth = e.depth.unwrap();
    assert_eq!(depth.frames, 8);
    assert!(depth.median_scaled.abs_rel < 0.06, "{depth:?}");
    assert!(depth.coverage > 0.5, "{depth:?}");
    let cloud = e.cloud.unwrap();
    assert!(cloud.f_score > 0.7, "{cloud:?}");

    // An unchanged rerun reuses every stage.
    let again = reconstruct(&data.join("images"), &opts).unwrap();
    let reused: Vec<(String, bool)> = again
        .report
        .stages
        .iter()
        .map(|s| (s.name.clone(), s.reused))
        .collect();
    assert!(
        reused.iter().filter(|(n, _)| n != "load").all(|(_, r)| *r),
        "{reused:?}"
    );
    // ... and reports the reused stages' counts, not zeros.
    assert_eq!(again.report.fused_points, first.report.fused_points);
    assert_eq!(again.report.refinement, first.report.refinement);
    assert_eq!(again.report.putative_pairs, first.report.putative_pairs);
    // Changing the iterations redoes refinement and what follows, not the sparse stages.
    let changed = ReconstructOptions {
        iterations: Some(0),
        ..opts
    };
    let third = reconstruct(&data.join("images"), &changed).unwrap();
    for s in &third.report.stages {
        let expect_reused = matches!(s.name.as_str(), "features" | "match" | "init");
        if s.name != "load" {
            assert_eq!(s.reused, expect_reused, "{:?}", third.report.stages);
        }
    }
}

#[test]
fn known_poses_a_degree_off_are_refined_unless_held() {
    let data = sfm_tests::small_room(&root()).unwrap();
    let truth = sfm_core::io::colmap::read_text_model(&data.join("sparse")).unwrap();
    // Every view turned by 0.8 degrees about its own axis.
    let mut noisy = truth.clone();
    for (k, view) in noisy.views.values_mut().enumerate() {
        let x = k as f64;
        let axis = nalgebra::Vector3::new((1.7 * x).sin(), (2.3 * x).cos(), (0.9 * x + 1.0).sin());
        let turn =
            nalgebra::UnitQuaternion::from_scaled_axis(axis.normalize() * 0.8f64.to_radians());
        view.cam_from_world = view
            .cam_from_world
            .map(|p| sfm_core::Rigid3::new(turn * p.rotation, p.translation));
    }
    let out = tempfile::tempdir().unwrap();
    let poses = out.path().join("poses");
    sfm_core::io::colmap::write_text_model(&noisy, &poses).unwrap();
    let before = sfm::eval::evaluate(&poses, &data).unwrap().poses;
    let opts = ReconstructOptions {
        poses: Some(poses.clone()),
        iterations: Some(4),
        ..options(out.path())
    };
    let run = reconstruct(&data.join("images"), &opts).unwrap();
    let after = sfm::eval::evaluate(&run.workspace, &data).unwrap().poses;
    let sparse = sfm::eval::evaluate(&run.workspace.join("sparse"), &data)
        .unwrap()
        .poses;
    eprintln!("{before:?}\n{sparse:?}\n{after:?}");
    assert_eq!(after.registration_rate, 1.0);
    // Bundle adjustment on the tracks (sparse/), then the refine stage's pose search (refined/). Measured:
    // rotation 0.757 -> 0.076 -> 0.063 deg, pair translation direction 1.479 -> 0.496 -> 0.220 deg
    // (2026-12-24).
    assert!(
        after.rotation_median_deg < 0.15 * before.rotation_median_deg
            && after.pair_translation_median_deg < 0.45 * before.pair_translation_median_deg,
        "{before:?}\n{after:?}"
    );
    assert!(
        after.rotation_median_deg < sparse.rotation_median_deg,
        "{sparse:?}\n{after:?}"
    );
    // Held as given: the refined model has the input poses, here read from a cameras.json.
    let images: Vec<serde_json::Value> = noisy
        .views
        .values()
        .map(|v| {
            let m = v.cam_from_world.unwrap().to_matrix3x4();
            let rows: Vec<Vec<f64>> = (0..3)
                .map(|i| (0..4).map(|j| m[(i, j)]).collect())
                .collect();
            serde_json::json!({"name": v.name, "cam_from_world": rows})
        })
        .collect();
    let json = out.path().join("cameras.json");
    std::fs::write(&json, serde_json::json!({ "images": images }).to_string()).unwrap();
    let held = ReconstructOptions {
        poses: Some(json),
        fixed_poses: true,
        workspace: Some(out.path().join("held.sfm")),
        // One iteration: the refine stage runs, and holds the poses whatever the count.
        iterations: Some(1),
        outputs: vec![out.path().join("held.ply")],
        ..opts
    };
    let run = reconstruct(&data.join("images"), &held).unwrap();
    let same = sfm::eval::evaluate(&run.workspace, &data).unwrap().poses;
    assert!(
        (same.rotation_median_deg - before.rotation_median_deg).abs() < 1e-6
            && (same.pair_translation_median_deg - before.pair_translation_median_deg).abs() < 1e-6,
        "{before:?}\n{same:?}"
    );
}

#[test]
fn a_colmap_model_as_known_poses_brings_its_intrinsics() {
    let data = sfm_tests::small_room(&root()).unwrap();
    let truth = sfm_core::io::colmap::read_text_model(&data.join("sparse")).unwrap();
    let out = tempfile::tempdir().unwrap();
    // No --intrinsics: the cameras come from the model's cameras.txt (the prior would be 1.2 x width).
    let opts = ReconstructOptions {
        poses: Some(data.join("sparse")),
        fixed_poses: true,
        iterations: Some(0),
        cameras: CameraOptions::default(),
        ..options(out.path())
    };
    let run = reconstruct(&data.join("images"), &opts).unwrap();
    let model = sfm_core::io::colmap::read_text_model(&run.workspace.join("sparse")).unwrap();
    let want = truth.cameras.values().next().unwrap();
    for (id, view) in &model.views {
        let got = &model.cameras[&view.camera_id];
        let want = want.scaled_to(got.size().0, got.size().1);
        let (f, c) = (got.focal_lengths(), got.principal_point());
        let (wf, wc) = (want.focal_lengths(), want.principal_point());
        assert!(
            (f.0 - wf.0).abs() < 1e-6
                && (f.1 - wf.1).abs() < 1e-6
                && (c.0 - wc.0).abs() < 1e-6
                && (c.1 - wc.1).abs() < 1e-6,
            "view {id}: {got:?} vs {want:?}"
        );
    }
    let e = sfm::eval::evaluate(&run.workspace, &data).unwrap();
    assert!(e.poses.rotation_median_deg < 1e-6, "{:?}", e.poses);
    let depth = e.depth.unwrap();
    eprintln!("{depth:?}");
    assert!(depth.median_scaled.abs_rel < 0.06, "{depth:?}");
}
