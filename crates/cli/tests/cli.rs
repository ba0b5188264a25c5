//! The `sfm` binary: progress as JSON lines, exit codes and one-line errors for bad input, and a folder
//! with junk, mixed sizes, a huge image and an unrelated image still reconstructed. (These tests live
//! beside the binary: cargo builds it for the tests of its own package only.)

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // test helpers fail loudly

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use sfm_core::synthetic::{write_dataset, SceneKind, SceneOptions, SyntheticScene};

fn sfm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sfm"))
        .args(args)
        .output()
        .expect("run sfm")
}

/// Six views of the room at 320x240 (f = 262.5), rendered once per test process.
fn room() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("cli-room-{}", std::process::id()));
        let scene = SyntheticScene::preset(
            SceneKind::Room,
            &SceneOptions {
                views: 8,
                width: 320,
                height: 240,
                ..Default::default()
            },
        )
        .unwrap();
        write_dataset(&scene, &dir).unwrap();
        dir
    })
}

const K: &str = "262.5,262.5,160,120";

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn copy_images(dst: &Path, count: usize) {
    std::fs::create_dir_all(dst).unwrap();
    for i in 0..count {
        let name = format!("frame_{i:04}.png");
        std::fs::copy(room().join("images").join(&name), dst.join(&name)).unwrap();
    }
}

