//! ResNet-18/50 image backbones (He et al., CVPR 2016) with torchvision's layout and parameter names.
//!
//! candle-transformers' ResNet is inference-only (BN frozen in eval mode, a stem max pool without a
//! backward, a pooled vector as output). This trunk trains BN, uses [`crate::nn::max_pool2d`] for the
//! stem and returns the multi-scale stage outputs an FPN needs. Parameter names follow torchvision
//! (`conv1.weight`, `layer1.0.conv1.weight`, `layer2.0.downsample.0.weight`, ...), so converted
//! ImageNet checkpoints load under `encoders.camera.backbone`.

use candle_core::Tensor;
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::{Activation, BatchNorm2d, BatchNormConfig, Conv2d, max_pool2d};
use crate::{Error, Result};

/// The residual block type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ResNetBlock {
    /// Two 3x3 convs (ResNet-18/34), expansion 1.
    Basic,
    /// 1x1 -> 3x3 (strided, torchvision "v1.5") -> 1x1, expansion 4 (ResNet-50/101/152).
    Bottleneck,
}

impl ResNetBlock {
    fn expansion(self) -> usize {
        match self {
            Self::Basic => 1,
            Self::Bottleneck => 4,
        }
    }
}

/// ResNet hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResNetConfig {
    /// Residual block type.
    pub block: ResNetBlock,
    /// Blocks per stage (`layer1` .. `layer4`).
    pub layers: [usize; 4],
    /// Channels of the stem and of the first stage's 3x3 convs (64 in torchvision).
    pub base_width: usize,
    /// Which stages (0-based: 0 = `layer1`, stride 4 .. 3 = `layer4`, stride 32) are returned.
    pub out_indices: Vec<usize>,
    /// Batch-norm settings of every BN layer.
    pub bn: BatchNormConfig,
}

impl ResNetConfig {
    /// torchvision ResNet-18, returning `layer2..layer4` (128/256/512 channels, strides 8/16/32).
    pub fn resnet18() -> Self {
        Self {
            block: ResNetBlock::Basic,
            layers: [2, 2, 2, 2],
            base_width: 64,
            out_indices: vec![1, 2, 3],
            bn: BatchNormConfig::default(),
        }
    }

    /// torchvision ResNet-50, returning `layer2..layer4` (512/1024/2048 channels).
    pub fn resnet50() -> Self {
        Self {
            block: ResNetBlock::Bottleneck,
            layers: [3, 4, 6, 3],
            ..Self::resnet18()
        }
    }

    /// A narrow ResNet-10 (one basic block per stage, base width 16: 32/64/128 channels) for CPU tests.
    pub fn tiny() -> Self {
        Self {
            layers: [1, 1, 1, 1],
            base_width: 16,
            ..Self::resnet18()
        }
    }

    /// Output channels of stage `i` (0-based).
    pub fn stage_channels(&self, i: usize) -> usize {
        (self.base_width * self.block.expansion()) << i
    }

    /// Output channels of the returned stages, in order.
    pub fn out_channels(&self) -> Vec<usize> {
        self.out_indices.iter().map(|&i| self.stage_channels(i)).collect()
    }

    /// Output strides (relative to the input image) of the returned stages.
    pub fn out_strides(&self) -> Vec<usize> {
        self.out_indices.iter().map(|&i| 4 << i).collect()
    }

    fn validate(&self) -> Result<()> {
        let bad = self.base_width == 0
            || self.layers.contains(&0)
            || self.out_indices.is_empty()
            || self.out_indices.iter().any(|&i| i > 3)
            || self.out_indices.windows(2).any(|w| w[0] >= w[1]);
        if bad {
            return Err(Error::InvalidArgument(format!(
                "resnet config: layers {:?}, base width {}, out indices {:?} invalid (need non-zero, increasing indices <= 3)",
                self.layers, self.base_width, self.out_indices
            )));
        }
        Ok(())
    }
}

