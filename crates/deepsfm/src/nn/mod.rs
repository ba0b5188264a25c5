//! The learned DeepSFM networks in candle: the operations candle lacks ([`ops`]), the official blocks
//! ([`layers`]), the feature extractor, the depth and pose subnets, their cost volumes, and weight files.
//! Two configurations: [`NetConfig::official`] (the published architecture, so the official checkpoints
//! load) and [`NetConfig::lite`] (the same structure, narrower and with fewer hypotheses, for CPUs; the
//! configuration of the weights sfm trains and ships).

#[cfg(test)]
mod checkpoint_tests;
pub mod conv;
pub mod convert;
mod cpu;
pub mod depth_net;
mod direct;
pub mod feature;
pub mod fill;
pub mod layers;
pub mod ops;
pub mod photometric;
pub mod pose_net;
pub mod unfold;
pub mod volume;
pub mod weights;

use serde::{Deserialize, Serialize};

pub use depth_net::{DepthHypotheses, DepthNet, DepthNetConfig, DepthNetOutput};
pub use feature::{FeatureConfig, FeatureExtractor};
pub use layers::NormKind;
pub use ops::SampleMode;
pub use photometric::ZnccWindow;
pub use pose_net::{PoseCorrection, PoseNet, PoseNetConfig, PoseNetOutput};
pub use volume::RelPose;
pub use weights::{Networks, WeightsInfo};

/// The device the networks run on: the first CUDA GPU when built with the `cuda` feature and one is
/// present, otherwise the CPU.
pub fn default_device() -> candle_core::Device {
    #[cfg(feature = "cuda")]
    {
        if let Ok(d) = candle_core::Device::cuda_if_available(0) {
            return d;
        }
    }
    candle_core::Device::Cpu
}

/// Both subnets' configuration plus how scene units map to network units.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    /// "official" or "lite" (or a custom name).
    pub name: String,
    /// The depth subnet.
    pub depth: DepthNetConfig,
    /// The pose subnet.
    pub pose: PoseNetConfig,
    /// Each reference frame's near depth (its sparse points' 2nd percentile, with margin) is scaled to
    /// this many network units; depths and translations scale with it, so the result is scale-free.
    pub near_depth: f64,
}

impl NetConfig {
    /// The official DeepSFM networks (PSNet + PoseNet, nlabel 10, 64 planes).
    pub fn official() -> Self {
        Self {
            name: "official".into(),
            depth: DepthNetConfig::official(),
            pose: PoseNetConfig::official(),
            near_depth: 0.55,
        }
    }

    /// The CPU configuration, the one of the shipped `lite` weights (a test checks the embedded file
    /// against it): feature width 8 (of 32), one block per residual layer, 24 depth hypotheses per pixel
    /// around the current depth (×exp(±0.1), 0.9 % apart), a 3D CNN of width 8 without residual blocks, a
    /// context net of width 8, and a full-resolution photometric channel (ZNCC in slanted 7x7 windows); 3³
    /// pose hypotheses per branch (0 and ±2/3·std per axis: ±0.02 rad, ±0.1·‖t‖) turning about the scene's
    /// median depth, with widths 8/8/16/32, one pooled bin, its own photometric channel and three passes
    /// per iteration; GroupNorm throughout. Sized for about 1 s per frame and iteration at 320x240 on 2
    /// cores.
    pub fn lite() -> Self {
        let features = FeatureConfig {
            stem: 8,
            channels: [8, 16, 24, 24],
            blocks: [1, 1, 1, 1],
            branch: 8,
            last_mid: 24,
            out: 8,
            norm: NormKind::Group(4),
            stride: 4,
        };
        Self {
            name: "lite".into(),
            depth: DepthNetConfig {
                features: features.clone(),
                planes: 24,
                min_depth: 1.0,
                width: 8,
                blocks: 0,
                context: vec![(8, 1), (8, 2), (8, 4), (8, 8), (1, 1)],
                norm: NormKind::Group(4),
                sample: SampleMode::Bilinear,
                // The whole ±0.1 log-depth search spans about ±half a feature pixel at the training
                // baselines: rounding to half pixels would collapse it to about three samples.
                round_half_pixel: false,
                hypotheses: DepthHypotheses::AroundCurrent { log_range: 0.1 },
                zncc_radius: 3,
                zncc_window: ZnccWindow::Slanted,
            },
            pose: PoseNetConfig {
                features,
                per_axis: 3,
                std_rot: 0.03,
                std_tr: 0.15,
                widths: [8, 8, 16, 32],
                blocks: 1,
                bins: 1,
                groups: 4,
                depth_sample: SampleMode::Bilinear,
                zncc_radius: 3,
                rounds: 3,
                pivot: true,
            },
            near_depth: 1.1,
        }
    }

    /// Both subnets' feature extractors at output stride `stride` (4, the configurations' own, or 2: the
    /// D-CV at half resolution; see [`FeatureConfig::stride`]).
    pub fn with_feature_stride(mut self, stride: usize) -> Self {
        self.depth.features.stride = stride;
        self.pose.features.stride = stride;
        self
    }

    /// The configuration called `name` ("official" or "lite").
    pub fn by_name(name: &str) -> Option<Self> {
        match name {
            "official" => Some(Self::official()),
            "lite" => Some(Self::lite()),
            _ => None,
        }
    }
}