#[test]
fn progress_json_lines_cover_every_stage_and_finish() {
    let out = tempfile::tempdir().unwrap();
    let ply = out.path().join("scene.ply");
    let images = room().join("images");
    let o = sfm(&[
        "reconstruct",
        images.to_str().unwrap(),
        "-o",
        ply.to_str().unwrap(),
        "--intrinsics",
        K,
        "--quality",
        "draft",
        "--progress",
        "json",
    ]);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    let mut last: std::collections::BTreeMap<String, (u64, u64)> = Default::default();
    // Every line on stderr is a JSON object: progress, the summary last.
    let lines: Vec<serde_json::Value> = err
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON: {l:?}: {e}")))
        .collect();
    let summary = lines.last().unwrap();
    assert_eq!(summary["done"], "reconstruct", "{summary}");
    assert!(
        summary["fused_points"].as_u64().unwrap() > 1000,
        "{summary}"
    );
    for v in lines.iter().filter(|v| v.get("stage").is_some()) {
        let line = v.to_string();
        let stage = v["stage"].as_str().unwrap().to_string();
        let done = v["done"].as_u64().unwrap();
        let total = v["total"].as_u64().unwrap();
        assert!(done <= total, "{line}");
        assert!(v.get("eta_s").is_some(), "{line}");
        assert!(v["elapsed_s"].as_f64().is_some_and(|s| s >= 0.0), "{line}");
        last.insert(stage, (done, total));
    }
    for stage in [
        "load", "features", "match", "verify", "init", "refine", "fuse",
    ] {
        let (done, total) = last
            .get(stage)
            .copied()
            .unwrap_or_else(|| panic!("no {stage} in {err}"));
        assert_eq!(done, total, "{stage} unfinished");
    }
    assert!(ply.is_file());
    // Warnings and errors are JSON lines too: a skipped file, then a run that fails.
    let mixed = out.path().join("mixed");
    copy_images(&mixed, 3);
    std::fs::write(mixed.join("broken.png"), b"not a png").unwrap();
    let o = sfm(&[
        "reconstruct",
        mixed.to_str().unwrap(),
        "--intrinsics",
        K,
        "--quality",
        "draft",
        "--progress",
        "json",
        "--refiner",
        "learned",
        "--weights",
        mixed.join("none.safetensors").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    let last: serde_json::Value = serde_json::from_str(err.lines().last().unwrap()).unwrap();
    assert_eq!(last["level"], "ERROR", "{err}");
    assert_eq!(last["exit_code"], 2, "{err}");
    assert!(last["message"]
        .as_str()
        .unwrap()
        .contains("none.safetensors"));
    let o = sfm(&[
        "init",
        out.path().join("mixed.sfm").to_str().unwrap(),
        "--photos",
        mixed.to_str().unwrap(),
        "--intrinsics",
        K,
        "--quality",
        "draft",
        "--progress",
        "json",
    ]);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    let parsed: Vec<serde_json::Value> = err
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON: {l:?}: {e}")))
        .collect();
    assert!(
        parsed.iter().any(|v| v["level"] == "WARN"
            && v["message"]
                .as_str()
                .is_some_and(|m| m.contains("broken.png"))),
        "{err}"
    );
    // A pipe without --progress json stays quiet apart from the summary.
    let o = sfm(&[
        "reconstruct",
        images.to_str().unwrap(),
        "-o",
        ply.to_str().unwrap(),
        "--intrinsics",
        K,
        "--quality",
        "draft",
    ]);
    assert!(o.status.success());
    assert!(!stderr(&o).contains("\"stage\""), "{}", stderr(&o));
}

/// TIFF (8- and 16-bit) and WebP photos are read like PNG ones: the same keypoints, all registered.
#[test]
fn tiff_and_webp_photos_are_read() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join("photos");
    std::fs::create_dir_all(&dir).unwrap();
    for i in 0..4 {
        let png = image::open(room().join("images").join(format!("frame_{i:04}.png"))).unwrap();
        match i {
            0 => png.to_rgb8().save(dir.join("a.tif")).unwrap(),
            1 => image::DynamicImage::ImageRgb16(png.to_rgb16())
                .save(dir.join("b.tiff"))
                .unwrap(),
            _ => png.to_rgb8().save(dir.join(format!("c{i}.webp"))).unwrap(),
        }
    }
    let ws = t.path().join("ws");
    let o = sfm(&[
        "init",
        ws.to_str().unwrap(),
        "--photos",
        dir.to_str().unwrap(),
        "--intrinsics",
        K,
        "--quality",
        "draft",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["images"], 4, "{report}");
    assert_eq!(report["skipped"].as_array().unwrap().len(), 0, "{report}");
    assert_eq!(report["registered"], 4, "{report}");
}

#[test]
fn bad_input_gets_one_clear_line_and_the_documented_exit_code() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let out = t.join("scene.ply");
    let out_s = out.to_str().unwrap();
    let check = |args: &[&str], code: i32, needle: &str| {
        let o = sfm(args);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(code), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err:?} lacks {needle:?}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(!out.exists(), "no output after a failure");
    };
    // Missing folder, empty folder, one image.
    let missing = t.join("nope");
    check(
        &["reconstruct", missing.to_str().unwrap(), "-o", out_s],
        2,
        "no such folder",
    );
    let empty = t.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    check(
        &["reconstruct", empty.to_str().unwrap(), "-o", out_s],
        2,
        "no images",
    );
    let one = t.join("one");
    copy_images(&one, 1);
    check(
        &["reconstruct", one.to_str().unwrap(), "-o", out_s],
        2,
        "only one image",
    );
    let good = t.join("good");
    copy_images(&good, 3);
    let good_s = good.to_str().unwrap();
    // Unwritable output, checked before any work; unknown extension.
    check(
        &["reconstruct", good_s, "-o", "/nonexistent-dir/scene.ply"],
        2,
        "/nonexistent-dir",
    );
    check(
        &[
            "reconstruct",
            good_s,
            "-o",
            t.join("scene.xyz").to_str().unwrap(),
        ],
        2,
        ".ply",
    );
    // Nonsense intrinsics.
    check(
        &["reconstruct", good_s, "-o", out_s, "--intrinsics", "1,2,3"],
        2,
        "four numbers",
    );
    check(
        &[
            "reconstruct",
            good_s,
            "-o",
            out_s,
            "--intrinsics",
            "-5,5,1,1",
        ],
        2,
        "positive",
    );
    check(
        &[
            "reconstruct",
            good_s,
            "-o",
            out_s,
            "--intrinsics",
            "100,100,5000,120",
        ],
        2,
        "principal point",
    );
    // A poses file naming images that are not in the folder.
    let poses = t.join("poses");
    std::fs::create_dir_all(&poses).unwrap();
    std::fs::write(
        poses.join("cameras.txt"),
        "1 PINHOLE 320 240 262.5 262.5 160 120\n",
    )
    .unwrap();
    std::fs::write(
        poses.join("images.txt"),
        "1 1 0 0 0 0 0 0 1 frame_0000.png\n\n2 1 0 0 0 1 0 0 1 ghost.png\n\n",
    )
    .unwrap();
    std::fs::write(poses.join("points3D.txt"), "").unwrap();
    check(
        &[
            "reconstruct",
            good_s,
            "-o",
            out_s,
            "--poses",
            poses.to_str().unwrap(),
        ],
        2,
        "ghost.png",
    );
    // A camera model COLMAP has and we do not.
    std::fs::write(
        poses.join("cameras.txt"),
        "1 THIN_PRISM_FISHEYE 320 240 262.5 262.5 160 120 0 0 0 0 0 0 0 0\n",
    )
    .unwrap();
    check(
        &[
            "reconstruct",
            good_s,
            "-o",
            out_s,
            "--poses",
            poses.to_str().unwrap(),
        ],
        2,
        "cameras.txt: line 1: invalid camera model: THIN_PRISM_FISHEYE",
    );
    // Wrong, corrupt and truncated weights: refused before any work, naming the file.
    let junk = t.join("junk.safetensors");
    std::fs::write(&junk, b"not weights").unwrap();
    let learned = |w: &Path| {
        vec![
            "reconstruct".to_string(),
            good_s.to_string(),
            "-o".into(),
            out_s.to_string(),
            "--refiner".into(),
            "learned".into(),
            "--weights".into(),
            w.to_str().unwrap().to_string(),
        ]
    };
    let args = learned(&junk);
    check(
        &args.iter().map(String::as_str).collect::<Vec<_>>(),
        2,
        "junk.safetensors",
    );
    let cut = t.join("cut.safetensors");
    let bytes = sfm_deepsfm::nn::weights::DEFAULT_WEIGHTS;
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let args = learned(&cut);
    check(
        &args.iter().map(String::as_str).collect::<Vec<_>>(),
        2,
        "cut.safetensors",
    );
    let missing_w = t.join("none.safetensors");
    let args = learned(&missing_w);
    check(
        &args.iter().map(String::as_str).collect::<Vec<_>>(),
        2,
        "cannot read",
    );
    // Weights, or the pose subnet, with the classical refiner: refused (not ignored), before any work.
    let mut args = learned(&cut);
    args.drain(4..6);
    check(
        &args.iter().map(String::as_str).collect::<Vec<_>>(),
        2,
        "cut.safetensors: weights are for the learned refiner",
    );
    check(
        &[
            "reconstruct",
            good_s,
            "-o",
            out_s,
            "--poses",
            good_s,
            "--pose-subnet",
        ],
        2,
        "add --refiner learned",
    );
    // -h lists the values of every enum argument (--help also says what each means).
    let help = String::from_utf8_lossy(&sfm(&["reconstruct", "-h"]).stdout).to_string();
    for values in [
        "draft, medium, high",
        "classical, learned",
        "auto, none, json",
        "pinhole, simple-radial",
    ] {
        assert!(
            help.contains(values),
            "--help lacks [possible values: {values}]: {help}"
        );
    }
    // All images unrelated: noise images share nothing.
    let noise = t.join("noise");
    std::fs::create_dir_all(&noise).unwrap();
    let mut rng = sfm_core::rng::Rng::new(3);
    for i in 0..3 {
        let img = image::RgbImage::from_fn(320, 240, |_, _| {
            image::Rgb([
                rng.below(256) as u8,
                rng.below(256) as u8,
                rng.below(256) as u8,
            ])
        });
        img.save(noise.join(format!("n{i}.png"))).unwrap();
    }
    check(
        &[
            "reconstruct",
            noise.to_str().unwrap(),
            "-o",
            out_s,
            "--intrinsics",
            K,
        ],
        3,
        "overlap",
    );
}

