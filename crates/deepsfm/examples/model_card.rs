//! Scores a weights file on the held-out validation samples and writes the figures into its metadata
//! (`validation`: the mean over the 12 samples; `validation_sample_0`: sample 0 alone, which a test
//! recomputes from the embedded weights; with a trained pose subnet also `pose_validation_sample_0`, from
//! the file's `pose_validation_data` and `pose_depth_passes`), plus `KEY=VALUE` pairs given on the
//! command line. The samples
//! are made with the file's `validation_data` options (see `train::data::validation_data`).
//!
//!     cargo run --release -p sfm-deepsfm --example model_card -- IN.safetensors OUT.safetensors [KEY=VALUE ...]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::Path;

use sfm_deepsfm::nn::weights::save_weights;
use sfm_deepsfm::nn::Networks;
use sfm_deepsfm::train::data::{make_sample, validation_data, validation_seed};
use sfm_deepsfm::train::{pose_validation_sample_0, validate_networks, validate_sample};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (input, output) = (Path::new(&args[1]), Path::new(&args[2]));
    let device = candle_core::Device::Cpu;
    let (nets, info) = Networks::load(input, &device).unwrap_or_else(|e| panic!("{e}"));
    let mut meta = info.metadata.clone();
    for kv in &args[3..] {
        if let Some((k, v)) = kv.split_once('=') {
            meta.insert(k.into(), v.into());
        }
    }
    // The sample options the file was trained and validated with (`validation_data`, also settable as a
    // KEY=VALUE pair), or for older files the defaults with reference corrections over the pose net's own
    // hypothesis range (the largest grid value per axis), as it was trained (`train --pose-noise`).
    let mut data = validation_data(&meta, nets.config.near_depth);
    if !meta.contains_key("validation_data") {
        let pose = &nets.config.pose;
        let largest = |std: f64| {
            pose.grid_values(std)
                .into_iter()
                .fold(0.0f64, |m, v| m.max(v.abs()))
        };
        data.noise.reference_rotation = largest(pose.std_rot);
        data.noise.reference_translation = largest(pose.std_tr);
    }
    let all = validate_networks(&nets, &data, 12).unwrap();
    let s0 = make_sample(validation_seed(0), &data, &device).unwrap();
    let v0 = validate_sample(&nets, &s0).unwrap();
    println!("validation (12 held-out samples): {all:?}");
    println!("validation sample 0: {v0:?}");
    meta.insert("validation".into(), serde_json::to_string(&all).unwrap());
    meta.insert(
        "validation_sample_0".into(),
        serde_json::to_string(&v0).unwrap(),
    );
    // A trained pose subnet: its own validation sample 0 (`pose_validation_data`), recomputed by the
    // same test.
    if info.trained("pose") {
        if let Some(p0) = pose_validation_sample_0(&nets, &meta).unwrap() {
            println!("pose validation sample 0: {p0:?}");
            meta.insert(
                "pose_validation_sample_0".into(),
                serde_json::to_string(&p0).unwrap(),
            );
        }
    }
    let tensors = sfm_deepsfm::nn::weights::read_state_dict(input, &device).unwrap();
    let tensors = tensors.into_iter().collect();
    save_weights(output, &tensors, &nets.config, &meta).unwrap();
    println!("wrote {}", output.display());
}
