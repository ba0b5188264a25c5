//! Photos to sparse poses on rendered orbits whose repeated textures (identical box faces, brick walls, the
//! table's four equal sides) make PnP ambiguous: the views must all register at the truth, with 16 views
//! (22.5° apart), with 14 (whose first model is complete but wrong), with 12 (30° apart, where points are
//! mostly tracked through two views; the intrinsics given and estimated) and with 10 (36° apart).

use clap::Parser;
use sfm::args::Cli;
use sfm::photos::{
    assign_cameras, list_photos, load_photos, CameraModel, CameraOptions, Intrinsics,
};
use sfm::progress::Progress;
use std::collections::BTreeMap;

use sfm::sparse::{
    extract_features, guided_rematch, match_features, sparse_from_images, verify_matches,
    working_images, GuidedMatching, Rematch, SparseOptions, WorkingImage,
};
use sfm_core::alignment::{max, median, pose_errors};
use sfm_core::io::colmap::read_text_model;
use sfm_core::{Camera, CameraId, Reconstruction};
use sfm_init::IntrinsicsRefinement;

/// What [`orbit`] returns.
struct Outcome {
    /// Names of the views left unregistered.
    unregistered: Vec<String>,
    /// Rotation error of each registered view, degrees.
    rotation_deg: Vec<f64>,
    /// Which further mapping round the model is from.
    rematch: Rematch,
}

impl Outcome {
    /// Every view registered, with rotation errors below these bounds (degrees).
    fn assert_all_registered_within(&self, median_deg: f64, max_deg: f64, what: &str) {
        assert!(
            self.unregistered.is_empty(),
            "{what}: {:?}",
            self.unregistered
        );
        assert!(
            median(&self.rotation_deg) < median_deg && max(&self.rotation_deg) < max_deg,
            "{what}: rotation errors {:?}",
            self.rotation_deg
        );
    }
}

/// A rendered orbit's working images and cameras, with the truth.
struct Rendered {
    _dir: tempfile::TempDir,
    images: Vec<WorkingImage>,
    cameras: BTreeMap<CameraId, Camera>,
    truth: Reconstruction,
}

/// Renders an orbit of `views` (plus, with `unrelated`, a photograph of something else at the same size)
/// and loads it with the true intrinsics, or with a SIMPLE_RADIAL camera from the 1.2 x width prior as
/// `sfm reconstruct` does.
#[allow(clippy::unwrap_used)] // test helper: a failure is the test failing
fn render_orbit(views: usize, known_intrinsics: bool, unrelated: bool) -> Rendered {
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
    if unrelated {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let photo =
            sfm_core::image::load_rgb_f32(&root.join("crates/core/assets/textures/astronaut.jpg"))
                .unwrap();
        sfm_core::image::save_png(
            &photo.resized(640, 480).to_rgb8(),
            &out.join("images/zz_unrelated.png"),
        )
        .unwrap();
    }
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
        camera_per_folder: false,
    };
    let (cameras, camera_of) = assign_cameras(&photos, &options).unwrap();
    Rendered {
        _dir: dir,
        images: working_images(&photos, &camera_of, None),
        cameras,
        truth,
    }
}

/// Reconstructs a rendered orbit ([`render_orbit`]) and scores it.
#[allow(clippy::unwrap_used)] // test helper: a failure is the test failing
fn orbit(views: usize, known_intrinsics: bool, unrelated: bool) -> Outcome {
    let Rendered {
        images,
        cameras,
        truth,
        ..
    } = render_orbit(views, known_intrinsics, unrelated);
    let progress = Progress::none();
    let mut so = SparseOptions::default();
    if !known_intrinsics {
        so.mapper.refine_intrinsics = IntrinsicsRefinement::focal_and_distortion();
    }
    let (report, rematch) = sparse_from_images(&images, &cameras, &so, &progress).unwrap();
    let unregistered = report
        .unregistered
        .iter()
        .map(|v| report.reconstruction.views[v].name.clone())
        .collect();
    let e = pose_errors(&report.reconstruction, &truth);
    Outcome {
        unregistered,
        rotation_deg: e.rotation_deg,
        rematch,
    }
}

#[test]
fn a_sixteen_view_orbit_with_repeated_texture_registers_every_view_at_the_truth() {
    let o = orbit(16, true, false);
    // Measured 2026-12-15: 16/16, rotation median 0.015 deg, max 0.043 deg. Registering by the number of
    // 2D-3D correspondences alone gave a 9.1 deg median (view 3 registered early on false matches).
    o.assert_all_registered_within(0.05, 0.2, "16 views");
    assert_eq!(o.rematch, Rematch::default(), "one round");
}

