//! Small building blocks of the heads, all with working gradients: a 1×1 `Conv1d` (token-major),
//! mmcv's `ConvModule` for 1-D and 2-D, a LayerNorm written from primitive ops, multi-head
//! attention with the generic (differentiable) softmax, and a seeded dropout.
//!
//! candle's fused `LayerNorm`, `softmax_last_dim` and `sdpa` have no backward (docs/candle-notes.md §1.1), so
//! none of them is used here.

use std::sync::Mutex;

use candle_core::{D, Module, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::nn::{Activation, BatchNorm2d, BatchNormConfig, Conv2d};
use crate::{Error, Result};

/// BatchNorm of mmcv's default `BN1d`/`BN2d` (eps 1e-5, momentum 0.1).
pub(crate) fn default_bn() -> BatchNormConfig {
    BatchNormConfig::default()
}

/// PyTorch `Conv1d(c_in, c_out, 1)` applied to token-major input: `y = x Wᵀ + b`.
///
/// Weight `(c_out, c_in, 1)` as in the checkpoint.
#[derive(Debug, Clone)]
pub(crate) struct Conv1x1 {
    weight_t: Tensor, // (c_in, c_out)
    bias: Option<Tensor>,
}

impl Conv1x1 {
    pub(crate) fn new(c_in: usize, c_out: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / (c_in as f64).sqrt();
        let init = candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints((c_out, c_in, 1), "weight", init)?;
        let bias = if bias {
            Some(vb.get_with_hints(c_out, "bias", init)?)
        } else {
            None
        };
        Ok(Self {
            weight_t: weight.squeeze(2)?.t()?,
            bias,
        })
    }

    /// A biased 1×1 conv whose bias starts at `bias_init` (the heatmap prior −2.19).
    pub(crate) fn new_with_bias_init(
        c_in: usize,
        c_out: usize,
        bias_init: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let bound = 1.0 / (c_in as f64).sqrt();
        let init = candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints((c_out, c_in, 1), "weight", init)?;
        let bias = vb.get_with_hints(c_out, "bias", candle_nn::Init::Const(bias_init))?;
        Ok(Self {
            weight_t: weight.squeeze(2)?.t()?,
            bias: Some(bias),
        })
    }

    /// # Shapes
    /// - `x`: `(b, n, c_in)`; output `(b, n, c_out)`
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.broadcast_matmul(&self.weight_t)?;
        Ok(match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        })
    }
}

/// BatchNorm1d + ReLU over token-major input `(b, n, c)` (statistics over `b·n`).
pub(crate) fn bn_relu_tokens(bn: &BatchNorm2d, x: &Tensor, train: bool) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    bn.forward_relu_t(&x.reshape((b * n, c))?, train)?
        .reshape((b, n, c))
        .map_err(Into::into)
}

/// mmcv `ConvModule(Conv1d k=1, BN1d, ReLU)`: `{vb}.conv.weight`, `{vb}.bn.*`, token-major.
#[derive(Debug, Clone)]
pub(crate) struct ConvModule1d {
    conv: Conv1x1,
    bn: BatchNorm2d,
}

impl ConvModule1d {
    pub(crate) fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        let conv = Conv1x1::new(c_in, c_out, false, vb.pp("conv"))?;
        let bn = BatchNorm2d::new(c_out, default_bn(), vb.pp("bn"))?;
        Ok(Self { conv, bn })
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        bn_relu_tokens(&self.bn, &self.conv.forward(x)?, train)
    }
}

/// mmcv `ConvModule(Conv2d k×k pad k/2, BN2d, ReLU)` without conv bias: `{vb}.conv`, `{vb}.bn`.
#[derive(Debug, Clone)]
pub(crate) struct ConvModule2d {
    conv: Conv2d,
    bn: BatchNorm2d,
}

impl ConvModule2d {
    pub(crate) fn new(c_in: usize, c_out: usize, k: usize, vb: VarBuilder) -> Result<Self> {
        let cfg = Conv2dConfig {
            padding: k / 2,
            ..Default::default()
        };
        let conv = Conv2d::new_no_bias(c_in, c_out, k, cfg, vb.pp("conv"))?;
        let bn = BatchNorm2d::new(c_out, default_bn(), vb.pp("bn"))?;
        Ok(Self { conv, bn })
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.conv.forward_bn_t(x, &self.bn, Activation::Relu, train)
    }
}

