//! The feature extractor with spatial pyramid pooling shared by both DeepSFM subnets (PSMNet's design via
//! DPSNet; `architecture.md` §1): a stride-2 stem, four residual layers (the second at stride 2, the last
//! dilated), four average-pool branches stretched back bilinearly, and a last convolution to the feature
//! width; 1/4 resolution, or 1/8 with the pose net's extra 2x2 average pool.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::layers::{Conv2d, ConvBn, NormKind};
use super::ops::{avg_pool2d, resize_bilinear};

/// Widths and depths of the feature extractor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureConfig {
    /// Channels of the three stem convolutions (official 32).
    pub stem: usize,
    /// Output channels of layer1..layer4 (official 32, 64, 128, 128).
    pub channels: [usize; 4],
    /// Residual blocks in layer1..layer4 (official 3, 16, 3, 3).
    pub blocks: [usize; 4],
    /// Output channels of each pyramid branch (official 32).
    pub branch: usize,
    /// Channels of the first last-convolution (official 128).
    pub last_mid: usize,
    /// Output feature channels (official 32).
    pub out: usize,
    /// Normalisation of every block.
    pub norm: NormKind,
    /// Output stride: 4 (official; layer2 at stride 2) or 2 (layer2 at stride 1, pyramid windows
    /// doubled). Weight files from before this option have 4.
    #[serde(default = "official_stride")]
    pub stride: usize,
}

fn official_stride() -> usize {
    4
}

impl FeatureConfig {
    /// The official extractor.
    pub fn official() -> Self {
        Self {
            stem: 32,
            channels: [32, 64, 128, 128],
            blocks: [3, 16, 3, 3],
            branch: 32,
            last_mid: 128,
            out: 32,
            norm: NormKind::Batch,
            stride: 4,
        }
    }
}

/// Pool windows of branch1..branch4 at 1/4 resolution (scaled with the stride, so that they cover the same
/// part of the image).
const BRANCH_POOLS: [usize; 4] = [32, 16, 8, 4];

struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<(Conv2d, super::layers::Norm)>,
}

impl BasicBlock {
    #[allow(clippy::too_many_arguments)]
    fn new(
        vb: VarBuilder,
        cin: usize,
        c: usize,
        stride: usize,
        dilation: usize,
        downsample: bool,
        norm: NormKind,
    ) -> Result<Self> {
        let conv1 = ConvBn::new(vb.pp("conv1").pp("0"), cin, c, 3, stride, 1, dilation, norm)?;
        let conv2 = ConvBn::new(vb.pp("conv2"), c, c, 3, 1, 1, dilation, norm)?;
        let downsample = if downsample {
            let d = vb.pp("downsample");
            Some((
                Conv2d::new(d.pp("0"), cin, c, 1, stride, 0, 1, false)?,
                super::layers::Norm::new(d.pp("1"), c, norm)?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
        })
    }
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv2.forward(&self.conv1.forward(x)?.relu()?)?;
        let skip = match &self.downsample {
            Some((conv, norm)) => norm.forward(&conv.forward(x)?)?,
            None => x.clone(),
        };
        y + skip
    }
}

/// The feature extractor.
pub struct FeatureExtractor {
    stem: [ConvBn; 3],
    layers: [Vec<BasicBlock>; 4],
    branches: Vec<ConvBn>,
    last0: ConvBn,
    last2: Conv2d,
    pool: bool,
    stride: usize,
}

