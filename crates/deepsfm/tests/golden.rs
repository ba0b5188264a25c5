//! Golden tests of the `official` networks against PyTorch: `scripts/deepsfm/golden.py` built the
//! reference PSNet and PoseNet from architecture.md, filled every tensor by the deterministic rule below,
//! ran a 128x128 input and saved the inputs and each stage's output; here the candle port gets the same
//! weights and must match every stage to 1e-4 (relative to the stage's largest magnitude).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use nalgebra::{Matrix3, Vector3};
use sfm_deepsfm::nn::pose_net::euler_sxyz;
use sfm_deepsfm::nn::{NetConfig, Networks, RelPose};

fn fnv1a64(s: &str) -> u64 {
    let mut h: u64 = 0xCBF29CE484222325;
    for b in s.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x100000001B3);
    }
    h
}

/// n values in [−1, 1): splitmix64 of (fnv1a64(key) + i), top 24 bits (as the script).
fn uniform(key: &str, n: usize) -> Vec<f32> {
    let base = fnv1a64(key);
    (0..n as u64)
        .map(|i| {
            let mut z = i.wrapping_add(base).wrapping_add(0x9E3779B97F4A7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            z ^= z >> 31;
            ((z >> 40) as f64 / f64::from(1u32 << 24) * 2.0 - 1.0) as f32
        })
        .collect()
}

fn fill(name: &str, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let u = uniform(name, n);
    let v: Vec<f32> = if name.ends_with("running_var") {
        u.iter().map(|x| 0.25f32 * x + 0.75f32).collect()
    } else if name.ends_with("running_mean") || name.ends_with("bias") {
        u.iter().map(|x| 0.1f32 * x).collect()
    } else if shape.len() == 1 {
        u.iter().map(|x| 0.1f32 * x + 1.0f32).collect()
    } else {
        let fan_in = n / shape[0];
        let (s3, sf) = (3f64.sqrt() as f32, (2.0 / fan_in as f64).sqrt() as f32);
        let damp = name.contains(".conv2.0.weight")
            || (name.starts_with("dres") && name.contains(".2.0.weight"));
        u.iter()
            .map(|x| {
                if damp {
                    x * s3 * sf * 0.25f32
                } else {
                    x * s3 * sf
                }
            })
            .collect()
    };
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn official_networks() -> Networks {
    let config = NetConfig::official();
    let expected = Networks::expected(&config).unwrap();
    let tensors: HashMap<String, Tensor> = expected
        .iter()
        .map(|(k, shape)| {
            let bare = k.split_once('.').map(|(_, rest)| rest).unwrap();
            (k.clone(), fill(bare, shape))
        })
        .collect();
    Networks::from_tensors(&config, tensors, Path::new("golden"), &Device::Cpu).unwrap()
}

fn fixture(name: &str) -> HashMap<String, Tensor> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    candle_core::safetensors::load(&path, &Device::Cpu).unwrap()
}

fn assert_close(stage: &str, ours: &Tensor, reference: &Tensor) {
    assert_eq!(ours.dims(), reference.dims(), "{stage}: shape");
    let scale = reference
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
        .max(1.0);
    let diff = (ours - reference)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    eprintln!("{stage}: max |diff| {diff:.3e} (scale {scale:.3})");
    assert!(
        diff <= 1e-4 * scale,
        "{stage}: max |diff| {diff} exceeds 1e-4 x {scale}"
    );
}

fn inputs() -> (HashMap<String, Tensor>, Matrix3<f64>, Vec<RelPose>) {
    let k = Matrix3::new(110.0, 0.0, 63.5, 0.0, 110.0, 63.5, 0.0, 0.0, 1.0);
    let poses = vec![
        RelPose {
            r: euler_sxyz(&Vector3::new(0.01, -0.02, 0.005)),
            t: Vector3::new(0.3, 0.02, -0.05),
        },
        RelPose {
            r: euler_sxyz(&Vector3::new(-0.015, 0.01, 0.0)),
            t: Vector3::new(-0.25, 0.05, 0.03),
        },
    ];
    (fixture("golden_psnet.safetensors"), k, poses)
}

#[test]
fn official_psnet_matches_pytorch() {
    let nets = official_networks();
    let (fx, k, poses) = inputs();
    let ref_feat = nets.depth.features(&fx["input.ref"]).unwrap();
    assert_close("features", &ref_feat, &fx["output.features"]);
    let src: Vec<Tensor> = ["input.src0", "input.src1"]
        .iter()
        .map(|n| nets.depth.features(&fx[*n]).unwrap())
        .collect();
    let depths = vec![
        fx["input.depth_src0"].clone(),
        fx["input.depth_src1"].clone(),
    ];
    let out = nets
        .depth
        .forward_features(&ref_feat, None, &src, &depths, &k, &poses, (128, 128), None)
        .unwrap();
    assert_close("cost", &out.cost, &fx["output.cost"]);
    assert_close(
        "cost_refined",
        &out.cost_refined,
        &fx["output.cost_refined"],
    );
    // Depth is 32 / ī: compared as the expected plane index ī (pixels near plane 0 sit at ~1e17).
    let index = |d: &Tensor| (d.recip().unwrap() * 32.0).unwrap();
    assert_close(
        "depth0 (as plane index)",
        &index(&nets.depth.coarse_depth(&out).unwrap()),
        &index(&fx["output.depth0"]),
    );
    assert_close(
        "depth (as plane index)",
        &index(&out.depth),
        &index(&fx["output.depth"]),
    );
}

#[test]
fn official_posenet_matches_pytorch() {
    let nets = official_networks();
    let (_, k, poses) = inputs();
    let fx = fixture("golden_posenet.safetensors");
    let ref_feat = nets.pose.features(&fx["input.ref"]).unwrap();
    assert_close("pose features", &ref_feat, &fx["output.features"]);
    let src = vec![nets.pose.features(&fx["input.src0"]).unwrap()];
    let out = nets
        .pose
        .forward_features(
            &ref_feat,
            &fx["input.depth_ref"],
            &src,
            &[fx["input.depth_src0"].clone()],
            &k,
            &poses[..1],
            None,
        )
        .unwrap();
    assert_close(
        "rotation branch",
        &out.rotation_features,
        &fx["output.rotation_branch"],
    );
    assert_close(
        "translation branch",
        &out.translation_features,
        &fx["output.translation_branch"],
    );
    assert_close(
        "rotation logits",
        &out.rotation_logits,
        &fx["output.rotation_logits"],
    );
    assert_close(
        "translation logits",
        &out.translation_logits,
        &fx["output.translation_logits"],
    );
    assert_close("angles", &out.angles, &fx["output.angles"]);
    assert_close("translation", &out.translation, &fx["output.translation"]);
}
