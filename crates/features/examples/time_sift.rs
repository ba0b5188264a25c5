//! Times our SIFT on the PNG images of a folder (decoding excluded), repeated:
//! `cargo run --release -p sfm-features --example time_sift -- DIR [REPEATS]`.

use std::time::Instant;

use sfm_features::{detect_and_describe, FeatureOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = args.first().ok_or("usage: time_sift DIR [REPEATS]")?;
    let repeats: usize = args.get(1).map_or(Ok(3), |r| r.parse())?;
    let mut paths: Vec<_> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    paths.sort();
    let t = Instant::now();
    let images: Vec<_> = paths
        .iter()
        .map(|p| sfm_core::image::load_rgb_f32(p))
        .collect::<Result<_, _>>()?;
    println!(
        "decoding: {:.4} s / image",
        t.elapsed().as_secs_f64() / paths.len().max(1) as f64
    );
    let options = FeatureOptions::default();
    for r in 0..repeats {
        let t = Instant::now();
        let (mut n, mut checksum) = (0, 0u64);
        for im in &images {
            let f = detect_and_describe(im, &options)?;
            n += f.keypoints.len();
            // Order-sensitive checksum of descriptors and positions: an optimisation must not change it.
            for (k, d) in f.keypoints.iter().zip(f.descriptors.data.chunks(128)) {
                for v in d
                    .iter()
                    .map(|&b| u64::from(b))
                    .chain([u64::from(k.x.to_bits()), u64::from(k.y.to_bits())])
                {
                    checksum = checksum.wrapping_mul(0x100_0000_01b3).wrapping_add(v);
                }
            }
        }
        let s = t.elapsed().as_secs_f64() / images.len() as f64;
        println!(
            "run {r}: {s:.4} s / image, {} keypoints / image, checksum {checksum:016x}",
            n / images.len()
        );
    }
    Ok(())
}
