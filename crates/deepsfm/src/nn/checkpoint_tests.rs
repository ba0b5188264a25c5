//! A checkpoint that PyTorch's `torch.save` wrote, in the official DeepSFM format
//! (`{'epoch': N, 'state_dict': ...}`, zip, float32, `num_batches_tracked` kept), read the way
//! `sfm weights convert` reads the official files, and the layers built from it against PyTorch's outputs.
//! The file holds the stem and layer1 of PSNet's `feature_extraction` and its 3D CNN (`n_dres0`, `dres1`,
//! `classify`) at the official shapes, with PyTorch's own random initialisation and random batch-norm
//! statistics; `scripts/deepsfm/checkpoint_fixture.py` wrote it and the inputs and outputs beside it.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use super::weights::read_state_dict;
use super::{DepthNet, DepthNetConfig, FeatureExtractor};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The official PSNet keys and shapes (from the state-dict listing) under the fixture's prefixes.
fn official_subset() -> BTreeMap<String, Vec<usize>> {
    let text =
        std::fs::read_to_string(fixture("deepsfm-psnet-state-dict.tsv")).expect("psnet listing");
    let kept = [
        "feature_extraction.firstconv.",
        "feature_extraction.layer1.",
        "n_dres0.",
        "dres1.",
        "classify.",
    ];
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("key\t"))
        .filter_map(|l| {
            let mut cols = l.split('\t');
            let (key, shape) = (cols.next()?, cols.next()?);
            kept.iter().any(|p| key.starts_with(p)).then(|| {
                let dims = shape
                    .trim_matches(|c| c == '[' || c == ']')
                    .split(',')
                    .filter(|s| !s.trim().is_empty())
                    .map(|s| s.trim().parse().unwrap())
                    .collect();
                (key.to_string(), dims)
            })
        })
        .collect()
}

/// A var builder over the checkpoint's tensors (the layers under test) that initialises whatever else
/// the networks' constructors ask for.
fn builder(state: &HashMap<String, Tensor>) -> (VarMap, VarBuilder<'static>) {
    let varmap = VarMap::new();
    {
        let mut data = varmap.data().lock().unwrap();
        for (k, t) in state {
            if !k.ends_with("num_batches_tracked") {
                data.insert(k.clone(), Var::from_tensor(t).unwrap());
            }
        }
    }
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    (varmap, vb)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn max_abs(a: &Tensor) -> f32 {
    a.abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn a_torch_save_checkpoint_reads_with_the_official_keys_and_shapes() {
    let state = read_state_dict(&fixture("official_subset.pth.tar"), &Device::Cpu).unwrap();
    let expected = official_subset();
    let read: BTreeMap<String, Vec<usize>> = state
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    assert_eq!(read, expected, "the keys and shapes torch.save wrote");
    assert_eq!(read.len(), 85);
    // The batch-norm statistics are PyTorch's random ones, not defaults.
    let var = &state["feature_extraction.firstconv.0.1.running_var"];
    let v: Vec<f32> = var.to_vec1().unwrap();
    assert!(v.iter().all(|x| (0.5..1.5).contains(x)) && v.iter().any(|x| (x - 1.0).abs() > 0.1));
}

#[test]
fn layers_built_from_a_torch_checkpoint_reproduce_pytorch() {
    let state = read_state_dict(&fixture("official_subset.pth.tar"), &Device::Cpu).unwrap();
    let io = read_state_dict(&fixture("official_subset_io.pth"), &Device::Cpu).unwrap();
    let (_varmap, vb) = builder(&state);

    let features = FeatureExtractor::new(
        vb.pp("feature_extraction"),
        &DepthNetConfig::official().features,
        false,
    )
    .unwrap();
    let layer1 = features
        .layer(0, &features.stem(&io["image"]).unwrap())
        .unwrap();
    let d = max_abs_diff(&layer1, &io["layer1"]);
    assert!(
        d < 1e-4 * max_abs(&io["layer1"]).max(1.0),
        "stem + layer1: max |diff| {d}"
    );

    let config = DepthNetConfig {
        blocks: 1,
        ..DepthNetConfig::official()
    };
    let net = DepthNet::new(vb, &config).unwrap();
    let cost = net.aggregate(&io["volume"]).unwrap();
    let d = max_abs_diff(&cost, &io["cost"]);
    assert!(
        d < 1e-4 * max_abs(&io["cost"]).max(1.0),
        "n_dres0 + dres1 + classify: max |diff| {d}"
    );
}