#[test]
fn a_twelve_view_orbit_registers_every_view_with_known_and_with_estimated_intrinsics() {
    // Measured 2026-12-15 (and 12-18): known intrinsics 12/12 at 0.074 deg median, 0.121 max (without the
    // guided re-matching fallback 8/12 at a 36 deg median; with COLMAP's PnP inlier ratio of 0.25, 9/12).
    let o = orbit(12, true, false);
    o.assert_all_registered_within(0.15, 0.3, "known intrinsics");
    assert!(
        o.rematch.guided && !o.rematch.tilted,
        "the guided second round made it"
    );
    // Estimated focal length: 12/12 at 0.071 deg median, 0.139 max (without the second mapping from the
    // self-calibrated focal length, 12/12 at a 9.3 deg median, one view 125 deg off).
    let o = orbit(12, false, false);
    o.assert_all_registered_within(0.15, 0.3, "estimated intrinsics");
}

#[test]
fn a_fourteen_view_orbit_whose_first_model_is_wrong_is_mapped_again() {
    // 25.7° apart, the first mapping registers 14/14 on coherent false matches, 32 deg off (median), and
    // explains 32 % of the verified keypoints; the guided round's model is at the truth.
    // Measured 2026-12-18: 14/14 at 0.027 deg median, 0.045 max.
    let o = orbit(14, true, false);
    o.assert_all_registered_within(0.1, 0.2, "14 views");
    assert!(o.rematch.guided && !o.rematch.tilted);
}

#[test]
fn a_ten_view_orbit_registers_every_view_with_the_simulated_tilt() {
    // 36° apart, a box's face looks more like its neighbour face in the next view than like itself.
    // Measured 2026-12-18: 10/10 at 0.067 deg median, 0.091 max, from the round with the simulated tilt;
    // without it 4/10 at a 7.4 deg median (the guided round registers no more).
    let o = orbit(10, true, false);
    o.assert_all_registered_within(0.1, 0.2, "10 views");
    assert!(o.rematch.tilted && !o.rematch.guided);
}

#[test]
fn an_unrelated_photo_is_reported_and_does_not_start_another_round() {
    let o = orbit(16, true, true);
    // The photograph shares only spurious verified matches with the orbit (fewer than the 100 inliers that
    // start another round); the orbit registers as without it.
    assert_eq!(o.unregistered, vec!["zz_unrelated.png".to_string()]);
    assert_eq!(o.rematch, Rematch::default());
    assert!(
        o.rotation_deg.len() == 16 && median(&o.rotation_deg) < 0.05,
        "rotation errors {:?}",
        o.rotation_deg
    );
}

#[test]
fn guided_rematching_of_verified_pairs_equals_verifying_with_guided_matching() {
    // The guided round re-matches along the fundamental matrices kept from the first verification instead
    // of matching and verifying every putative pair again; the result must be the same.
    let r = render_orbit(6, true, false);
    let progress = Progress::none();
    let so = SparseOptions::default();
    let camera_of: Vec<CameraId> = r.images.iter().map(|i| i.camera_id).collect();
    let features = extract_features(&r.images, &so.features, &progress).unwrap();
    let putative = match_features(&features, &so, &progress);
    let first = verify_matches(&r.cameras, &camera_of, &features, &putative, &so, &progress);
    let with_f = first.iter().filter(|v| v.fundamental.is_some()).count();
    assert!(
        2 * with_f > first.len(),
        "{with_f} of {} pairs with an epipolar model",
        first.len()
    );
    let rematched = guided_rematch(&r.cameras, &camera_of, &features, &first, &so, &progress);
    let always = SparseOptions {
        guided_matching: GuidedMatching::Always,
        ..so
    };
    let direct = verify_matches(
        &r.cameras, &camera_of, &features, &putative, &always, &progress,
    );
    assert_eq!(rematched, direct);
    let count =
        |v: &[sfm_core::VerifiedPair]| v.iter().map(|p| p.matches.matches.len()).sum::<usize>();
    assert!(
        count(&rematched) as f64 > 1.05 * count(&first) as f64,
        "guided matching finds more: {} vs {}",
        count(&rematched),
        count(&first)
    );
}
