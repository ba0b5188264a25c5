//! Trains the learned refinement networks on rendered samples (see `sfm_deepsfm::train`).
//!
//!     cargo run --release -p sfm-deepsfm --example train -- --out weights/lite.safetensors \
//!         [--config lite] [--net both|depth|pose] [--steps 5000] [--lr 1e-3] [--seed 1] \
//!         [--checkpoint-every 100] [--validate-every 250] [--resume] [--repeat-sample] [--pose-noise R,T]
//!         [--log-range X] [--depth-sigma X] [--source-rotation RAD] [--init perturbed|sweep] [--huber-beta X]
//!         [--zncc-radius R] [--zncc-window follows|fronto|slanted] [--align-cost] [--pose-zncc-radius R] [--pose-rounds N] [--pose-depth-from WEIGHTS[,PASSES]] [--sweep-at-init-pose [--sources-at-init-pose]] [--pose-pair] [--pose-pivot] [--pivot-noise F] [--settled F] [--size WxH] [--focal LO,HI] [--unroll P] [--unroll-passes N] [--precise F[,SIGMA]] [--from WEIGHTS]
//!
//! `--pose-pair` trains the pose steps on one reference–source pair with the correction relative to that
//! source's initial pose (`DataOptions::pose_pair`). `--pose-pivot` turns the rotation hypotheses about the
//! point at the reference's median depth (`PoseNetConfig::pivot`); `--pivot-noise F` turns that fraction of
//! the samples' reference errors about that point (`InitNoise::pivot_fraction`); `--settled F` scales that
//! fraction's pose errors down by 0.02–0.3, the grid kept (`InitNoise::settled_fraction`). `--repeat-sample` trains on one sample over and over (a check that the net can fit it at all).
//! `--pose-noise R,T` draws the reference corrections within ±R rad per axis and ±T·‖t‖ and sets the pose
//! net's hypothesis grid to the same range (default 0.02,0.1 with the lite grid). `--init sweep` takes the
//! initial depths from the refinement's plane sweep instead of the perturbed truth; `--huber-beta` sets the
//! depth loss's transition (network units, default 0.1). `--zncc-radius R` gives the depth net the
//! full-resolution photometric channel with (2R+1)² windows (`DepthNetConfig::zncc_radius`), `--pose-zncc-radius R` the pose net
//! (`PoseNetConfig::zncc_radius`). `--size` sets the sample size (default 160x128), `--focal` the focal
//! length's range in widths (default 0.7,1.1); `--unroll P` trains that fraction of depth steps on the
//! net's second pass from its own output, `--unroll-passes N` on a pass after 1..=N detached passes of its
//! own (default 1); `--precise F,S` sets the swept pixels of that fraction of samples to the truth with an
//! error of up to S (default 0.01; `InitNoise::precise_fraction`); `--from` starts from a weights file's values with a fresh optimiser
//! (fine-tuning).
//!
//! Writes OUT (weights only, with the validation figures and sample options in its metadata), OUT.ckpt (weights + optimiser
//! state, for `--resume`), OUT.csv (one row per step, validation columns every `--validate-every` steps)
//! and OUT.png (training and validation curves).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use sfm_deepsfm::nn::NetConfig;
use sfm_deepsfm::train::{TrainNet, TrainOptions, Trainer, Validation};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn with_ext(path: &Path, ext: &str) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(ext);
    PathBuf::from(s)
}

