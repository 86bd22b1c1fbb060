//! SECOND 2-D backbone and SECONDFPN neck (Yan et al., "SECOND: Sparsely Embedded Convolutional
//! Detection", Sensors 2018; mmdet3d `backbones/second.py`, `necks/second_fpn.py`).
//!
//! Used twice: inside the LiDAR encoder (PointPillars pseudo-image → multi-scale BEV, docs/method.md §11
//! choice 10) and as the post-fusion BEV decoder (docs/method.md §2.4).

use candle_core::Tensor;
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::{Activation, BatchNorm2d, BatchNormConfig, Conv2d, conv_transpose_k_eq_s};

use crate::{Error, Result};

/// BatchNorm settings of BEVFusion's 2-D BEV blocks (eps 1e-3, momentum 0.01).
pub(crate) fn bn_config() -> BatchNormConfig {
    BatchNormConfig::bev()
}

/// `Conv2d(no bias) → BN → ReLU`, stored as an mmcv `Sequential` (`{i}.weight`, `{i+1}.*`).
#[derive(Debug, Clone)]
pub(crate) struct ConvBnRelu {
    conv: Conv2d,
    bn: BatchNorm2d,
}

impl ConvBnRelu {
    /// Builds the block; `vb_conv`/`vb_bn` are the two sequential slots.
    pub(crate) fn new(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        cfg: Conv2dConfig,
        vb_conv: VarBuilder,
        vb_bn: VarBuilder,
    ) -> Result<Self> {
        let conv = Conv2d::new_no_bias(c_in, c_out, kernel, cfg, vb_conv)?;
        let bn = BatchNorm2d::new(c_out, bn_config(), vb_bn)?;
        Ok(Self { conv, bn })
    }

    /// # Shapes
    /// - `x`: `(b, c_in, h, w)`; output `(b, c_out, h / stride, w / stride)`
    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.conv.forward_bn_t(x, &self.bn, Activation::Relu, train)
    }
}

/// SECOND backbone configuration (mmdet3d `SECOND`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SecondConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels of each stage.
    pub out_channels: Vec<usize>,
    /// Extra 3×3 convs per stage after the (strided) first conv.
    pub layer_nums: Vec<usize>,
    /// Stride of the first conv of each stage.
    pub layer_strides: Vec<usize>,
}

impl SecondConfig {
    /// BEVFusion PointPillars: 64 → [64, 128, 256], layers [3, 5, 5], strides [2, 2, 2].
    pub fn pointpillars() -> Self {
        Self {
            in_channels: 64,
            out_channels: vec![64, 128, 256],
            layer_nums: vec![3, 5, 5],
            layer_strides: vec![2, 2, 2],
        }
    }

    /// BEVFusion fusion decoder: 256 → [128, 256], layers [5, 5], strides [1, 2] (docs/method.md §2.4).
    pub fn decoder() -> Self {
        Self {
            in_channels: 256,
            out_channels: vec![128, 256],
            layer_nums: vec![5, 5],
            layer_strides: vec![1, 2],
        }
    }

    fn validate(&self) -> Result<()> {
        let n = self.out_channels.len();
        if n == 0 || self.layer_nums.len() != n || self.layer_strides.len() != n {
            return Err(Error::InvalidArgument(format!(
                "second: out_channels, layer_nums and layer_strides must have the same non-zero length, got {}, {}, {}",
                n,
                self.layer_nums.len(),
                self.layer_strides.len()
            )));
        }
        if self.layer_strides.contains(&0) {
            return Err(Error::InvalidArgument("second: layer stride 0".into()));
        }
        Ok(())
    }
}

/// SECOND backbone: stages of strided 3×3 conv + BN + ReLU followed by `layer_nums` 3×3 blocks.
///
/// Parameter paths mirror mmdet3d: `blocks.{stage}.{3k}.weight` (conv), `blocks.{stage}.{3k+1}.*` (BN).
#[derive(Debug, Clone)]
pub struct Second {
    stages: Vec<Vec<ConvBnRelu>>,
}

