//! `sfm synth` writes a complete, re-readable data set.

use clap::Parser;
use sfm::args::Cli;
use sfm_core::io::{colmap, npy};

#[test]
fn synth_writes_images_depth_and_a_model_that_agree() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("room");
    let cli = Cli::parse_from([
        "sfm",
        "-q",
        "synth",
        "--scene",
        "room",
        "--views",
        "4",
        "--width",
        "160",
        "--height",
        "120",
        "-o",
        out.to_str().unwrap(),
    ]);
    sfm::run::run(cli).unwrap();
    let model = colmap::read_text_model(&out.join("sparse")).unwrap();
    assert_eq!(model.num_registered(), 4);
    let camera = model.cameras[&1];
    assert_eq!(camera.size(), (160, 120));
    for view in model.views.values() {
        let stem = view.name.trim_end_matches(".png");
        let img = sfm_core::image::load_image(&out.join("images").join(&view.name)).unwrap();
        assert_eq!((img.width(), img.height()), (160, 120));
        let depth = npy::read_npy_f32(&out.join("depth").join(format!("{stem}.npy"))).unwrap();
        assert_eq!((depth.rows, depth.cols), (120, 160));
        // Inside a room every pixel sees a surface at a plausible distance.
        assert!(depth.data.iter().all(|&d| d > 0.1 && d < 10.0));
        assert!(out.join("depth").join(format!("{stem}.png")).exists());
    }
    let surface = npy::read_npy_f32(&out.join("surface.npy")).unwrap();
    assert_eq!(surface.cols, 3);
    assert!(surface.rows > 10_000);
}

#[test]
fn synth_rejects_unknown_scene_with_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    let cli = Cli::parse_from([
        "sfm",
        "synth",
        "--scene",
        "castle",
        "-o",
        dir.path().to_str().unwrap(),
    ]);
    let err = sfm::run::run(cli).unwrap_err();
    assert!(err.to_string().contains("castle"), "{err}");
    assert_eq!(err.exit_code(), 2);
}