/// Draws the curves: left the moving-average training losses, right the validation abs_rel and rotation
/// error relative to their first value.
fn plot(rows: &[(usize, f64, f64)], vals: &[(usize, Validation)], path: &Path) {
    let (w, h) = (900u32, 360u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let mut line = |pts: &[(f64, f64)], x0: u32, color: [u8; 3]| {
        let (pw, ph) = (w / 2 - 40, h - 40);
        let (xmin, xmax) = pts
            .iter()
            .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
        let (ymin, ymax) = pts
            .iter()
            .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
        let map = |p: &(f64, f64)| {
            let x = x0 as f64 + 20.0 + (p.0 - xmin) / (xmax - xmin).max(1e-12) * pw as f64;
            let y = 20.0 + (1.0 - (p.1 - ymin) / (ymax - ymin).max(1e-12)) * ph as f64;
            (x, y)
        };
        for pair in pts.windows(2) {
            let (a, b) = (map(&pair[0]), map(&pair[1]));
            let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) as usize).max(1);
            for i in 0..=n {
                let t = i as f64 / n as f64;
                let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
                if x >= 0.0 && y >= 0.0 && (x as u32) < w && (y as u32) < h {
                    img.put_pixel(x as u32, y as u32, image::Rgb(color));
                }
            }
        }
    };
    let smooth = |sel: &dyn Fn(&(usize, f64, f64)) -> f64| -> Vec<(f64, f64)> {
        let v: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| sel(r).is_finite())
            .map(|r| (r.0 as f64, sel(r)))
            .collect();
        let k = (v.len() / 50).max(1);
        v.chunks(k)
            .map(|c| {
                (
                    c[c.len() / 2].0,
                    c.iter().map(|p| p.1).sum::<f64>() / c.len() as f64,
                )
            })
            .collect()
    };
    let d = smooth(&|r| r.1);
    let p = smooth(&|r| r.2);
    if d.len() > 1 {
        line(&d, 0, [200, 30, 30]);
    }
    if p.len() > 1 {
        line(&p, 0, [30, 30, 200]);
    }
    if vals.len() > 1 {
        let a: Vec<(f64, f64)> = vals.iter().map(|(s, v)| (*s as f64, v.abs_rel)).collect();
        let r: Vec<(f64, f64)> = vals
            .iter()
            .map(|(s, v)| (*s as f64, v.rotation_deg))
            .collect();
        line(&a, w / 2, [200, 30, 30]);
        line(&r, w / 2, [30, 30, 200]);
    }
    let _ = img.save(path);
}