#[test]
fn junk_mixed_sizes_a_huge_image_and_an_unrelated_one_are_handled() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("photos");
    copy_images(&dir, 6);
    // Junk: a text file with an image extension and a truncated PNG.
    std::fs::write(dir.join("notes.jpg"), b"this is not a jpeg").unwrap();
    let png = std::fs::read(room().join("images/frame_0006.png")).unwrap();
    std::fs::write(dir.join("truncated.png"), &png[..png.len() / 3]).unwrap();
    // Mixed size (view 7 at 240x180) and a huge one (view 6 upscaled to 1600x1200).
    let v7 = image::open(room().join("images/frame_0007.png")).unwrap();
    v7.resize_exact(240, 180, image::imageops::FilterType::Triangle)
        .save(dir.join("small.png"))
        .unwrap();
    image::open(room().join("images/frame_0006.png"))
        .unwrap()
        .resize_exact(1600, 1200, image::imageops::FilterType::Triangle)
        .save(dir.join("huge.png"))
        .unwrap();
    // An unrelated image: noise.
    let mut rng = sfm_core::rng::Rng::new(9);
    image::RgbImage::from_fn(320, 240, |_, _| image::Rgb([rng.below(256) as u8; 3]))
        .save(dir.join("unrelated.png"))
        .unwrap();
    let out = tmp.path().join("scene.ply");
    let o = sfm(&[
        "reconstruct",
        dir.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--quality",
        "draft",
        "--max-image-size",
        "320",
        "--camera-model",
        "pinhole",
    ]);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("notes.jpg") && err.contains("truncated.png"),
        "{err}"
    );
    assert!(err.contains("unrelated.png"), "{err}");
    assert!(out.is_file());
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("scene.sfm/report.json")).unwrap())
            .unwrap();
    assert_eq!(report["skipped"].as_array().unwrap().len(), 2, "{report}");
    assert_eq!(
        report["unregistered"],
        serde_json::json!(["unrelated.png"]),
        "{report}"
    );
    assert_eq!(report["registered"], 8, "{report}");
}

