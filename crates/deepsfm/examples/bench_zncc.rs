//! Times the photometric channel ([`sfm_deepsfm::nn::photometric::zncc_volume`]) alone, for each window
//! shape, on one reference and one source at the given size with the shipped `lite` file's 24
//! hypotheses within ±10 % and a 7x7 window:
//!
//!     cargo run --release -p sfm-deepsfm --example bench_zncc -- [--size 320x240] [--repeat 3]
//!         [--window follows|fronto|slanted|pose]
//!
//! `--window pose` times the pose subnet's channel ([`sfm_deepsfm::nn::photometric::zncc_pose_volume`])
//! instead, on the lite P-CV's 27 rotation hypotheses (±0.02 rad per axis).
//!
//! Prints seconds per source and a checksum of the volume (so that a faster version can be checked
//! against the previous one).

#![allow(clippy::expect_used, clippy::panic)]

use std::time::Instant;

use nalgebra::{Matrix3, Vector3};
use sfm_core::rng::Rng;
use sfm_deepsfm::nn::photometric::{zncc_pose_volume, zncc_volume, ZnccWindow};
use sfm_deepsfm::nn::volume::RelPose;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let size = get("--size").unwrap_or_else(|| "320x240".into());
    let (w, h) = size
        .split_once('x')
        .and_then(|(a, b)| Some((a.parse::<usize>().ok()?, b.parse::<usize>().ok()?)))
        .expect("--size WxH");
    let repeat: usize = get("--repeat").map_or(3, |r| {
        r.parse()
            .ok()
            .filter(|&n| n > 0)
            .expect("--repeat N (at least 1)")
    });
    // A smooth random texture (a sum of sinusoids) on a slanted plane seen by two cameras.
    let mut rng = Rng::new(3);
    let waves: Vec<[f64; 4]> = (0..12)
        .map(|_| {
            [
                rng.range(-0.4, 0.4),
                rng.range(-0.4, 0.4),
                rng.range(0.0, 6.3),
                rng.range(0.2, 1.0),
            ]
        })
        .collect();
    let f = 0.9 * w as f64;
    let k = Matrix3::new(
        f,
        0.0,
        w as f64 / 2.0,
        0.0,
        f,
        h as f64 / 2.0,
        0.0,
        0.0,
        1.0,
    );
    let pose = RelPose {
        r: *nalgebra::Rotation3::new(Vector3::new(0.0, 0.03, 0.01)).matrix(),
        t: Vector3::new(-0.15, 0.02, 0.01),
    };
    let depth_at = |x: f64, _y: f64| 2.0 + 0.3 * (x - w as f64 / 2.0) / w as f64;
    let tex = |x: f64, y: f64| -> f32 {
        waves
            .iter()
            .map(|[a, b, p, s]| s * (a * x * 40.0 + b * y * 40.0 + p).sin())
            .sum::<f64>() as f32
    };
    let kinv = k.try_inverse().expect("K");
    let mut reference = vec![0.0f32; w * h];
    let mut centre = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let z = depth_at(x as f64, y as f64);
            let p = kinv * Vector3::new(x as f64, y as f64, 1.0) * z;
            reference[y * w + x] = tex(p.x, p.y);
            centre[y * w + x] = (z * (1.0 + 0.02 * rng.range(-1.0, 1.0))) as f32;
        }
    }
    // The source: the reference shifted by 7 pixels along its rows, with a gain and an offset (enough for
    // timing: the scores need not find the plane).
    let source: Vec<f32> = (0..w * h)
        .map(|i| reference[(i + 7) % (w * h)] * 0.9 + 0.05)
        .collect();
    let factors: Vec<f64> = (0..24)
        .map(|i| (0.1 * (2.0 * i as f64 / 23.0 - 1.0)).exp())
        .collect();
    if get("--window").as_deref() == Some("pose") {
        let steps = [-0.02, 0.0, 0.02];
        let mut poses = Vec::new();
        for a in steps {
            for b in steps {
                for c in steps {
                    poses.push(RelPose {
                        r: nalgebra::Rotation3::new(Vector3::new(a, b, c)).matrix() * pose.r,
                        t: pose.t,
                    });
                }
            }
        }
        let mut times = Vec::new();
        let mut sum = 0.0f64;
        for _ in 0..repeat {
            let t = Instant::now();
            let v = zncc_pose_volume(&reference, &source, (h, w), &centre, &poses, &k, 3);
            times.push(t.elapsed().as_secs_f64());
            sum = v.iter().map(|x| f64::from(*x)).sum();
        }
        let best = times.iter().cloned().fold(f64::INFINITY, f64::min);
        println!(
            "pose at {w}x{h}, 27 hypotheses, 7x7: best {best:.3} s per source (of {repeat}); checksum {sum:.6}"
        );
        return;
    }
    let windows = match get("--window") {
        Some(wn) => vec![wn
            .parse::<ZnccWindow>()
            .unwrap_or_else(|e| panic!("--window: {e}"))],
        None => vec![
            ZnccWindow::FollowsDepth,
            ZnccWindow::FrontoParallel,
            ZnccWindow::Slanted,
        ],
    };
    for window in windows {
        let mut times = Vec::new();
        let mut sum = 0.0f64;
        for _ in 0..repeat {
            let t = Instant::now();
            let v = zncc_volume(
                &reference,
                &source,
                (h, w),
                &centre,
                &factors,
                &k,
                &pose,
                3,
                window,
            );
            times.push(t.elapsed().as_secs_f64());
            sum = v.iter().map(|x| f64::from(*x)).sum();
        }
        let best = times.iter().cloned().fold(f64::INFINITY, f64::min);
        println!(
            "{window:?} at {w}x{h}, 24 hypotheses, 7x7: best {best:.3} s per source (of {repeat}); checksum {sum:.6}"
        );
    }
}