impl Second {
    /// Builds the backbone under `vb` (e.g. `decoder.backbone`).
    pub fn new(cfg: &SecondConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let vb = vb.pp("blocks");
        let mut stages = Vec::with_capacity(cfg.out_channels.len());
        let mut c_in = cfg.in_channels;
        for (s, (&c_out, (&n, &stride))) in cfg
            .out_channels
            .iter()
            .zip(cfg.layer_nums.iter().zip(&cfg.layer_strides))
            .enumerate()
        {
            let vbs = vb.pp(s);
            let mut blocks = Vec::with_capacity(n + 1);
            let first = Conv2dConfig {
                padding: 1,
                stride,
                ..Default::default()
            };
            blocks.push(ConvBnRelu::new(c_in, c_out, 3, first, vbs.pp(0), vbs.pp(1))?);
            let same = Conv2dConfig {
                padding: 1,
                ..Default::default()
            };
            for k in 1..=n {
                blocks.push(ConvBnRelu::new(
                    c_out,
                    c_out,
                    3,
                    same,
                    vbs.pp(3 * k),
                    vbs.pp(3 * k + 1),
                )?);
            }
            stages.push(blocks);
            c_in = c_out;
        }
        Ok(Self { stages })
    }

    /// Runs all stages and returns every stage output.
    ///
    /// # Shapes
    /// - `x`: `(b, c_in, nx, ny)`
    /// - output `i`: `(b, out_channels[i], nx / Π strides[..=i], ny / Π strides[..=i])`
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let mut outs = Vec::with_capacity(self.stages.len());
        let mut h = x.clone();
        for stage in &self.stages {
            for block in stage {
                h = block.forward_t(&h, train)?; // (b, c_s, nx_s, ny_s)
            }
            outs.push(h.clone());
        }
        Ok(outs)
    }
}

/// SECONDFPN neck configuration (mmdet3d `SECONDFPN`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SecondFpnConfig {
    /// Input channels, one per backbone stage.
    pub in_channels: Vec<usize>,
    /// Output channels per stage (the outputs are concatenated).
    pub out_channels: Vec<usize>,
    /// Upsample factor per stage; `0.5` means a stride-2 conv (downsample).
    pub upsample_strides: Vec<f32>,
}

impl SecondFpnConfig {
    /// BEVFusion PointPillars: [64, 128, 256] → [128, 128, 128], upsample [0.5, 1, 2].
    pub fn pointpillars() -> Self {
        Self {
            in_channels: vec![64, 128, 256],
            out_channels: vec![128, 128, 128],
            upsample_strides: vec![0.5, 1.0, 2.0],
        }
    }

    /// BEVFusion fusion decoder: [128, 256] → [256, 256], upsample [1, 2] (docs/method.md §2.4).
    pub fn decoder() -> Self {
        Self {
            in_channels: vec![128, 256],
            out_channels: vec![256, 256],
            upsample_strides: vec![1.0, 2.0],
        }
    }

    /// Sum of the output channels (the neck output width).
    pub fn total_out_channels(&self) -> usize {
        self.out_channels.iter().sum()
    }
}

/// How one FPN branch changes resolution.
#[derive(Debug, Clone)]
enum Resample {
    /// Transposed conv with kernel = stride = `s` (weight `(c_in, c_out, s, s)`).
    Up { weight: Tensor, s: usize },
    /// Strided conv with kernel = stride.
    Down(Conv2d),
}

/// SECONDFPN: per stage a (transposed) conv + BN + ReLU to a common resolution, then concat.
///
/// Parameter paths mirror mmdet3d: `deblocks.{i}.0.weight`, `deblocks.{i}.1.*`.
#[derive(Debug, Clone)]
pub struct SecondFpn {
    branches: Vec<(Resample, BatchNorm2d)>,
}

