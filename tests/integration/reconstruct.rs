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
