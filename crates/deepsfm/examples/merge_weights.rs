//! Combines the depth subnet of one weights file with the pose subnet of another (each subnet trained on
//! its own), keeping each part's configuration and the first file's metadata; `trained` names the subnets
//! their own files say were trained, and the pose file's `validation`, `validation_data`, `steps` and
//! `train_seed` are kept as `pose_validation` etc. (and its `pose_depth_passes` as it is).
//!
//!     cargo run --release -p sfm-deepsfm --example merge_weights -- DEPTH.safetensors POSE.safetensors OUT.safetensors
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::BTreeMap;
use std::path::Path;

use sfm_deepsfm::nn::weights::{read_state_dict, save_weights};
use sfm_deepsfm::nn::Networks;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let [_, depth, pose, out] = args.as_slice() else {
        panic!("usage: merge_weights DEPTH.safetensors POSE.safetensors OUT.safetensors");
    };
    let device = candle_core::Device::Cpu;
    let (depth_nets, depth_info) =
        Networks::load(Path::new(depth), &device).unwrap_or_else(|e| panic!("{e}"));
    let (pose_nets, pose_info) =
        Networks::load(Path::new(pose), &device).unwrap_or_else(|e| panic!("{e}"));
    let mut config = depth_nets.config.clone();
    config.pose = pose_nets.config.pose.clone();
    let mut tensors = BTreeMap::new();
    for (file, prefix) in [(depth, "depth."), (pose, "pose.")] {
        for (k, v) in read_state_dict(Path::new(file), &device).unwrap_or_else(|e| panic!("{e}")) {
            if k.starts_with(prefix) {
                tensors.insert(k, v);
            }
        }
    }
    // What each subnet's own file says of it, and the pose file's own figures.
    let trained: Vec<&str> = [("depth", &depth_info), ("pose", &pose_info)]
        .into_iter()
        .filter(|(net, info)| info.trained(net))
        .map(|(net, _)| net)
        .collect();
    let mut meta: BTreeMap<String, String> = depth_info.metadata.into_iter().collect();
    meta.insert("merged_from".into(), format!("depth {depth} + pose {pose}"));
    meta.insert("trained".into(), trained.join(","));
    for key in ["validation", "validation_data", "steps", "train_seed"] {
        if let Some(v) = pose_info.metadata.get(key) {
            meta.insert(format!("pose_{key}"), v.clone());
        }
    }
    if let Some(v) = pose_info.metadata.get("pose_depth_passes") {
        meta.insert("pose_depth_passes".into(), v.clone());
    }
    save_weights(Path::new(out), &tensors, &config, &meta).unwrap_or_else(|e| panic!("{e}"));
    // The merged file must load as one network.
    Networks::load(Path::new(out), &device).unwrap_or_else(|e| panic!("{e}"));
    println!("wrote {out}");
}
