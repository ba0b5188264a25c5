//! The depth subnet of DeepSFM (PSNet; Wei et al., ECCV 2020, §3.2, after DPSNet; `architecture.md` §2–3):
//! per source a D-CV through a 3D CNN (`n_dres0`, residual `dres1..`, `classify`) to a cost per plane,
//! averaged over sources; a context network refines each plane's cost; both costs are upsampled ×4 and
//! regressed by soft-argmax over the planes to depth = min_depth·L / ī.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use super::feature::{FeatureConfig, FeatureExtractor};
use super::layers::{Conv2d, Conv3d, Conv3dNorm, NormKind};
use super::ops::{leaky_relu, resize_bilinear, softmax, SampleMode};
use super::volume::{depth_volume, plane_depths, RelPose};

/// Configuration of the depth subnet.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthNetConfig {
    /// Feature extractor (1/4 resolution).
    pub features: FeatureConfig,
    /// Number of planes L (official 64).
    pub planes: usize,
    /// Nearest plane depth in network units (official 0.5): planes at min_depth·L / i.
    pub min_depth: f64,
    /// Channels of the 3D CNN (official 32).
    pub width: usize,
    /// Residual blocks `dres1..` (official 4).
    pub blocks: usize,
    /// Context network layers as (output channels, dilation); the last must output 1 channel (official
    /// 128/1, 128/2, 128/4, 96/8, 64/16, 32/1, 1/1).
    pub context: Vec<(usize, usize)>,
    /// Normalisation of the 3D CNN.
    pub norm: NormKind,
    /// Sampling of the warped source features and depths (§2.6; default bilinear).
    pub sample: SampleMode,
    /// Round the warped coordinates to half pixels (the official D-CV does).
    pub round_half_pixel: bool,
}

impl DepthNetConfig {
    /// The official PSNet.
    pub fn official() -> Self {
        Self {
            features: FeatureConfig::official(),
            planes: 64,
            min_depth: 0.5,
            width: 32,
            blocks: 4,
            context: vec![
                (128, 1),
                (128, 2),
                (128, 4),
                (96, 8),
                (64, 16),
                (32, 1),
                (1, 1),
            ],
            norm: NormKind::Batch,
            sample: SampleMode::Bilinear,
            round_half_pixel: true,
        }
    }
}

/// Outputs of one forward pass.
pub struct DepthNetOutput {
    /// Cost per plane at 1/4 resolution before the context network (`1 x L x h x w`).
    pub cost: Tensor,
    /// After the context network.
    pub cost_refined: Tensor,
    /// Depth from `cost` at full resolution (`1 x 1 x H x W`), the "depth0" of training.
    pub depth0: Tensor,
    /// Depth from `cost_refined`, the output.
    pub depth: Tensor,
    /// Softmax of the refined cost over the planes at full resolution (`1 x L x H x W`).
    pub probability: Tensor,
}

/// The depth subnet.
pub struct DepthNet {
    /// The feature extractor.
    pub features: FeatureExtractor,
    dres0: [Conv3dNorm; 2],
    dres: Vec<[Conv3dNorm; 2]>,
    classify0: Conv3dNorm,
    classify2: Conv3d,
    context: Vec<Conv2d>,
    config: DepthNetConfig,
}

