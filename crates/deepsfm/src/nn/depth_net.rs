//! The depth subnet of DeepSFM (PSNet; Wei et al., ECCV 2020, §3.2, after DPSNet; `architecture.md` §2–3):
//! per source a D-CV through a 3D CNN (`n_dres0`, residual `dres1..`, `classify`) to a cost per plane,
//! averaged over sources; a context network refines each plane's cost; both costs are upsampled ×4 and
//! regressed by soft-argmax over the planes to depth = min_depth·L / ī. Our `lite` configuration sweeps
//! per-pixel hypotheses around the reference's current depth instead ([`DepthHypotheses::AroundCurrent`],
//! the local search of iterative refiners such as DeepV2D): the regression is then a correction
//! d = d⁰·exp(Σ p_i·o_i), and the identity is one of its outputs.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use super::feature::{FeatureConfig, FeatureExtractor};
use super::fill::fill_holes;
use super::layers::{Conv2d, Conv3d, Conv3dNorm, NormKind};
use super::ops::{leaky_relu, resize_bilinear, softmax, SampleMode};
use super::volume::{depth_volume, plane_depths, RelPose, Sweep};

/// Where the depth subnet's hypotheses lie.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub enum DepthHypotheses {
    /// Fronto-parallel planes at min_depth·L / i, i = 0..L (the official PSNet); depth = min_depth·L / ī.
    #[default]
    Planes,
    /// Per pixel, the reference's current depth d⁰ (holes filled by push-pull) times exp(o_i), o_i uniform
    /// in [−log_range, log_range]; depth = d⁰·exp(Σ p_i·o_i).
    AroundCurrent {
        /// Half-width of the search in log depth (0.2 = −18 % … +22 %).
        log_range: f64,
    },
}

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
    /// The hypotheses (default the official planes; weight files from before this option have planes).
    #[serde(default)]
    pub hypotheses: DepthHypotheses,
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
            hypotheses: DepthHypotheses::Planes,
        }
    }

    /// The log-depth offsets o_i of [`DepthHypotheses::AroundCurrent`] (empty for planes).
    pub fn log_offsets(&self) -> Vec<f64> {
        match self.hypotheses {
            DepthHypotheses::Planes => Vec::new(),
            DepthHypotheses::AroundCurrent { .. } if self.planes < 2 => vec![0.0; self.planes],
            DepthHypotheses::AroundCurrent { log_range } => {
                let last = (self.planes - 1) as f64;
                (0..self.planes)
                    .map(|i| log_range * (2.0 * i as f64 / last - 1.0))
                    .collect()
            }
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

/// The reference's depth with its holes filled, at the output size (`1 x 1 x H x W`) and at the feature
/// size (`h x w`, row-major): the centres of [`DepthHypotheses::AroundCurrent`].
fn centre_depth(
    ref_depth: Option<&Tensor>,
    size: (usize, usize),
    (h, w): (usize, usize),
) -> Result<(Tensor, Vec<f32>)> {
    let d = ref_depth.ok_or_else(|| {
        candle_core::Error::Msg(
            "depth net: hypotheses around the current depth need the reference's depth".into(),
        )
    })?;
    let (_, _, dh, dw) = d.dims4()?;
    let filled = fill_holes(&d.flatten_all()?.to_vec1::<f32>()?, dw, dh).ok_or_else(|| {
        candle_core::Error::Msg("depth net: the reference's depth has no valid pixel".into())
    })?;
    let full = Tensor::from_vec(filled, (1, 1, dh, dw), d.device())?;
    let full = if (dh, dw) == size {
        full
    } else {
        resize_bilinear(&full, size.0, size.1)?
    };
    let small = resize_bilinear(&full, h, w)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    Ok((full, small))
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

    /// Runs the net from precomputed features (`1 x C x h x w` each). `ref_depth` (the reference's current
    /// depth, `1 x 1 x H x W`, 0 = unknown) is needed by [`DepthHypotheses::AroundCurrent`] and ignored by
    /// planes; `source_depths` are `1 x 1 x H x W` in network units, `k` the full-resolution intrinsics
    /// (pixel centres at integers), `poses` the sources' `source_from_reference` poses; `size` = (H, W) of
    /// the output.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_features(
        &self,
        ref_feat: &Tensor,
        ref_depth: Option<&Tensor>,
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
        let offsets = cfg.log_offsets();
        let factors: Vec<f64> = offsets.iter().map(|o| o.exp()).collect();
        // Around the current depth: the filled depth at full resolution (the regression's centre) and at
        // the feature resolution (the sweep's).
        let centre = match cfg.hypotheses {
            DepthHypotheses::Planes => None,
            DepthHypotheses::AroundCurrent { .. } => Some(centre_depth(ref_depth, size, (h, w))?),
        };
        let sweep = match &centre {
            None => Sweep::Planes(&planes),
            Some((_, small)) => Sweep::AroundDepth {
                center: small,
                factors: &factors,
            },
        };
        let mut sum: Option<Tensor> = None;
        for ((feat, depth), pose) in source_feats.iter().zip(source_depths).zip(poses) {
            let volume = depth_volume(
                ref_feat,
                feat,
                depth,
                k,
                self.features.stride() as f64,
                pose,
                sweep,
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
        let centre_full = centre.as_ref().map(|(full, _)| full);
        let (depth0, _) = self.regress(&cost, size, centre_full, &offsets)?;
        let (depth, probability) = self.regress(&cost_refined, size, centre_full, &offsets)?;
        Ok(DepthNetOutput {
            cost,
            cost_refined,
            depth0,
            depth,
            probability,
        })
    }

    /// Upsamples a `1 x L x h x w` cost to `size` and regresses depth = min_depth·L / (Σ p_i·i + 1e-16), or
    /// with a `centre` (`1 x 1 x H x W`) depth = centre·exp(Σ p_i·o_i).
    fn regress(
        &self,
        cost: &Tensor,
        size: (usize, usize),
        centre: Option<&Tensor>,
        offsets: &[f64],
    ) -> Result<(Tensor, Tensor)> {
        let l = self.config.planes;
        let up = resize_bilinear(cost, size.0, size.1)?;
        let p = softmax(&up, 1)?;
        if let Some(centre) = centre {
            let o: Vec<f32> = offsets.iter().map(|&x| x as f32).collect();
            let o = Tensor::from_vec(o, (1, l, 1, 1), up.device())?;
            let expected = p.broadcast_mul(&o)?.sum_keepdim(1)?;
            return Ok(((expected.exp()? * centre)?, p));
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::NetConfig;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn lite_net() -> DepthNet {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        DepthNet::new(vb, &NetConfig::lite().depth).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn around_the_current_depth_the_regression_is_a_bounded_correction() {
        let net = lite_net();
        let offsets = net.config().log_offsets();
        let l = offsets.len();
        assert_eq!(l, 24);
        assert!((offsets[0] + 0.2).abs() < 1e-12 && (offsets[l - 1] - 0.2).abs() < 1e-12);
        let dev = Device::Cpu;
        let centre = Tensor::from_vec(
            (0..64).map(|i| 1.0 + i as f32 * 0.1).collect::<Vec<_>>(),
            (1, 1, 8, 8),
            &dev,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let ratio = |cost: &Tensor| {
            let (d, _) = net
                .regress(cost, (8, 8), Some(&centre), &offsets)
                .unwrap_or_else(|e| panic!("{e}"));
            (d / &centre)
                .and_then(|r| r.flatten_all()?.to_vec1::<f32>())
                .unwrap_or_else(|e| panic!("{e}"))
        };
        // A flat cost keeps the depth (the offsets are symmetric).
        let flat = Tensor::zeros((1, l, 2, 2), DType::F32, &dev).unwrap_or_else(|e| panic!("{e}"));
        assert!(ratio(&flat).iter().all(|r| (r - 1.0).abs() < 1e-5));
        // A cost peaked at hypothesis 17 moves every pixel by exp(o_17).
        let mut v = vec![0f32; l * 4];
        v[17 * 4..18 * 4].fill(40.0);
        let peaked = Tensor::from_vec(v, (1, l, 2, 2), &dev).unwrap_or_else(|e| panic!("{e}"));
        let want = offsets[17].exp() as f32;
        assert!(ratio(&peaked).iter().all(|r| (r - want).abs() < 1e-4));
    }

    #[test]
    fn hypotheses_around_the_current_depth_need_it() {
        let net = lite_net();
        let dev = Device::Cpu;
        let img =
            Tensor::zeros((1, 3, 128, 128), DType::F32, &dev).unwrap_or_else(|e| panic!("{e}"));
        let feat = net.features(&img).unwrap_or_else(|e| panic!("{e}"));
        let depth = Tensor::full(2.0f32, (1, 1, 128, 128), &dev).unwrap_or_else(|e| panic!("{e}"));
        let empty =
            Tensor::zeros((1, 1, 128, 128), DType::F32, &dev).unwrap_or_else(|e| panic!("{e}"));
        let k = Matrix3::new(100.0, 0.0, 63.5, 0.0, 100.0, 63.5, 0.0, 0.0, 1.0);
        let pose = RelPose {
            r: Matrix3::identity(),
            t: nalgebra::Vector3::new(0.2, 0.0, 0.0),
        };
        let run = |r: Option<&Tensor>| {
            net.forward_features(
                &feat,
                r,
                std::slice::from_ref(&feat),
                std::slice::from_ref(&depth),
                &k,
                &[pose],
                (128, 128),
            )
        };
        let msg = |r| run(r).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(msg(None).contains("need the reference's depth"));
        assert!(msg(Some(&empty)).contains("no valid pixel"));
        let out = run(Some(&depth)).unwrap_or_else(|e| panic!("{e}"));
        let v = out
            .depth
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .unwrap_or_else(|e| panic!("{e}"));
        // Whatever the weights, the output stays within the hypotheses: 2·exp(±0.2).
        assert!(v.iter().all(|d| *d >= 1.63 && *d <= 2.45), "{:?}", &v[..4]);
    }
}
