//! Convolutions whose backward works for every input size, and mmcv's `ConvModule`.
//!
//! candle 0.11.1's conv2d backward derives the `conv_transpose2d` output padding from the input
//! *height* and applies it to both axes, so a strided conv whose height and width leave different
//! remainders (e.g. stride 2 on a 4x11 map) fails in backward with a shape mismatch. [`Conv2d`]
//! zero-pads the input on the bottom or right until both remainders agree: the extra zeros fall
//! where the implicit padding already was, so the output is unchanged and the backward succeeds.
//! Where [`calico_ops::use_fused`] holds (CPU, `fused` mode), [`Conv2d::forward`] goes further: the
//! conv is `im2col` + one large GEMM per image with the bias fused in, and its own GEMM + `col2im`
//! backward, instead of candle's tiled conv and direct-loop `conv_transpose2d` input gradient (see
//! `conv_op.rs`). Its generic twin ([`Conv2d::forward_candle`]: candle's `conv2d`, which has a kernel
//! on every device, cuDNN with the `cudnn` feature, and a backward) runs everywhere else.

use candle_core::{DType, Module, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};

use super::conv_op::{ConvGeom, conv2d_gemm};
use super::{Activation, BatchNorm2d, BatchNormConfig};
use crate::Result;

/// A 2-D convolution (candle-nn's parameters and names) with the backward fix described above.
#[derive(Debug, Clone)]
pub struct Conv2d {
    inner: candle_nn::Conv2d,
    kernel: [usize; 2],
}

impl Conv2d {
    /// A `kernel x kernel` conv with bias (`weight`, `bias` under `vb`), initialised as
    /// `candle_nn::conv2d` (bias uniform in `±1/sqrt(c_in)`).
    pub fn new(c_in: usize, c_out: usize, kernel: usize, cfg: Conv2dConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            inner: candle_nn::conv2d(c_in, c_out, kernel, cfg, vb)?,
            kernel: [kernel; 2],
        })
    }

    /// A `kernel x kernel` conv without bias (`weight` under `vb`).
    pub fn new_no_bias(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        cfg: Conv2dConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            inner: candle_nn::conv2d_no_bias(c_in, c_out, kernel, cfg, vb)?,
            kernel: [kernel; 2],
        })
    }

    /// A conv with bias whose bias starts at `bias_init` (e.g. the heatmap prior −2.19) or, for
    /// `None`, uniform in `±1/sqrt(c_in·k·k)` (PyTorch's default fan-in bound).
    pub fn new_with_bias_init(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        cfg: Conv2dConfig,
        bias_init: Option<f64>,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (c_out, c_in / cfg.groups.max(1), kernel, kernel),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let init = match bias_init {
            Some(v) => candle_nn::Init::Const(v),
            None => {
                let bound = 1.0 / ((c_in * kernel * kernel) as f64).sqrt();
                candle_nn::Init::Uniform {
                    lo: -bound,
                    up: bound,
                }
            }
        };
        let bias = vb.get_with_hints(c_out, "bias", init)?;
        Ok(Self {
            inner: candle_nn::Conv2d::new(weight, Some(bias), cfg),
            kernel: [kernel; 2],
        })
    }

    /// The wrapped candle-nn conv.
    pub fn inner(&self) -> &candle_nn::Conv2d {
        &self.inner
    }

    /// # Shapes
    /// `x: (b, c_in, h, w)` -> `(b, c_out, (h + 2p - d(k-1) - 1)/s + 1, ..)`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let cfg = self.inner.config();
        let fast = calico_ops::use_fused(x)
            && matches!(x.dtype(), DType::F32 | DType::F64)
            && cfg.dilation == 1
            && cfg.groups == 1;
        if fast {
            return Ok(conv2d_gemm(
                x,
                self.inner.weight(),
                self.inner.bias(),
                cfg.stride,
                cfg.padding,
            )?);
        }
        self.forward_candle(x)
    }

    /// `act(bn(conv(x)))`: where [`calico_ops::use_fused`] holds, one fused conv + batch-norm op (the
    /// same results as [`Conv2d::forward`] then [`BatchNorm2d::forward_act_t`], with one full-size
    /// gradient accumulation less in backward; see `conv_bn_op.rs`); elsewhere the two generic twins.
    ///
    /// # Shapes
    /// `x: (b, c_in, h, w)` -> `(b, c_out, h', w')`
    pub fn forward_bn_t(&self, x: &Tensor, bn: &BatchNorm2d, act: Activation, train: bool) -> Result<Tensor> {
        bn.forward_conv_t(self, x, train, act)
    }

    /// The geometry of the fused CPU path, or `None` where `forward` takes candle's path (the generic
    /// mode, off the CPU, dilated or grouped) or the conv has a bias (not part of the fused conv + BN op).
    pub(crate) fn fused_geometry(&self, x: &Tensor) -> Option<ConvGeom> {
        let cfg = self.inner.config();
        let (_, _, kh, kw) = self.inner.weight().dims4().ok()?;
        let fast = calico_ops::use_fused(x)
            && x.rank() == 4
            && cfg.dilation == 1
            && cfg.groups == 1
            && self.inner.bias().is_none();
        fast.then_some(ConvGeom {
            kh,
            kw,
            stride: cfg.stride,
            padding: cfg.padding,
        })
    }

    /// The generic twin: candle's conv2d (with the parity fix); used in the generic mode, off the CPU
    /// and for dilated/grouped convs.
    pub fn forward_candle(&self, x: &Tensor) -> Result<Tensor> {
        let cfg = self.inner.config();
        if cfg.stride > 1 {
            let (_, _, h, w) = x.dims4()?;
            let rem = |len: usize, k: usize| {
                (len + 2 * cfg.padding).saturating_sub(cfg.dilation * (k - 1) + 1) % cfg.stride
            };
            let (rh, rw) = (rem(h, self.kernel[0]), rem(w, self.kernel[1]));
            if rh > rw {
                return Ok(self.inner.forward(&x.pad_with_zeros(3, 0, rh - rw)?)?);
            }
            if rw > rh {
                return Ok(self.inner.forward(&x.pad_with_zeros(2, 0, rw - rh)?)?);
            }
        }
        Ok(self.inner.forward(x)?)
    }
}

/// mmcv's `ConvModule`: `conv` (`conv.weight`, no bias) -> `bn` -> ReLU.
#[derive(Debug, Clone)]
pub struct ConvModule {
    conv: Conv2d,
    bn: BatchNorm2d,
}

impl ConvModule {
    /// A `kernel x kernel` conv from `c_in` to `c_out` with `conv_cfg`'s stride and padding.
    pub fn new(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        conv_cfg: Conv2dConfig,
        bn_cfg: BatchNormConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv = Conv2d::new_no_bias(c_in, c_out, kernel, conv_cfg, vb.pp("conv"))?;
        let bn = BatchNorm2d::new(c_out, bn_cfg, vb.pp("bn"))?;
        Ok(Self { conv, bn })
    }

    /// # Shapes
    /// `x: (b, c_in, h, w)` -> `(b, c_out, h', w')`
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.conv.forward_bn_t(x, &self.bn, Activation::Relu, train)
    }
}