fn conv(c_in: usize, c_out: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Conv2d> {
    let cfg = Conv2dConfig {
        stride,
        padding: k / 2,
        ..Default::default()
    };
    Conv2d::new_no_bias(c_in, c_out, k, cfg, vb)
}

/// One residual block: `(conv, bn)` pairs, then ReLU after the residual sum.
#[derive(Debug, Clone)]
struct Block {
    convs: Vec<(Conv2d, BatchNorm2d)>,
    downsample: Option<(Conv2d, BatchNorm2d)>,
}

impl Block {
    fn new(cfg: &ResNetConfig, c_in: usize, width: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let c_out = width * cfg.block.expansion();
        let bn = |c: usize, name: &str| BatchNorm2d::new(c, cfg.bn, vb.pp(name));
        let convs = match cfg.block {
            ResNetBlock::Basic => vec![
                (conv(c_in, width, 3, stride, vb.pp("conv1"))?, bn(width, "bn1")?),
                (conv(width, width, 3, 1, vb.pp("conv2"))?, bn(width, "bn2")?),
            ],
            ResNetBlock::Bottleneck => vec![
                (conv(c_in, width, 1, 1, vb.pp("conv1"))?, bn(width, "bn1")?),
                (conv(width, width, 3, stride, vb.pp("conv2"))?, bn(width, "bn2")?),
                (conv(width, c_out, 1, 1, vb.pp("conv3"))?, bn(c_out, "bn3")?),
            ],
        };
        let downsample = if stride != 1 || c_in != c_out {
            let vbd = vb.pp("downsample");
            Some((
                conv(c_in, c_out, 1, stride, vbd.pp("0"))?,
                BatchNorm2d::new(c_out, cfg.bn, vbd.pp("1"))?,
            ))
        } else {
            None
        };
        Ok(Self { convs, downsample })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut y = x.clone();
        let last = self.convs.len() - 1;
        for (i, (c, bn)) in self.convs.iter().enumerate() {
            y = c.forward_bn_t(
                &y,
                bn,
                if i != last {
                    Activation::Relu
                } else {
                    Activation::Identity
                },
                train,
            )?;
        }
        let identity = match &self.downsample {
            Some((c, bn)) => c.forward_bn_t(x, bn, Activation::Identity, train)?,
            None => x.clone(),
        };
        Ok((y + identity)?.relu()?)
    }
}

/// A ResNet trunk returning the feature maps of the configured stages.
#[derive(Debug, Clone)]
pub struct ResNet {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    stages: Vec<Vec<Block>>,
    out_indices: Vec<usize>,
}

impl ResNet {
    /// Builds the trunk under `vb` (torchvision names: `conv1`, `bn1`, `layer1.0.conv1`, ...).
    pub fn new(cfg: &ResNetConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let w = cfg.base_width;
        let stem_cfg = Conv2dConfig {
            stride: 2,
            padding: 3,
            ..Default::default()
        };
        let conv1 = Conv2d::new_no_bias(3, w, 7, stem_cfg, vb.pp("conv1"))?;
        let bn1 = BatchNorm2d::new(w, cfg.bn, vb.pp("bn1"))?;
        let last_stage = cfg.out_indices.iter().copied().max().unwrap_or(3);
        let mut c_in = w;
        let mut stages = Vec::new();
        for (i, &n) in cfg.layers.iter().enumerate().take(last_stage + 1) {
            let vbs = vb.pp(format!("layer{}", i + 1));
            let width = w << i;
            let mut blocks = Vec::with_capacity(n);
            for j in 0..n {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                blocks.push(Block::new(cfg, c_in, width, stride, vbs.pp(j.to_string()))?);
                c_in = width * cfg.block.expansion();
            }
            stages.push(blocks);
        }
        Ok(Self {
            conv1,
            bn1,
            stages,
            out_indices: cfg.out_indices.clone(),
        })
    }

    /// # Shapes
    /// `x: (b, 3, h, w)` -> one `(b, c_i, h / s_i, w / s_i)` per out index (`s_i = 4 * 2^i`).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let x = self.conv1.forward_bn_t(x, &self.bn1, Activation::Relu, train)?; // (b, w, h/2, w/2)
        let mut x = max_pool2d(&x, 3, 2, 1)?; // (b, w, h/4, w/4)
        let mut outs = Vec::with_capacity(self.out_indices.len());
        for (i, stage) in self.stages.iter().enumerate() {
            for block in stage {
                x = block.forward_t(&x, train)?;
            }
            if self.out_indices.contains(&i) {
                outs.push(x.clone());
            }
        }
        Ok(outs)
    }
}