/// Every option this command reads; anything else is a typo or an option of another build.
const OPTIONS: &[&str] = &[
    "--align-cost",
    "--checkpoint-every",
    "--config",
    "--depth-sigma",
    "--feature-stride",
    "--focal",
    "--from",
    "--huber-beta",
    "--init",
    "--log-range",
    "--lr",
    "--net",
    "--out",
    "--pivot-noise",
    "--settled",
    "--pose-noise",
    "--pose-pair",
    "--pose-pivot",
    "--pose-depth-from",
    "--pose-rounds",
    "--pose-zncc-radius",
    "--precise",
    "--repeat-sample",
    "--resume",
    "--seed",
    "--size",
    "--source-rotation",
    "--sources-at-init-pose",
    "--steps",
    "--sweep-at-init-pose",
    "--unroll",
    "--unroll-passes",
    "--validate-every",
    "--zncc-radius",
    "--zncc-window",
];

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(bad) = args
        .iter()
        .find(|a| a.starts_with("--") && !OPTIONS.contains(&a.as_str()))
    {
        eprintln!("train: unknown option {bad}");
        std::process::exit(2);
    }
    let get = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let out = PathBuf::from(get("--out").expect("--out PATH"));
    let config = NetConfig::by_name(&get("--config").unwrap_or_else(|| "lite".into()))
        .expect("--config lite|official");
    let net = match get("--net").as_deref() {
        Some("depth") => TrainNet::Depth,
        Some("pose") => TrainNet::Pose,
        _ => TrainNet::Both,
    };
    let mut options = TrainOptions {
        net,
        ..TrainOptions::default()
    };
    options.data.near_depth = config.near_depth;
    options.config = config;
    if let Some(s) = get("--steps") {
        options.steps = s.parse().expect("--steps N");
    }
    if let Some(s) = get("--lr") {
        options.learning_rate = s.parse().expect("--lr X");
    }
    if let Some(s) = get("--seed") {
        options.seed = s.parse().expect("--seed N");
    }
    options.repeat_sample = args.iter().any(|a| a == "--repeat-sample");
    if let Some(s) = get("--pose-noise") {
        // Reference corrections within ±R rad per axis and ±T·‖t‖, with the P-CV grid (3 per axis:
        // 0, ±2·std/3) spanning the same range.
        let (r, t) = s.split_once(',').expect("--pose-noise R,T");
        let (r, t): (f64, f64) = (r.parse().expect("R"), t.parse().expect("T"));
        options.data.noise.reference_rotation = r;
        options.data.noise.reference_translation = t;
        let n = options.config.pose.per_axis as f64;
        let half_span = (n - 1.0) / n; // largest grid value in units of std
        options.config.pose.std_rot = r / half_span;
        options.config.pose.std_tr = t / half_span;
    }
    if let Some(s) = get("--log-range") {
        // Half-width of the lite depth hypotheses around the current depth (log-depth).
        let r: f64 = s.parse().expect("--log-range X");
        options.config.depth.hypotheses =
            sfm_deepsfm::nn::DepthHypotheses::AroundCurrent { log_range: r };
    }
    if let Some(s) = get("--feature-stride") {
        // 4 (official) or 2: the D-CV at half instead of quarter resolution.
        let stride: usize = s.parse().expect("--feature-stride 2|4");
        options.config = options.config.clone().with_feature_stride(stride);
    }
    if let Some(s) = get("--zncc-radius") {
        options.config.depth.zncc_radius = s.parse().expect("--zncc-radius R");
    }
    if let Some(s) = get("--zncc-window") {
        // How the photometric channel warps its windows (DepthNetConfig::zncc_window).
        options.config.depth.zncc_window =
            s.parse().unwrap_or_else(|e| panic!("--zncc-window: {e}"));
    }
    if args.iter().any(|a| a == "--align-cost") {
        // Re-index the upsampled cost to each pixel's own centre (DepthNetConfig::align_cost).
        options.config.depth.align_cost = true;
    }
    if args.iter().any(|a| a == "--sweep-at-init-pose") {
        // The initial sweep with the reference at its perturbed pose, as the loop's depths are.
        options.data.noise.sweep_at_init_pose = true;
    }
    if args.iter().any(|a| a == "--sources-at-init-pose") {
        // ... and the sources at theirs: every view off by its own error, as in the loop.
        assert!(
            options.data.noise.sweep_at_init_pose,
            "--sources-at-init-pose needs --sweep-at-init-pose"
        );
        options.data.noise.sources_at_init_pose = true;
    }
    if args.iter().any(|a| a == "--pose-pair") {
        // Pose steps on one reference-source pair, the correction relative to that source (what pose
        // averaging asks of each pair search).
        options.data.pose_pair = true;
    }
    if args.iter().any(|a| a == "--pose-pivot") {
        // Rotation hypotheses about the point at the reference's median depth (`PoseNetConfig::pivot`).
        options.config.pose.pivot = true;
    }
    if let Some(s) = get("--pivot-noise") {
        options.data.noise.pivot_fraction = s.parse().expect("--pivot-noise F");
    }
    if let Some(s) = get("--settled") {
        // That fraction of samples with their pose errors scaled down, the grid not (`InitNoise::settled_fraction`).
        options.data.noise.settled_fraction = s.parse().expect("--settled F");
    }
    if let Some(s) = get("--pose-zncc-radius") {
        options.config.pose.zncc_radius = s.parse().expect("--pose-zncc-radius R");
    }
    if let Some(s) = get("--pose-rounds") {
        // The pose net's passes per loop iteration, each on grids a third of the last; samples drawn
        // for every pass.
        let n: usize = s.parse().expect("--pose-rounds N");
        options.config.pose.rounds = n.max(1);
        options.data.noise.pose_rounds = n.max(1);
    }
    if let Some(s) = get("--size") {
        let (w, h) = s.split_once('x').expect("--size WxH");
        options.data.width = w.parse().expect("W");
        options.data.height = h.parse().expect("H");
    }
    if let Some(s) = get("--depth-sigma") {
        options.data.noise.depth_sigma = s.parse().expect("--depth-sigma X");
    }
    if let Some(s) = get("--init") {
        // Initial depths: the perturbed truth (default) or the refinement's initial plane sweep.
        options.data.noise.depth_source = match s.as_str() {
            "perturbed" => sfm_deepsfm::train::data::InitDepth::Perturbed,
            "sweep" => sfm_deepsfm::train::data::InitDepth::PlaneSweep,
            _ => panic!("--init perturbed|sweep"),
        };
    }
    if let Some(s) = get("--huber-beta") {
        options.huber_beta = s.parse().expect("--huber-beta X (network units)");
    }
    if let Some(s) = get("--focal") {
        // Focal length range in multiples of the width, e.g. 1.2,2.2 (the default is 0.7,1.1).
        let (a, b) = s.split_once(',').expect("--focal LO,HI");
        options.data.focal_widths = (a.parse().expect("LO"), b.parse().expect("HI"));
    }
    if let Some(s) = get("--unroll") {
        options.unroll_fraction = s.parse().expect("--unroll FRACTION");
    }
    if let Some(s) = get("--precise") {
        // FRACTION[,SIGMA]: that fraction of sweep samples gets the truth at the swept pixels.
        let mut it = s.split(',');
        let noise = &mut options.data.noise;
        noise.precise_fraction = it
            .next()
            .and_then(|x| x.parse().ok())
            .expect("--precise F[,S]");
        if let Some(x) = it.next() {
            noise.precise_sigma = x.parse().expect("--precise F,SIGMA");
        }
    }
    if let Some(s) = get("--unroll-passes") {
        options.unroll_passes = s.parse().expect("--unroll-passes N");
    }
    if let Some(s) = get("--source-rotation") {
        // RAD, or LO,HI: per sample log-uniform in LO..HI.
        match s.split_once(',') {
            Some((lo, hi)) => {
                options.data.noise.source_rotation = lo.parse().expect("--source-rotation LO,HI");
                options.data.noise.source_rotation_max =
                    Some(hi.parse().expect("--source-rotation LO,HI"));
            }
            None => options.data.noise.source_rotation = s.parse().expect("--source-rotation RAD"),
        }
    }
    let every_ckpt: usize = get("--checkpoint-every").map_or(100, |s| s.parse().expect("N"));
    let every_val: usize = get("--validate-every").map_or(250, |s| s.parse().expect("N"));
    let ckpt = with_ext(&out, ".ckpt");
    let csv = with_ext(&out, ".csv");
    let png = with_ext(&out, ".png");
    let resume = args.iter().any(|a| a == "--resume") && ckpt.exists();
    let mut trainer = if resume {
        Trainer::resume(options.clone(), &ckpt).unwrap_or_else(|e| panic!("{e}"))
    } else {
        let mut t = Trainer::new(options.clone()).unwrap_or_else(|e| panic!("{e}"));
        if let Some(from) = get("--from") {
            t.start_from(Path::new(&from))
                .unwrap_or_else(|e| panic!("{e}"));
        }
        t
    };
    let mut pose_depth_passes = None;
    if let Some(spec) = get("--pose-depth-from") {
        // The pose steps' reference depth from this file's depth subnet, PASSES passes at each sample's
        // perturbed poses.
        let (file, passes) = spec.split_once(',').unwrap_or((spec.as_str(), "1"));
        let passes = passes.parse().expect("--pose-depth-from FILE[,PASSES]");
        pose_depth_passes = Some(passes);
        trainer
            .set_pose_depth_net(Path::new(file), passes)
            .unwrap_or_else(|e| panic!("{e}"));
    }
    // The CSV keeps the rows up to the checkpoint's step (later ones are redone).
    let mut rows: Vec<(usize, f64, f64)> = Vec::new();
    let mut vals: Vec<(usize, Validation)> = Vec::new();
    let mut lines: Vec<String> = Vec::new();
    if resume {
        if let Ok(text) = std::fs::read_to_string(&csv) {
            for l in text.lines().skip(1) {
                let f: Vec<&str> = l.split(',').collect();
                let step: usize = f[0].parse().unwrap_or(usize::MAX);
                if step > trainer.step {
                    break;
                }
                rows.push((
                    step,
                    f[1].parse().unwrap_or(f64::NAN),
                    f[2].parse().unwrap_or(f64::NAN),
                ));
                if f.len() > 6 && !f[5].is_empty() {
                    let p = |i: usize| f[i].parse::<f64>().unwrap_or(f64::NAN);
                    vals.push((
                        step,
                        Validation {
                            abs_rel: p(5),
                            delta1: p(6),
                            rotation_deg: p(7),
                            translation_rel: p(8),
                            ..Validation::default()
                        },
                    ));
                }
                lines.push(l.to_string());
            }
        }
    }
    let header = "step,depth_loss,pose_loss,learning_rate,seconds,val_abs_rel,val_delta1,val_rotation_deg,val_translation_rel";
    let write_csv = |lines: &[String]| {
        let mut f = std::fs::File::create(&csv).unwrap();
        writeln!(f, "{header}").unwrap();
        for l in lines {
            writeln!(f, "{l}").unwrap();
        }
    };
    let bar = ProgressBar::new(options.steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} steps, {per_sec}, ETA {eta} {msg}")
            .unwrap(),
    );
    bar.set_position(trainer.step as u64);
    let t0 = std::time::Instant::now();
    let start_step = trainer.step;
    let mut last_val = None;
    while trainer.step < options.steps {
        let row = trainer.train_step().unwrap_or_else(|e| panic!("{e}"));
        rows.push((row.step, row.depth_loss, row.pose_loss));
        let mut line = format!(
            "{},{},{},{:.3e},{:.3}",
            row.step, row.depth_loss, row.pose_loss, row.learning_rate, row.seconds
        );
        if row.step % every_val == 0 || row.step == options.steps {
            let v = trainer.validate().unwrap_or_else(|e| panic!("{e}"));
            line.push_str(&format!(
                ",{:.5},{:.4},{:.4},{:.4}",
                v.abs_rel, v.delta1, v.rotation_deg, v.translation_rel
            ));
            bar.set_message(format!(
                "val abs_rel {:.4} (input filled {:.4}), rot {:.3} deg (init {:.3})",
                v.abs_rel, v.filled_init_abs_rel, v.rotation_deg, v.init_rotation_deg
            ));
            vals.push((row.step, v.clone()));
            last_val = Some(v);
        } else {
            line.push_str(",,,,");
        }
        lines.push(line);
        bar.set_position(row.step as u64);
        if row.step % every_ckpt == 0 || row.step == options.steps {
            trainer
                .save_checkpoint(&ckpt)
                .unwrap_or_else(|e| panic!("{e}"));
            write_csv(&lines);
            plot(&rows, &vals, &png);
            let mut meta = BTreeMap::new();
            meta.insert("steps".into(), row.step.to_string());
            meta.insert("train_seed".into(), options.seed.to_string());
            let trained = match options.net {
                TrainNet::Depth => "depth",
                TrainNet::Pose => "pose",
                TrainNet::Both => "depth,pose",
            };
            meta.insert("trained".into(), trained.into());
            meta.insert(
                "validation_data".into(),
                serde_json::to_string(&options.data).unwrap(),
            );
            if let Some(v) = &last_val {
                meta.insert("validation".into(), serde_json::to_string(v).unwrap());
            }
            if let Some(p) = pose_depth_passes {
                // Read back by `train::pose_validation_sample_0` (after `merge_weights`).
                meta.insert("pose_depth_passes".into(), p.to_string());
            }
            trainer
                .export(&out, &meta)
                .unwrap_or_else(|e| panic!("{e}"));
        }
    }
    bar.finish();
    let done = trainer.step - start_step;
    println!(
        "{} steps in {:.0} s ({:.2} samples/s); weights {}",
        done,
        t0.elapsed().as_secs_f64(),
        done as f64 / t0.elapsed().as_secs_f64().max(1e-9),
        out.display()
    );
}