/// A 2-D conv (padding `k / 2`) with bias whose bias starts at `bias_init` (e.g. −2.19 for
/// heatmaps), or at candle-nn's default when `None`.
pub(crate) fn conv2d_bias_init(
    c_in: usize,
    c_out: usize,
    k: usize,
    bias_init: Option<f64>,
    vb: VarBuilder,
) -> Result<Conv2d> {
    let cfg = Conv2dConfig {
        padding: k / 2,
        ..Default::default()
    };
    Conv2d::new_with_bias_init(c_in, c_out, k, cfg, bias_init, vb)
}

/// LayerNorm over the last dim from primitive ops (so both input and affine get gradients).
#[derive(Debug, Clone)]
pub(crate) struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub(crate) fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            eps: 1e-5,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        Ok(xn.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)?)
    }
}

/// Dropout whose masks come from a seeded ChaCha8 stream (deterministic for a given seed and
/// call order, unlike candle's, which draws from the thread RNG).
#[derive(Debug)]
pub(crate) struct SeededDropout {
    p: f32,
    rng: Mutex<ChaCha8Rng>,
}

impl SeededDropout {
    pub(crate) fn new(p: f32, seed: u64) -> Result<Self> {
        if !(0.0..1.0).contains(&p) {
            return Err(Error::InvalidArgument(format!(
                "dropout probability {p} not in [0, 1)"
            )));
        }
        Ok(Self {
            p,
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
        })
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train || self.p == 0.0 {
            return Ok(x.clone());
        }
        let n = x.elem_count();
        let keep = 1.0 / (1.0 - self.p);
        let mask: Vec<f32> = {
            let mut rng = self
                .rng
                .lock()
                .map_err(|_| Error::InvalidArgument("dropout rng poisoned".into()))?;
            (0..n)
                .map(|_| if rng.random::<f32>() < self.p { 0.0 } else { keep })
                .collect()
        };
        let mask = Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?;
        Ok((x * mask)?)
    }
}

impl Clone for SeededDropout {
    fn clone(&self) -> Self {
        let rng = self
            .rng
            .lock()
            .map(|r| r.clone())
            .unwrap_or_else(|e| e.into_inner().clone());
        Self {
            p: self.p,
            rng: Mutex::new(rng),
        }
    }
}

/// PyTorch `nn.MultiheadAttention` (`in_proj_weight`, `in_proj_bias`, `out_proj.*`), token-major.
#[derive(Debug, Clone)]
pub(crate) struct MultiHeadAttention {
    w_q: Tensor,
    w_k: Tensor,
    w_v: Tensor,
    b_q: Tensor,
    b_k: Tensor,
    b_v: Tensor,
    out: candle_nn::Linear,
    heads: usize,
}

impl MultiHeadAttention {
    pub(crate) fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            return Err(Error::InvalidArgument(format!(
                "attention: dim {dim} not divisible by {heads} heads"
            )));
        }
        let bound = (6.0 / (4 * dim) as f64).sqrt(); // xavier_uniform on (3d, d)
        let w = vb.get_with_hints(
            (3 * dim, dim),
            "in_proj_weight",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let b = vb.get_with_hints(3 * dim, "in_proj_bias", candle_nn::Init::Const(0.0))?;
        let out = candle_nn::linear(dim, dim, vb.pp("out_proj"))?;
        Ok(Self {
            w_q: w.narrow(0, 0, dim)?.t()?,
            w_k: w.narrow(0, dim, dim)?.t()?,
            w_v: w.narrow(0, 2 * dim, dim)?.t()?,
            b_q: b.narrow(0, 0, dim)?,
            b_k: b.narrow(0, dim, dim)?,
            b_v: b.narrow(0, 2 * dim, dim)?,
            out,
            heads,
        })
    }

    fn split(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        Ok(x.reshape((b, n, self.heads, d / self.heads))?
            .transpose(1, 2)?
            .contiguous()?)
    }

    /// # Shapes
    /// - `q`: `(b, nq, d)`, `k`, `v`: `(b, nk, d)`; output `(b, nq, d)`
    pub(crate) fn forward(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let (b, nq, d) = q.dims3()?;
        let dh = d / self.heads;
        let q = self.split(&q.broadcast_matmul(&self.w_q)?.broadcast_add(&self.b_q)?)?; // (b, h, nq, dh)
        let k = self.split(&k.broadcast_matmul(&self.w_k)?.broadcast_add(&self.b_k)?)?; // (b, h, nk, dh)
        let v = self.split(&v.broadcast_matmul(&self.w_v)?.broadcast_add(&self.b_v)?)?; // (b, h, nk, dh)
        let scores = (q.matmul(&k.t()?)? * (1.0 / (dh as f64).sqrt()))?; // (b, h, nq, nk)
        let attn = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let ctx = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, nq, d))?; // (b, nq, d)
        Ok(self.out.forward(&ctx)?)
    }
}
