//! Photos to sparse poses on a rendered orbit whose repeated textures (identical box faces, brick walls,
//! the table's four equal sides) make PnP ambiguous: the views must all register at the truth.

use clap::Parser;
use sfm::args::Cli;
use sfm::photos::{
    assign_cameras, list_photos, load_photos, CameraModel, CameraOptions, Intrinsics,
};
use sfm::progress::Progress;
use sfm::sparse::{sparse_from_images, working_images, SparseOptions};
use sfm_core::alignment::{max, median, pose_errors};
use sfm_core::io::colmap::read_text_model;

#[test]
fn a_sixteen_view_orbit_with_repeated_texture_registers_every_view_at_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("orbit");
    let cli = Cli::parse_from([
        "sfm",
        "-q",
        "synth",
        "--scene",
        "orbit",
        "--views",
        "16",
        "-o",
        out.to_str().unwrap(),
    ]);
    sfm::run::run(cli).unwrap();
    let truth = read_text_model(&out.join("sparse")).unwrap();
    let cam = truth.cameras.values().next().unwrap().pinhole();
    let progress = Progress::none();
    let paths = list_photos(&out.join("images"), false).unwrap();
    let (photos, _) = load_photos(&out.join("images"), &paths, 4096, &progress);
    let options = CameraOptions {
        intrinsics: Some(Intrinsics {
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
        }),
        model: CameraModel::Pinhole,
        single_camera: true,
    };
    let (cameras, camera_of) = assign_cameras(&photos, &options).unwrap();
    let images = working_images(&photos, &camera_of);
    let report =
        sparse_from_images(&images, &cameras, &SparseOptions::default(), &progress).unwrap();
    let e = pose_errors(&report.reconstruction, &truth);
    // Measured 2026-12-15: 16/16, rotation median 0.015 deg, max 0.043 deg. Registering by the number of
    // 2D-3D correspondences alone gave a 9.1 deg median (view 3 registered early on false matches).
    assert!(report.unregistered.is_empty(), "{:?}", report.unregistered);
    assert!(
        median(&e.rotation_deg) < 0.05 && max(&e.rotation_deg) < 0.2,
        "rotation errors {:?}",
        e.rotation_deg
    );
}