#[test]
fn stage_subcommands_run_the_pipeline_stage_by_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let ws = tmp.path().join("ws");
    let ws_s = ws.to_str().unwrap();
    let images = room().join("images");
    let common = ["--intrinsics", K, "--quality", "draft"];
    let run = |cmd: &str, extra: &[&str]| {
        let mut args = vec![cmd, ws_s];
        args.extend_from_slice(extra);
        args.extend_from_slice(&common);
        let o = sfm(&args);
        assert!(o.status.success(), "{cmd}: {}", stderr(&o));
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(ws.join("report.json")).unwrap()).unwrap();
        report["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| {
                (
                    s["name"].as_str().unwrap().to_string(),
                    s["reused"].as_bool().unwrap(),
                )
            })
            .collect::<Vec<_>>()
    };
    let names = |v: &[(String, bool)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    let f = run("features", &["--photos", images.to_str().unwrap()]);
    assert_eq!(names(&f), ["load", "features"]);
    assert!(ws.join("features/frame_0000.sift").is_file());
    assert!(!ws.join("sparse").exists());
    // The photo folder comes from the manifest from now on.
    let i = run("init", &[]);
    assert_eq!(names(&i), ["load", "features", "match", "init"]);
    assert!(i[1].1, "features reused: {i:?}");
    assert!(ws.join("sparse/images.txt").is_file());
    let m = run("mesh", &[]);
    assert_eq!(
        names(&m),
        ["load", "features", "match", "init", "refine", "fuse", "mesh"]
    );
    assert!(m[1].1 && m[2].1 && m[3].1, "{m:?}");
    assert!(ws.join("mesh.glb").is_file() && ws.join("points.ply").is_file());
    assert!(ws.join("depth/frame_0000.npy").is_file() && ws.join("refined/images.txt").is_file());
    // Without a workspace manifest the photo folder must be given.
    let o = sfm(&["match", tmp.path().join("nothing").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--photos"), "{}", stderr(&o));
}

#[test]
fn a_killed_run_resumes_to_the_same_result() {
    let tmp = tempfile::tempdir().unwrap();
    let images = room().join("images");
    let args = |ws: &Path| -> Vec<String> {
        [
            "reconstruct",
            images.to_str().unwrap(),
            "-o",
            ws.with_extension("ply").to_str().unwrap(),
            "--workspace",
            ws.to_str().unwrap(),
            "--intrinsics",
            K,
            "--quality",
            "draft",
            "-q",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let clean = tmp.path().join("clean");
    let o = Command::new(env!("CARGO_BIN_EXE_sfm"))
        .args(args(&clean))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    // Kill a run twice at different moments (SIGKILL: no cleanup), then let it finish.
    let killed = tmp.path().join("killed");
    for wait_ms in [1500u64, 4000] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_sfm"))
            .args(args(&killed))
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(wait_ms));
        let _ = child.kill();
        let _ = child.wait();
        // Whatever exists is a complete file: the manifest, if written, parses.
        if let Ok(bytes) = std::fs::read(killed.join("manifest.json")) {
            serde_json::from_slice::<serde_json::Value>(&bytes).unwrap();
        }
    }
    let o = Command::new(env!("CARGO_BIN_EXE_sfm"))
        .args(args(&killed))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let a = std::fs::read(clean.with_extension("ply")).unwrap();
    let b = std::fs::read(killed.with_extension("ply")).unwrap();
    assert!(
        a == b,
        "fused clouds differ after resuming ({} vs {} bytes)",
        a.len(),
        b.len()
    );
    assert_eq!(
        std::fs::read(clean.join("sparse/images.txt")).unwrap(),
        std::fs::read(killed.join("sparse/images.txt")).unwrap()
    );
}

/// `sfm weights convert` on a checkpoint that `torch.save` wrote in the official format (a part of PSNet;
/// crates/deepsfm/src/nn/checkpoint_tests.rs checks its layers against PyTorch): the file is read, its
/// keys are checked against the official networks, and what is missing is one line, exit 2, no output.
#[test]
fn weights_convert_reads_a_torch_checkpoint_and_names_what_it_lacks() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("official.safetensors");
    let part = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../deepsfm/tests/fixtures/official_subset.pth.tar");
    let part = part.to_str().unwrap();
    let o = sfm(&[
        "weights",
        "convert",
        "--depth",
        part,
        "--pose",
        part,
        "-o",
        out.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    // The official nets have 364 + 393 tensors; the part holds 71 of the depth net's, and given as the
    // pose checkpoint 54 of its names exist in PoseNet (7 of another shape): 293 + 339 = 632 missing.
    assert!(
        err.contains("official_subset.pth.tar")
            && err.contains("632 missing (depth.convs.0.0.weight"),
        "{err}"
    );
    assert!(
        err.contains("7 of the wrong shape (pose.classify.0.0.weight is [32, 32, 3, 3, 3]"),
        "{err}"
    );
    assert!(!out.exists(), "no output after a failure");
}

#[test]
fn the_learned_refiner_runs_with_the_embedded_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let ply = tmp.path().join("scene.ply");
    let ws = tmp.path().join("ws");
    let images = room().join("images");
    let mut args: Vec<&str> = vec![
        "reconstruct",
        images.to_str().unwrap(),
        "-o",
        ply.to_str().unwrap(),
        "--workspace",
        ws.to_str().unwrap(),
        "--intrinsics",
        K,
        "--refiner",
        "learned",
        "--iterations",
        "1",
        "--quality",
        "draft",
    ];
    let o = sfm(&args);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["registered"], 8, "{report}");
    let refinement = report["refinement"].as_array().unwrap();
    assert_eq!(refinement.len(), 2, "initial sweep + 1 learned iteration");
    // The learned iteration produced depth for most pixels and the cloud was fused from it.
    assert!(
        refinement[1]["valid_fraction"].as_f64().unwrap() > 0.3,
        "{report}"
    );
    assert!(report["fused_points"].as_u64().unwrap() > 1000, "{report}");
    // The embedded file's pose subnet is trained, but like the classical search it runs only where poses
    // are refined (known poses, with --pose-subnet): our SfM's poses are kept.
    assert_eq!(
        refinement[1]["median_rotation_change_deg"].as_f64(),
        Some(0.0),
        "{report}"
    );
    // `--min-confidence 0` keeps every pixel of the net's output: the refine stage reruns (the threshold
    // is in its key) and covers more than the default 0.8 did.
    args.extend(["--min-confidence", "0"]);
    let o = sfm(&args);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let every: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.join("report.json")).unwrap()).unwrap();
    let fraction = |r: &serde_json::Value| r["refinement"][1]["valid_fraction"].as_f64().unwrap();
    assert!(fraction(&every) > fraction(&report), "{every} {report}");
    args.pop();
    args.push("1.5");
    let o = sfm(&args);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--min-confidence"), "{}", stderr(&o));
}