impl FeatureExtractor {
    /// Builds the extractor at `vb` (the `feature_extraction` prefix); `pool` adds the pose net's 2x2 pool.
    pub fn new(vb: VarBuilder, config: &FeatureConfig, pool: bool) -> Result<Self> {
        if config.stride != 2 && config.stride != 4 {
            candle_core::bail!("feature stride must be 2 or 4, not {}", config.stride);
        }
        let n = config.norm;
        let s = config.stem;
        let first = vb.pp("firstconv");
        let stem = [
            ConvBn::new(first.pp("0"), 3, s, 3, 2, 1, 1, n)?,
            ConvBn::new(first.pp("2"), s, s, 3, 1, 1, 1, n)?,
            ConvBn::new(first.pp("4"), s, s, 3, 1, 1, 1, n)?,
        ];
        let strides = [1, config.stride / 2, 1, 1];
        let dilations = [1, 1, 1, 2];
        let mut cin = s;
        let mut layers: [Vec<BasicBlock>; 4] = Default::default();
        for (l, layer) in layers.iter_mut().enumerate() {
            let c = config.channels[l];
            let lvb = vb.pp(format!("layer{}", l + 1));
            for b in 0..config.blocks[l] {
                let (stride, down) = if b == 0 {
                    (strides[l], strides[l] != 1 || cin != c)
                } else {
                    (1, false)
                };
                layer.push(BasicBlock::new(
                    lvb.pp(b.to_string()),
                    if b == 0 { cin } else { c },
                    c,
                    stride,
                    dilations[l],
                    down,
                    n,
                )?);
            }
            cin = c;
        }
        let branches = (1..=4)
            .map(|k| {
                ConvBn::new(
                    vb.pp(format!("branch{k}")).pp("1"),
                    config.channels[3],
                    config.branch,
                    1,
                    1,
                    0,
                    1,
                    n,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let concat = config.channels[1] + config.channels[3] + 4 * config.branch;
        let last = vb.pp("lastconv");
        Ok(Self {
            stem,
            layers,
            branches,
            last0: ConvBn::new(last.pp("0"), concat, config.last_mid, 3, 1, 1, 1, n)?,
            last2: Conv2d::new(last.pp("2"), config.last_mid, config.out, 1, 1, 0, 1, false)?,
            pool,
            stride: config.stride,
        })
    }

    /// The output stride: 4 or 2, times 2 with the pose net's pool.
    pub fn stride(&self) -> usize {
        if self.pool {
            2 * self.stride
        } else {
            self.stride
        }
    }

    /// Pool windows of branch1..branch4 at this stride.
    fn pools(&self) -> [usize; 4] {
        BRANCH_POOLS.map(|p| p * 4 / self.stride)
    }

    /// The stem (`firstconv`: three convolutions, each with its norm and a ReLU), at 1/2 resolution.
    pub(crate) fn stem(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        for conv in &self.stem {
            y = conv.forward(&y)?.relu()?;
        }
        Ok(y)
    }

    /// Residual layer `l` (0-based, `layer{l + 1}` in the state_dict).
    pub(crate) fn layer(&self, l: usize, x: &Tensor) -> Result<Tensor> {
        let blocks = self.layers.get(l).ok_or_else(|| {
            candle_core::Error::Msg(format!("feature extractor: no layer{}", l + 1))
        })?;
        let mut y = x.clone();
        for block in blocks {
            y = block.forward(&y)?;
        }
        Ok(y)
    }

    /// `B x 3 x H x W` normalised RGB (in [−1, 1]) to `B x out x H/s x W/s`, s the [`Self::stride`].
    /// H and W must be at least 128 (the widest pyramid window is 128 image pixels).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = self.stem(x)?;
        let mut raw = None;
        for l in 0..self.layers.len() {
            y = self.layer(l, &y)?;
            if l == 1 {
                raw = Some(y.clone());
            }
        }
        let raw =
            raw.ok_or_else(|| candle_core::Error::Msg("feature extractor: no layer2".into()))?;
        let skip = y;
        let (_, _, h, w) = skip.dims4()?;
        let pools = self.pools();
        if h < pools[0] || w < pools[0] {
            candle_core::bail!(
                "feature map {w}x{h} is smaller than the {}-pixel pyramid window (input must be at least 128x128)",
                pools[0]
            );
        }
        let mut parts = vec![raw, skip.clone()];
        // Concatenation order: raw, skip, branch4, branch3, branch2, branch1.
        for k in (0..4).rev() {
            let pooled = avg_pool2d(&skip, (pools[k], pools[k]))?;
            let b = self.branches[k].forward(&pooled)?.relu()?;
            parts.push(resize_bilinear(&b, h, w)?);
        }
        let cat = Tensor::cat(&parts, 1)?;
        let out = self.last2.forward(&self.last0.forward(&cat)?.relu()?)?;
        if self.pool {
            avg_pool2d(&out, (2, 2))
        } else {
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::NetConfig;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn output_dims(stride: usize, pool: bool) -> Result<(usize, usize, usize, usize)> {
        let config = FeatureConfig {
            stride,
            ..NetConfig::lite().depth.features
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let net = FeatureExtractor::new(vb, &config, pool)?;
        let image = Tensor::zeros((1, 3, 128, 160), DType::F32, &Device::Cpu)?;
        let out = net.forward(&image)?;
        assert_eq!(net.stride(), 128 / out.dims4()?.2);
        out.dims4()
    }

    #[test]
    fn the_stride_option_sets_the_feature_resolution() -> Result<()> {
        assert_eq!(output_dims(4, false)?, (1, 8, 32, 40));
        assert_eq!(output_dims(2, false)?, (1, 8, 64, 80));
        assert_eq!(output_dims(2, true)?, (1, 8, 32, 40));
        assert!(output_dims(3, false).is_err());
        Ok(())
    }

    #[test]
    fn weight_files_without_a_stride_are_read_as_the_official_quarter_resolution() {
        let mut json = serde_json::to_value(FeatureConfig::official()).unwrap_or_default();
        if let Some(map) = json.as_object_mut() {
            map.remove("stride");
        }
        let config: FeatureConfig = serde_json::from_value(json).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(config.stride, 4);
    }
}
