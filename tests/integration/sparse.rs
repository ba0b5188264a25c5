//! Photos to sparse poses on rendered orbits whose repeated textures (identical box faces, brick walls, the
//! table's four equal sides) make PnP ambiguous: the views must all register at the truth, with 16 views
//! (22.5° apart) and with 12 (30° apart, where points are mostly tracked through two views), with the
//! intrinsics given and, for 12, estimated.

use clap::Parser;
use sfm::args::Cli;
use sfm::photos::{
    assign_cameras, list_photos, load_photos, CameraModel, CameraOptions, Intrinsics,
};
use sfm::progress::Progress;
use sfm::sparse::{sparse_from_images, working_images, SparseOptions};
use sfm_core::alignment::{max, median, pose_errors};
use sfm_core::io::colmap::read_text_model;
use sfm_init::IntrinsicsRefinement;

/// Renders an orbit of `views`, reconstructs it (with the true intrinsics, or estimating a SIMPLE_RADIAL
/// camera from the 1.2 x width prior as `sfm reconstruct` does) and returns the unregistered views and the
/// per-view rotation errors in degrees.
#[allow(clippy::unwrap_used)] // test helper: a failure is the test failing
fn orbit(views: usize, known_intrinsics: bool) -> (Vec<u32>, Vec<f64>) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("orbit");
    let cli = Cli::parse_from([
        "sfm",
        "-q",
        "synth",
        "--scene",
        "orbit",
        "--views",
        &views.to_string(),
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
        intrinsics: known_intrinsics.then_some(Intrinsics {
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
        }),
        model: if known_intrinsics {
            CameraModel::Pinhole
        } else {
            CameraModel::SimpleRadial
        },
        single_camera: true,
    };
    let (cameras, camera_of) = assign_cameras(&photos, &options).unwrap();
    let images = working_images(&photos, &camera_of);
    let mut so = SparseOptions::default();
    if !known_intrinsics {
        so.mapper.refine_intrinsics = IntrinsicsRefinement::focal_and_distortion();
    }
    let report = sparse_from_images(&images, &cameras, &so, &progress).unwrap();
    let e = pose_errors(&report.reconstruction, &truth);
    (report.unregistered, e.rotation_deg)
}

#[test]
fn a_sixteen_view_orbit_with_repeated_texture_registers_every_view_at_the_truth() {
    let (unregistered, rotation_deg) = orbit(16, true);
    // Measured 2026-12-15: 16/16, rotation median 0.015 deg, max 0.043 deg. Registering by the number of
    // 2D-3D correspondences alone gave a 9.1 deg median (view 3 registered early on false matches).
    assert!(unregistered.is_empty(), "{unregistered:?}");
    assert!(
        median(&rotation_deg) < 0.05 && max(&rotation_deg) < 0.2,
        "rotation errors {rotation_deg:?}"
    );
}

#[test]
fn a_twelve_view_orbit_registers_every_view_with_known_and_with_estimated_intrinsics() {
    // Measured 2026-12-15: known intrinsics 12/12 at 0.074 deg median, 0.121 max (without the guided
    // re-matching fallback 8/12 at a 36 deg median; with COLMAP's PnP inlier ratio of 0.25, 9/12).
    let (unregistered, rotation_deg) = orbit(12, true);
    assert!(unregistered.is_empty(), "{unregistered:?}");
    assert!(
        median(&rotation_deg) < 0.15 && max(&rotation_deg) < 0.3,
        "known intrinsics: rotation errors {rotation_deg:?}"
    );
    // Estimated focal length: 12/12 at 0.071 deg median, 0.139 max (without the second mapping from the
    // self-calibrated focal length, 12/12 at a 9.3 deg median, one view 125 deg off).
    let (unregistered, rotation_deg) = orbit(12, false);
    assert!(unregistered.is_empty(), "{unregistered:?}");
    assert!(
        median(&rotation_deg) < 0.15 && max(&rotation_deg) < 0.3,
        "estimated intrinsics: rotation errors {rotation_deg:?}"
    );
}