#[test]
fn colmap_binary_models_are_exported_read_for_known_poses_and_refused_when_corrupt() {
    let tmp = tempfile::tempdir().unwrap();
    let bin = tmp.path().join("bin");
    let o = sfm(&[
        "-q",
        "export",
        room().to_str().unwrap(),
        "--colmap",
        bin.to_str().unwrap(),
        "--binary",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    for f in [
        "cameras.bin",
        "images.bin",
        "points3D.bin",
        "rigs.bin",
        "frames.bin",
    ] {
        assert!(bin.join(f).is_file(), "{f}");
    }
    // The binary export of the true model scores as the truth.
    let o = sfm(&[
        "eval",
        bin.to_str().unwrap(),
        "--gt",
        room().to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let eval: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(eval["poses"]["registered"], 8);
    assert!(
        eval["poses"]["rotation_median_deg"].as_f64().unwrap() < 1e-9,
        "{eval}"
    );
    // It is a known-poses input as the text model is.
    let photos = tmp.path().join("photos");
    copy_images(&photos, 8);
    let out = tmp.path().join("known.ply");
    let o = sfm(&[
        "-q",
        "reconstruct",
        photos.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--poses",
        bin.to_str().unwrap(),
        "--quality",
        "draft",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(out.is_file());
    // A corrupt images.bin: one line naming it, exit code 2, nothing written.
    let images = bin.join("images.bin");
    let bytes = std::fs::read(&images).unwrap();
    std::fs::write(&images, &bytes[..bytes.len() / 2]).unwrap();
    let out = tmp.path().join("corrupt.ply");
    let o = sfm(&[
        "reconstruct",
        photos.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--poses",
        bin.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("images.bin") && err.lines().count() == 1,
        "{err}"
    );
    assert!(!out.exists() && !tmp.path().join("corrupt.sfm").exists());
}

/// A turntable: the orbit preset's table and objects (pixels whose world point lies above the floor within
/// 2 m of the centre) pasted over one fixed frame of the room preset, so the background stays still while
/// the object turns. Writes `photos/`, `masks/NAME.png` (COLMAP's convention: 255 on the object) and the
/// truth (the object's frame) in `gt/`.
fn turntable(dir: &Path) {
    const W: u32 = 640;
    const H: u32 = 480;
    let gt = dir.join("gt");
    let orbit = SyntheticScene::preset(
        SceneKind::Orbit,
        &SceneOptions {
            views: 10,
            width: W,
            height: H,
            // 6.7 degrees apart: the object alone is little texture (at 13 degrees apart our mapper
            // registers three of the ten views flipped, masks or not).
            orbit_arc_deg: 60.0,
            ..Default::default()
        },
    )
    .unwrap();
    write_dataset(&orbit, &gt).unwrap();
    let room_dir = dir.join("room");
    let room = SyntheticScene::preset(
        SceneKind::Room,
        &SceneOptions {
            views: 2,
            width: W,
            height: H,
            ..Default::default()
        },
    )
    .unwrap();
    write_dataset(&room, &room_dir).unwrap();
    let background = image::open(room_dir.join("images/frame_0000.png"))
        .unwrap()
        .into_rgb8();
    let model = sfm_core::io::colmap::read_text_model(&gt.join("sparse")).unwrap();
    for sub in ["photos", "masks"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    for view in model.views.values() {
        let camera = model.cameras[&view.camera_id];
        let world_from_cam = view.cam_from_world.unwrap().inverse();
        let stem = view.name.trim_end_matches(".png");
        let depth =
            sfm_core::io::npy::read_depth_npy(&gt.join(format!("depth/{stem}.npy"))).unwrap();
        let photo = image::open(gt.join("images").join(&view.name))
            .unwrap()
            .into_rgb8();
        let mut out = background.clone();
        let mut mask = image::GrayImage::new(W, H);
        for y in 0..H {
            for x in 0..W {
                let d = depth.depth[(y * W + x) as usize];
                let ray = camera.ray_in_cam(nalgebra::Point2::new(
                    f64::from(x) + 0.5,
                    f64::from(y) + 0.5,
                ));
                let p = world_from_cam.transform_vector_point(&(ray * f64::from(d)));
                if d > 0.0 && p.z > 0.02 && p.x.hypot(p.y) < 2.0 {
                    out.put_pixel(x, y, *photo.get_pixel(x, y));
                    mask.put_pixel(x, y, image::Luma([255]));
                }
            }
        }
        out.save(dir.join("photos").join(&view.name)).unwrap();
        mask.save(dir.join("masks").join(format!("{}.png", view.name)))
            .unwrap();
    }
}

/// Rotation median (degrees) and registered views of a workspace against `gt`.
fn pose_errors(ws: &Path, gt: &Path) -> (f64, u64) {
    let o = sfm(&["eval", ws.to_str().unwrap(), "--gt", gt.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    (
        e["poses"]["rotation_median_deg"]
            .as_f64()
            .unwrap_or(f64::INFINITY),
        e["poses"]["registered"].as_u64().unwrap(),
    )
}

#[test]
fn masks_reconstruct_a_turntable_object_that_the_static_background_would_hide() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    turntable(t);
    let (photos, masks, gt) = (t.join("photos"), t.join("masks"), t.join("gt"));
    let init = |ws: &Path, masks: Option<&Path>| {
        let mut args = vec![
            "-q".to_string(),
            "init".into(),
            ws.display().to_string(),
            "--photos".into(),
            photos.display().to_string(),
        ];
        if let Some(m) = masks {
            args.extend(["--masks".into(), m.display().to_string()]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        sfm(&args)
    };
    let with = t.join("with.sfm");
    let o = init(&with, Some(&masks));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let (rot_with, reg_with) = pose_errors(&with, &gt);
    // Without masks the still background outweighs the object: the views come out (nearly) unmoved, or
    // do not register at all.
    let without = t.join("without.sfm");
    let o = init(&without, None);
    let (rot_without, reg_without) = if o.status.code() == Some(0) {
        pose_errors(&without, &gt)
    } else {
        (f64::INFINITY, 0)
    };
    eprintln!("turntable: with masks {reg_with}/10 at {rot_with:.3} deg, without {reg_without}/10 at {rot_without:.3} deg");
    assert!(
        reg_with >= 9 && rot_with < 0.5,
        "with masks: {reg_with} views, {rot_with} deg"
    );
    assert!(
        rot_without > 10.0 * rot_with.max(0.1),
        "without masks: {reg_without} views, {rot_without} deg"
    );

    // A missing mask and a mask of the wrong size: one line naming the file, exit 2, nothing written.
    let check = |masks: &Path, needle: &str| {
        let ws = t.join("bad.sfm");
        let o = init(&ws, Some(masks));
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(needle) && err.lines().count() == 1, "{err}");
        assert!(!ws.exists(), "{err}");
    };
    let missing = t.join("missing");
    std::fs::create_dir_all(&missing).unwrap();
    check(&missing, "frame_0000.png.png");
    let small = t.join("small");
    std::fs::create_dir_all(&small).unwrap();
    for e in std::fs::read_dir(&masks).unwrap() {
        let p = e.unwrap().path();
        image::GrayImage::new(100, 100)
            .save(small.join(p.file_name().unwrap()))
            .unwrap();
    }
    check(&small, "mask is 100x100");
}

#[test]
fn an_image_list_and_sequential_matching_choose_the_photos_and_pairs() {
    let tmp = tempfile::tempdir().unwrap();
    let list = tmp.path().join("list.txt");
    std::fs::write(
        &list,
        "# five of the eight\nframe_0000.png\nframe_0001.png\n\nframe_0002.png\nframe_0003.png\nframe_0004.png\n",
    )
    .unwrap();
    let ws = tmp.path().join("ws");
    let photos = room().join("images");
    let o = sfm(&[
        "-q",
        "match",
        ws.to_str().unwrap(),
        "--photos",
        photos.to_str().unwrap(),
        "--image-list",
        list.to_str().unwrap(),
        "--matching",
        "sequential",
        "--intrinsics",
        K,
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["images"], 5, "{report}");
    // Five photos, each with its ten neighbours: all 10 pairs (exhaustive would be the same here; the
    // pair count is what the option changes on longer sequences, tested in sfm-features).
    assert_eq!(report["putative_pairs"], 10, "{report}");
    std::fs::write(&list, "frame_0000.png\nnot_there.png\n").unwrap();
    let o = sfm(&[
        "match",
        tmp.path().join("ws2").to_str().unwrap(),
        "--photos",
        photos.to_str().unwrap(),
        "--image-list",
        list.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("not_there.png") && err.lines().count() == 1,
        "{err}"
    );
}

#[test]
fn the_global_mapper_registers_the_room_as_the_incremental_one_does() {
    let tmp = tempfile::tempdir().unwrap();
    let photos = room().join("images");
    let mut errors = Vec::new();
    for mapper in ["incremental", "global"] {
        let ws = tmp.path().join(mapper);
        let o = sfm(&[
            "-q",
            "init",
            ws.to_str().unwrap(),
            "--photos",
            photos.to_str().unwrap(),
            "--intrinsics",
            K,
            "--mapper",
            mapper,
        ]);
        assert_eq!(o.status.code(), Some(0), "{mapper}: {}", stderr(&o));
        errors.push(pose_errors(&ws, room()));
    }
    eprintln!(
        "rotation median, registered: incremental {:?}, global {:?}",
        errors[0], errors[1]
    );
    assert_eq!(errors[1].1, 8);
    // Measured 2026-12-25: 0.225° global, 0.298° incremental (the synthetic room is small and coarse).
    assert!(
        errors[1].0 < 0.35 && errors[1].0 < 1.5 * errors[0].0,
        "{errors:?}"
    );
    let o = sfm(&[
        "init",
        tmp.path().join("bad").to_str().unwrap(),
        "--photos",
        photos.to_str().unwrap(),
        "--mapper",
        "glomap",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn export_writes_the_model_at_the_photos_resolution_and_an_undistorted_workspace() {
    let tmp = tempfile::tempdir().unwrap();
    let ws = tmp.path().join("ws");
    let photos = room().join("images");
    // SfM at half the photos' size.
    let o = sfm(&[
        "-q",
        "init",
        ws.to_str().unwrap(),
        "--photos",
        photos.to_str().unwrap(),
        "--max-image-size",
        "160",
        "--intrinsics",
        K,
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let (full, und) = (tmp.path().join("full"), tmp.path().join("und"));
    let o = sfm(&[
        "-q",
        "export",
        ws.to_str().unwrap(),
        "--colmap",
        full.to_str().unwrap(),
        "--undistorted",
        und.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let model = sfm_core::io::colmap::read_model(&full).unwrap();
    let camera = model.cameras.values().next().unwrap();
    assert_eq!(camera.size(), (320, 240));
    assert!(
        (camera.focal_lengths().0 - 262.5).abs() < 1e-9,
        "{camera:?}"
    );
    // The observations are in the photos' pixels: they reproject there.
    let rmse = model.reprojection_rmse_px().unwrap();
    assert!(rmse < 1.5, "{rmse}");
    // The undistorted workspace: every registered photo, a PINHOLE model, nerfstudio's frames.
    let und_model = sfm_core::io::colmap::read_model(&und.join("sparse")).unwrap();
    assert_eq!(
        und_model.cameras.values().next().unwrap().model_name(),
        "PINHOLE"
    );
    let n = model.num_registered();
    assert_eq!(std::fs::read_dir(und.join("images")).unwrap().count(), n);
    let img = image::open(und.join("images/frame_0000.png")).unwrap();
    assert_eq!((img.width(), img.height()), (320, 240));
    let t: serde_json::Value =
        serde_json::from_slice(&std::fs::read(und.join("transforms.json")).unwrap()).unwrap();
    assert_eq!(t["frames"].as_array().unwrap().len(), n);
    assert_eq!(t["frames"][0]["w"], 320);
}

/// A JPEG of `rgb` whose EXIF records this GPS position (degrees, metres).
fn jpeg_with_gps(rgb: &image::RgbImage, path: &Path, (lat, lon, alt): (f64, f64, f64)) {
    use exif::{Field, In, Rational, Tag, Value};
    let dms = |v: f64| {
        let v = v.abs();
        let (d, m) = (v.floor(), (v.fract() * 60.0).floor());
        let s = ((v - d) * 60.0 - m) * 60.0;
        Value::Rational(vec![
            Rational {
                num: d as u32,
                denom: 1,
            },
            Rational {
                num: m as u32,
                denom: 1,
            },
            Rational {
                num: (s * 1e6).round() as u32,
                denom: 1_000_000,
            },
        ])
    };
    let ascii = |s: &str| Value::Ascii(vec![s.as_bytes().to_vec()]);
    let field = |tag, value| Field {
        tag,
        ifd_num: In::PRIMARY,
        value,
    };
    let fields = [
        field(
            Tag::GPSLatitudeRef,
            ascii(if lat < 0.0 { "S" } else { "N" }),
        ),
        field(Tag::GPSLatitude, dms(lat)),
        field(
            Tag::GPSLongitudeRef,
            ascii(if lon < 0.0 { "W" } else { "E" }),
        ),
        field(Tag::GPSLongitude, dms(lon)),
        field(
            Tag::GPSAltitude,
            Value::Rational(vec![Rational {
                num: (alt * 1000.0).round() as u32,
                denom: 1000,
            }]),
        ),
    ];
    let mut writer = exif::experimental::Writer::new();
    for f in &fields {
        writer.push_field(f);
    }
    let mut tiff = std::io::Cursor::new(Vec::new());
    writer.write(&mut tiff, true).unwrap();
    let tiff = tiff.into_inner();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
        .encode_image(rgb)
        .unwrap();
    let mut out = jpeg[..2].to_vec();
    out.extend_from_slice(&[0xff, 0xe1]);
    out.extend_from_slice(&u16::try_from(tiff.len() + 8).unwrap().to_be_bytes());
    out.extend_from_slice(b"Exif\0\0");
    out.extend_from_slice(&tiff);
    out.extend_from_slice(&jpeg[2..]);
    std::fs::write(path, out).unwrap();
}

#[test]
fn gps_in_exif_puts_the_model_in_a_local_east_north_up_frame() {
    use sfm_core::geo::{EnuFrame, Geodetic};
    let tmp = tempfile::tempdir().unwrap();
    let photos = tmp.path().join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    // The room's true camera centres, turned 30 degrees about up and moved, as ENU positions near Zurich.
    let truth = sfm_core::io::colmap::read_text_model(&room().join("sparse")).unwrap();
    let place = EnuFrame::new(Geodetic {
        latitude_deg: 47.0,
        longitude_deg: 8.0,
        height_m: 400.0,
    });
    let turn =
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), 30f64.to_radians());
    let mut gps = Vec::new();
    for view in truth.views.values() {
        let centre = view.cam_from_world.unwrap().inverse().translation;
        let g = place.geodetic(&(turn * centre + nalgebra::Vector3::new(10.0, 20.0, 5.0)));
        let rgb = image::open(room().join("images").join(&view.name))
            .unwrap()
            .into_rgb8();
        let name = view.name.replace(".png", ".jpg");
        jpeg_with_gps(
            &rgb,
            &photos.join(&name),
            (g.latitude_deg, g.longitude_deg, g.height_m),
        );
        gps.push((name, g));
    }
    let ws = tmp.path().join("ws");
    let o = sfm(&[
        "-q",
        "init",
        ws.to_str().unwrap(),
        "--photos",
        photos.to_str().unwrap(),
        "--intrinsics",
        K,
        "--gps-prior",
        "5",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let geo: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.join("georeference.json")).unwrap()).unwrap();
    assert_eq!(geo["photos_fitted"], 8, "{geo}");
    assert_eq!(geo["roll_from"], "gps", "{geo}");
    assert!(geo["rms_m"].as_f64().unwrap() < 0.02, "{geo}");
    // The model's cameras sit at their GPS positions in the frame the file names.
    let frame = EnuFrame::new(Geodetic {
        latitude_deg: geo["origin_latitude_deg"].as_f64().unwrap(),
        longitude_deg: geo["origin_longitude_deg"].as_f64().unwrap(),
        height_m: geo["origin_height_m"].as_f64().unwrap(),
    });
    let model = sfm_core::io::colmap::read_model(&ws.join("sparse")).unwrap();
    let mut worst = 0.0f64;
    for (name, g) in &gps {
        let (_, view) = model.view_by_name(name).unwrap();
        let centre = view.cam_from_world.unwrap().inverse().translation;
        worst = worst.max((centre - frame.enu(g)).norm());
    }
    assert!(worst < 0.03, "a camera {worst} m from its GPS position");
    // `--gps-prior 5` adjusts with the GPS as a 5 m prior after the similarity; the default does not.
    assert_eq!(geo["prior_std_m"], 5.0, "{geo}");
    assert!(geo["similarity_rms_m"].as_f64().unwrap() < 0.02, "{geo}");
    let off = tmp.path().join("off");
    let o = sfm(&[
        "-q",
        "init",
        off.to_str().unwrap(),
        "--photos",
        photos.to_str().unwrap(),
        "--intrinsics",
        K,
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let geo: serde_json::Value =
        serde_json::from_slice(&std::fs::read(off.join("georeference.json")).unwrap()).unwrap();
    assert!(geo["prior_std_m"].is_null(), "{geo}");
    assert_eq!(geo["rms_m"], geo["similarity_rms_m"], "{geo}");
    // Spatial matching: the photos' nearest by GPS (all 28 pairs of 8 photos with 20 neighbours each);
    // photos without GPS are refused before any stage.
    let spatial = tmp.path().join("spatial");
    let o = sfm(&[
        "-q",
        "init",
        spatial.to_str().unwrap(),
        "--photos",
        photos.to_str().unwrap(),
        "--intrinsics",
        K,
        "--matching",
        "spatial",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(spatial.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["putative_pairs"], 28, "{report}");
    let no_gps = tmp.path().join("no-gps");
    let o = sfm(&[
        "-q",
        "init",
        no_gps.to_str().unwrap(),
        "--photos",
        room().join("images").to_str().unwrap(),
        "--matching",
        "spatial",
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("frame_0000.png: no GPS position in its EXIF") && err.lines().count() == 1,
        "{err}"
    );
    assert!(!no_gps.join("features").exists());
    let o = sfm(&["init", off.to_str().unwrap(), "--gps-prior", "0"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("neither a positive number of metres nor 'off'"));
}
