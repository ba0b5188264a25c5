//! Times the lite nets' widest convolutions both ways in one process: the direct kernel inference takes
//! (`nn::ops::conv3d` on plain tensors) and unfold + product (`nn::unfold::conv_unfold_chunked`, the
//! training path), best of `--repeat` runs each:
//!
//!     cargo run --release -p sfm-deepsfm --example bench_conv -- [--repeat 20]

#![allow(clippy::expect_used)]

use std::time::Instant;

use candle_core::{Device, Tensor};
use sfm_deepsfm::nn::{ops::conv3d, unfold::conv_unfold_chunked};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let repeat: usize = args
        .iter()
        .position(|a| a == "--repeat")
        .and_then(|i| args.get(i + 1))
        .map_or(20, |r| r.parse().expect("--repeat N"));
    let dev = Device::Cpu;
    // (name, input channels, output channels, depth, kernel depth, height, width) at 320x240.
    let layers = [
        (
            "P-CV first, reference features split off",
            11,
            8,
            27,
            7,
            30,
            40,
        ),
        ("P-CV first, whole volume", 19, 8, 27, 7, 30, 40),
        ("P-CV second", 8, 8, 27, 7, 30, 40),
        ("D-CV first", 19, 8, 24, 3, 60, 80),
        ("D-CV second", 8, 8, 24, 3, 60, 80),
    ];
    for (name, cin, cout, d, kd, h, w) in layers {
        let x = Tensor::randn(0f32, 1.0, (1, cin, d, h, w), &dev).expect("input");
        let wt = Tensor::randn(0f32, 1.0, (cout, cin, kd, 3, 3), &dev).expect("weights");
        let pad = (kd / 2, 1, 1);
        let best = |f: &dyn Fn() -> Tensor| {
            (0..repeat.max(1))
                .map(|_| {
                    let t = Instant::now();
                    drop(f());
                    t.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min)
        };
        let direct = best(&|| conv3d(&x, &wt, None, pad).expect("direct"));
        let unfold = best(&|| conv_unfold_chunked(&x, &wt, pad, 1, 1, 4 << 20).expect("unfold"));
        println!("{name} ({cin}->{cout}, {kd}x3x3 over {d}x{h}x{w}): direct {direct:.4} s, unfold {unfold:.4} s");
    }
}