impl SecondFpn {
    /// Builds the neck under `vb` (e.g. `decoder.neck`).
    pub fn new(cfg: &SecondFpnConfig, vb: VarBuilder) -> Result<Self> {
        let n = cfg.in_channels.len();
        if n == 0 || cfg.out_channels.len() != n || cfg.upsample_strides.len() != n {
            return Err(Error::InvalidArgument(format!(
                "second_fpn: in_channels, out_channels and upsample_strides must have the same non-zero length, got {}, {}, {}",
                n,
                cfg.out_channels.len(),
                cfg.upsample_strides.len()
            )));
        }
        let vb = vb.pp("deblocks");
        let mut branches = Vec::with_capacity(n);
        for i in 0..n {
            let (c_in, c_out, s) = (cfg.in_channels[i], cfg.out_channels[i], cfg.upsample_strides[i]);
            let vbi = vb.pp(i);
            let resample = if s >= 1.0 {
                let k = s.round() as usize;
                let init = candle_nn::init::DEFAULT_KAIMING_NORMAL;
                let weight = vbi.pp(0).get_with_hints((c_in, c_out, k, k), "weight", init)?;
                Resample::Up { weight, s: k }
            } else if s > 0.0 {
                let k = (1.0 / s).round() as usize;
                let conv_cfg = Conv2dConfig {
                    stride: k,
                    ..Default::default()
                };
                Resample::Down(Conv2d::new_no_bias(c_in, c_out, k, conv_cfg, vbi.pp(0))?)
            } else {
                return Err(Error::InvalidArgument(format!(
                    "second_fpn: upsample stride {s} must be > 0"
                )));
            };
            let bn = BatchNorm2d::new(c_out, bn_config(), vbi.pp(1))?;
            branches.push((resample, bn));
        }
        Ok(Self { branches })
    }

    /// Resamples every stage to a common resolution and concatenates along channels.
    ///
    /// # Shapes
    /// - `xs[i]`: `(b, in_channels[i], h_i, w_i)`
    /// - output: `(b, Σ out_channels, h_0 · upsample_strides[0], …)`
    pub fn forward_t(&self, xs: &[Tensor], train: bool) -> Result<Tensor> {
        if xs.len() != self.branches.len() {
            return Err(Error::LengthMismatch {
                what: "second fpn input maps",
                expected: self.branches.len(),
                got: xs.len(),
            });
        }
        let mut outs = Vec::with_capacity(xs.len());
        for (x, (resample, bn)) in xs.iter().zip(&self.branches) {
            let y = match resample {
                Resample::Up { weight, s } => {
                    bn.forward_relu_t(&conv_transpose_k_eq_s(x, weight, *s)?, train)?
                }
                Resample::Down(conv) => conv.forward_bn_t(x, bn, Activation::Relu, train)?,
            };
            outs.push(y); // (b, c_out_i, h, w)
        }
        Ok(Tensor::cat(&outs, 1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn conv_transpose_gemm_matches_candle() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (2, 3, 4, 5), &dev)?;
        for s in [1usize, 2, 4] {
            let w = Tensor::randn(0f32, 1., (3, 6, s, s), &dev)?;
            let ours = conv_transpose_k_eq_s(&x, &w, s)?;
            let theirs = x.conv_transpose2d(&w, 0, 0, s, 1)?;
            let diff = (ours - theirs)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(diff < 1e-4, "s={s} diff={diff}");
        }
        Ok(())
    }

    #[test]
    fn second_fpn_shapes() -> Result<()> {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let cfg = SecondConfig {
            in_channels: 4,
            out_channels: vec![4, 8, 8],
            layer_nums: vec![1, 1, 1],
            layer_strides: vec![2, 2, 2],
        };
        let fpn_cfg = SecondFpnConfig {
            in_channels: vec![4, 8, 8],
            out_channels: vec![4, 4, 4],
            upsample_strides: vec![0.5, 1.0, 2.0],
        };
        let second = Second::new(&cfg, vb.pp("backbone"))?;
        let fpn = SecondFpn::new(&fpn_cfg, vb.pp("neck"))?;
        let x = Tensor::randn(0f32, 1., (1, 4, 32, 32), &dev)?;
        let outs = second.forward_t(&x, true)?;
        assert_eq!(outs[2].dims(), &[1, 8, 4, 4]);
        let y = fpn.forward_t(&outs, true)?;
        assert_eq!(y.dims(), &[1, 12, 8, 8]);
        assert!(
            vm.data()
                .lock()
                .map(|d| d.contains_key("backbone.blocks.1.3.weight"))
                .unwrap_or(false)
        );
        assert!(
            vm.data()
                .lock()
                .map(|d| d.contains_key("neck.deblocks.2.1.running_var"))
                .unwrap_or(false)
        );
        Ok(())
    }
}
