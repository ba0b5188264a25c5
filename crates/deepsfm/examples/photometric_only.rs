//! An ablation of a subnet with the photometric channel (`DepthNetConfig::zncc_radius`,
//! `PoseNetConfig::zncc_radius`): every learned weight of the depth subnet (or with `--subnet pose` the
//! pose subnet) set to zero except `zncc_gain` (the file's, or `--gain G`), so its costs are flat and the
//! output is the soft-argmax of gain·ZNCC alone — what the trained layers add is the difference to the
//! original file.
//!
//!     cargo run --release -p sfm-deepsfm --example photometric_only -- IN.safetensors OUT.safetensors [--gain G] [--subnet depth|pose]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Tensor;
use sfm_deepsfm::nn::weights::{read_state_dict, save_weights};
use sfm_deepsfm::nn::Networks;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (input, output) = (Path::new(&args[1]), Path::new(&args[2]));
    let gain: Option<f32> = args
        .iter()
        .position(|a| a == "--gain")
        .map(|i| args[i + 1].parse().expect("--gain G"));
    let subnet = args
        .iter()
        .position(|a| a == "--subnet")
        .map_or("depth", |i| args[i + 1].as_str());
    let device = candle_core::Device::Cpu;
    let (nets, info) = Networks::load(input, &device).unwrap_or_else(|e| panic!("{e}"));
    let radius = match subnet {
        "depth" => nets.config.depth.zncc_radius,
        "pose" => nets.config.pose.zncc_radius,
        _ => panic!("--subnet depth|pose"),
    };
    assert!(
        radius > 0,
        "{}: no photometric channel in the {subnet} subnet",
        input.display()
    );
    let prefix = format!("{subnet}.");
    let mut tensors = BTreeMap::new();
    for (k, v) in read_state_dict(input, &device).unwrap() {
        let v = if k == format!("{prefix}zncc_gain") {
            println!("{k}: {:?} in the file", v.to_vec1::<f32>().unwrap());
            match gain {
                Some(g) => Tensor::full(g, v.shape(), &device).unwrap(),
                None => v,
            }
        } else if k.starts_with(&prefix) {
            v.zeros_like().unwrap()
        } else {
            v
        };
        tensors.insert(k, v);
    }
    let mut meta: BTreeMap<String, String> = info.metadata.into_iter().collect();
    meta.insert("ablation".into(), format!("{subnet}: photometric only"));
    meta.remove("validation");
    save_weights(output, &tensors, &nets.config, &meta).unwrap();
    Networks::load(output, &device).unwrap_or_else(|e| panic!("{e}"));
    println!("wrote {}", output.display());
}
