//! Feature benchmark (run by `scripts/bench_features.sh`, which also runs COLMAP and OpenCV on the same
//! images). Two phases:
//!
//! `bench_features render DIR` renders the room scene at 640x480 and 1024x768 into `DIR/<size>/` (images,
//! exact depth, poses) and extracts our SIFT features (timed) into `DIR/<size>/ours/`.
//!
//! `bench_features score DIR [NAME ...]` loads the features of each detector NAME from `DIR/<size>/NAME/`
//! (`NAME.sift` files in sfm's feature format; timings in `DIR/<size>/NAME/time_s.txt`), matches small,
//! medium and wide baseline pairs with the same matcher, scores matches against the exact geometry, times
//! 8192 x 8192 descriptor matching, and prints markdown tables.

use std::path::{Path, PathBuf};
use std::time::Instant;

use sfm_core::io::features::{read_features, write_features};
use sfm_core::synthetic::truth::corresponding_pixel;
use sfm_core::synthetic::{write_dataset, RenderedView, SceneKind, SceneOptions, SyntheticScene};
use sfm_core::{Descriptors, Features};
use sfm_features::{detect_and_describe, match_descriptors, Backend, FeatureOptions, MatchOptions};

const SIZES: [(u32, u32); 2] = [(640, 480), (1024, 768)];
const VIEWS: usize = 20;
/// Frame offsets of the small, medium and wide baselines (the room walk moves ~0.17 m per frame).
const BASELINES: [(&str, usize); 3] = [("small", 1), ("medium", 3), ("wide", 6)];

type Res<T> = Result<T, Box<dyn std::error::Error>>;

fn scene(w: u32, h: u32) -> Res<SyntheticScene> {
    Ok(SyntheticScene::preset(
        SceneKind::Room,
        &SceneOptions {
            views: VIEWS,
            width: w,
            height: h,
            ..Default::default()
        },
    )?)
}

fn size_dir(dir: &Path, (w, h): (u32, u32)) -> PathBuf {
    dir.join(format!("{w}x{h}"))
}

/// The backends compiled into this build, with the folder name their features go to.
fn backends() -> Vec<(&'static str, Backend)> {
    let mut b = vec![("ours", Backend::Sift)];
    if cfg!(feature = "kornia") {
        b.push(("kornia", Backend::Kornia));
    }
    if cfg!(feature = "opencv") {
        b.push(("opencv-rs", Backend::OpenCv));
    }
    b
}

fn render(dir: &Path) -> Res<()> {
    for size in SIZES {
        let sd = size_dir(dir, size);
        let sc = scene(size.0, size.1)?;
        write_dataset(&sc, &sd)?;
        for (folder, backend) in backends() {
            let out = sd.join(folder);
            std::fs::create_dir_all(&out)?;
            let options = FeatureOptions {
                backend,
                ..Default::default()
            };
            let mut total = 0.0;
            for name in &sc.names {
                let t = Instant::now();
                let img =
                    sfm_core::image::load_rgb_f32(&sd.join("images").join(format!("{name}.png")))?;
                let f = detect_and_describe(&img, &options)?;
                total += t.elapsed().as_secs_f64();
                write_features(&out.join(format!("{name}.sift")), &f)?;
            }
            std::fs::write(
                out.join("time_s.txt"),
                format!("{:.4}\n", total / sc.names.len() as f64),
            )?;
            eprintln!(
                "{}x{} {folder}: {:.4} s per image",
                size.0,
                size.1,
                total / sc.names.len() as f64
            );
        }
    }
    Ok(())
}

struct PairScore {
    correct: usize,
    known: usize,
    matches: usize,
}

fn score_pair(a: &RenderedView, b: &RenderedView, fa: &Features, fb: &Features) -> PairScore {
    let m = match_descriptors(
        &fa.descriptors,
        &fb.descriptors,
        None,
        &MatchOptions::default(),
    );
    let (mut correct, mut known) = (0, 0);
    for x in &m {
        let (ka, kb) = (fa.keypoints[x.idx1 as usize], fb.keypoints[x.idx2 as usize]);
        if let Some(t) = corresponding_pixel(a, b, f64::from(ka.x), f64::from(ka.y)) {
            known += 1;
            if (t.x - f64::from(kb.x)).hypot(t.y - f64::from(kb.y)) < 2.0 {
                correct += 1;
            }
        }
    }
    PairScore {
        correct,
        known,
        matches: m.len(),
    }
}

fn score(dir: &Path, names: &[String]) -> Res<()> {
    println!("| size | detector | s / image | keypoints / image | baseline | matches / pair | correct / pair | precision |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut big: Option<Descriptors> = None;
    for size in SIZES {
        let sd = size_dir(dir, size);
        let sc = scene(size.0, size.1)?;
        let views = sc.render_all()?;
        for name in names {
            let fd = sd.join(name);
            let time = std::fs::read_to_string(fd.join("time_s.txt"))
                .map(|s| s.trim().to_string())
                .unwrap_or_else(|_| "?".into());
            let feats: Vec<Features> = sc
                .names
                .iter()
                .map(|n| read_features(&fd.join(format!("{n}.sift"))))
                .collect::<Result<_, _>>()?;
            let kps =
                feats.iter().map(|f| f.keypoints.len()).sum::<usize>() as f64 / feats.len() as f64;
            if big.is_none() && name == "ours" && size == SIZES[1] {
                big = Some(feats[0].descriptors.clone());
            }
            for (bname, step) in BASELINES {
                let (mut c, mut k, mut m, mut n) = (0, 0, 0, 0);
                for i in (0..VIEWS - step).step_by(2) {
                    let s = score_pair(&views[i], &views[i + step], &feats[i], &feats[i + step]);
                    c += s.correct;
                    k += s.known;
                    m += s.matches;
                    n += 1;
                }
                println!(
                    "| {}x{} | {name} | {time:.6} | {kps:.0} | {bname} ({step} frames) | {:.0} | {:.0} | {:.3} |",
                    size.0,
                    size.1,
                    m as f64 / n as f64,
                    c as f64 / n as f64,
                    c as f64 / k.max(1) as f64
                );
            }
        }
    }
    // Matching speed on 8192 x 8192 descriptors (real SIFT descriptors, tiled with a small perturbation).
    if let Some(d) = big {
        let mut data = Vec::with_capacity(8192 * 128);
        let mut k = 0usize;
        while data.len() < 8192 * 128 {
            let row = d.row(k % d.len());
            data.extend(row.iter().map(|&v| v.wrapping_add((k / d.len()) as u8)));
            k += 1;
        }
        let a = Descriptors::new(128, data)?;
        let mut b = a.clone();
        b.data.rotate_left(128 * 17);
        let _ = match_descriptors(&a, &b, None, &MatchOptions::default());
        let runs = 5;
        let t = Instant::now();
        for _ in 0..runs {
            std::hint::black_box(match_descriptors(&a, &b, None, &MatchOptions::default()));
        }
        println!(
            "\nmatching 8192 x 8192 descriptors: {:.3} s (mean of {runs})",
            t.elapsed().as_secs_f64() / f64::from(runs)
        );
    }
    Ok(())
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("render") if args.len() == 2 => render(Path::new(&args[1])),
        Some("score") if args.len() >= 2 => {
            let names: Vec<String> = if args.len() > 2 {
                args[2..].to_vec()
            } else {
                vec!["ours".into()]
            };
            score(Path::new(&args[1]), &names)
        }
        _ => Err("usage: bench_features render DIR | bench_features score DIR [NAME ...]".into()),
    }
}