impl DepthNet {
    /// Builds the net at `vb` (keys as the official state_dict).
    pub fn new(vb: VarBuilder, config: &DepthNetConfig) -> Result<Self> {
        let c = config.features.out;
        let wd = config.width;
        let n = config.norm;
        let k3 = (3, 3);
        let p1 = (1, 1);
        let d0 = vb.pp("n_dres0");
        let dres0 = [
            Conv3dNorm::new(d0.pp("0"), 2 * c + 2, wd, k3, p1, n, false)?,
            Conv3dNorm::new(d0.pp("2"), wd, wd, k3, p1, n, false)?,
        ];
        let dres = (1..=config.blocks)
            .map(|i| {
                let b = vb.pp(format!("dres{i}"));
                Ok([
                    Conv3dNorm::new(b.pp("0"), wd, wd, k3, p1, n, false)?,
                    Conv3dNorm::new(b.pp("2"), wd, wd, k3, p1, n, false)?,
                ])
            })
            .collect::<Result<Vec<_>>>()?;
        let cl = vb.pp("classify");
        let mut context = Vec::new();
        let mut cin = c + 1;
        for (i, &(cout, dil)) in config.context.iter().enumerate() {
            context.push(Conv2d::new(
                vb.pp("convs").pp(i.to_string()).pp("0"),
                cin,
                cout,
                3,
                1,
                dil,
                dil,
                false,
            )?);
            cin = cout;
        }
        if cin != 1 {
            candle_core::bail!("the context network must end with one channel, not {cin}");
        }
        Ok(Self {
            features: FeatureExtractor::new(vb.pp("feature_extraction"), &config.features, false)?,
            dres0,
            dres,
            classify0: Conv3dNorm::new(cl.pp("0"), wd, wd, k3, p1, n, false)?,
            classify2: Conv3d::new(cl.pp("2"), wd, 1, k3, p1, false)?,
            context,
            config: config.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DepthNetConfig {
        &self.config
    }

    /// The 3D CNN on one D-CV: `1 x (2C+2) x L x h x w` to `1 x 1 x L x h x w`.
    pub fn aggregate(&self, volume: &Tensor) -> Result<Tensor> {
        let mut x = self.dres0[0].forward(volume)?.relu()?;
        x = self.dres0[1].forward(&x)?.relu()?;
        for [a, b] in &self.dres {
            x = (b.forward(&a.forward(&x)?.relu()?)? + x)?;
        }
        self.classify2.forward(&self.classify0.forward(&x)?.relu()?)
    }

    /// Runs the net from precomputed features (`1 x C x h x w` each). `source_depths` are `1 x 1 x H x W`
    /// in network units, `k` the full-resolution intrinsics (pixel centres at integers), `poses` the
    /// sources' `source_from_reference` poses; `size` = (H, W) of the output.
    pub fn forward_features(
        &self,
        ref_feat: &Tensor,
        source_feats: &[Tensor],
        source_depths: &[Tensor],
        k: &Matrix3<f64>,
        poses: &[RelPose],
        size: (usize, usize),
    ) -> Result<DepthNetOutput> {
        let cfg = &self.config;
        if source_feats.is_empty()
            || source_feats.len() != source_depths.len()
            || poses.len() != source_feats.len()
        {
            candle_core::bail!(
                "depth net: need the same non-zero number of source features, depths and poses"
            );
        }
        let planes = plane_depths(cfg.planes, cfg.min_depth);
        let (_, c, h, w) = ref_feat.dims4()?;
        let mut sum: Option<Tensor> = None;
        for ((feat, depth), pose) in source_feats.iter().zip(source_depths).zip(poses) {
            let volume = depth_volume(
                ref_feat,
                feat,
                depth,
                k,
                4.0,
                pose,
                &planes,
                cfg.sample,
                cfg.round_half_pixel,
            )?;
            let cost = self.aggregate(&volume)?;
            sum = Some(match sum {
                None => cost,
                Some(s) => (s + cost)?,
            });
        }
        let l = cfg.planes;
        let cost = (sum.ok_or_else(|| candle_core::Error::Msg("no sources".into()))?
            / source_feats.len() as f64)?
            .reshape((1, l, h, w))?;
        // Context network over every plane: input [F_r, C_i].
        let per_plane = cost.reshape((l, 1, h, w))?;
        let feat_rep = ref_feat.broadcast_as((l, c, h, w))?;
        let mut x = Tensor::cat(&[&feat_rep.contiguous()?, &per_plane], 1)?;
        for conv in &self.context {
            x = leaky_relu(&conv.forward(&x)?, 0.1)?;
        }
        let cost_refined = (x.reshape((1, l, h, w))? + &cost)?;
        let (depth0, _) = self.regress(&cost, size)?;
        let (depth, probability) = self.regress(&cost_refined, size)?;
        Ok(DepthNetOutput {
            cost,
            cost_refined,
            depth0,
            depth,
            probability,
        })
    }

    /// Upsamples a `1 x L x h x w` cost to `size` and regresses depth = min_depth·L / (Σ p_i·i + 1e-16).
    fn regress(&self, cost: &Tensor, size: (usize, usize)) -> Result<(Tensor, Tensor)> {
        let l = self.config.planes;
        let up = resize_bilinear(cost, size.0, size.1)?;
        let p = softmax(&up, 1)?;
        let index = Tensor::arange(0f32, l as f32, up.device())?.reshape((1, l, 1, 1))?;
        let expected = p.broadcast_mul(&index)?.sum_keepdim(1)?;
        let depth = ((expected + 1e-16)?.recip()? * (self.config.min_depth * l as f64))?;
        Ok((depth, p))
    }

    /// Features of a `1 x 3 x H x W` normalised image.
    pub fn features(&self, image: &Tensor) -> Result<Tensor> {
        self.features.forward(image)
    }
}
