//! Layer normalisation over the last dimension, composed from differentiable ops.
//!
//! candle-nn's `LayerNorm` takes a fused fast path (`apply_op3_no_bwd`) for contiguous inputs, so
//! neither its input nor its weight gets a gradient. This one is a custom op with its own backward
//! where [`calico_ops::use_fused`] holds (f32) and, everywhere else, its generic twin from
//! `mean`/`sqr`/`sqrt` and broadcast arithmetic ([`LayerNorm::forward_composed`]).

use candle_core::{D, DType, Tensor};
use candle_nn::VarBuilder;

use super::rowwise::LayerNormLastDim;
use crate::Result;

/// Layer normalisation over the last dimension with an affine weight and bias (PyTorch `nn.LayerNorm`).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Creates the layer with `weight` (init 1) and `bias` (init 0) of length `dim` under `vb`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }

    /// Normalises over the last dimension.
    ///
    /// # Shapes
    /// `x: (.., dim)` -> `(.., dim)`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if calico_ops::use_fused(x) && x.dtype() == DType::F32 && self.weight.dtype() == DType::F32 {
            let op = LayerNormLastDim { eps: self.eps as f32 };
            return Ok(x.contiguous()?.apply_op3(&self.weight, &self.bias, op)?);
        }
        self.forward_composed(x)
    }

    /// The generic twin (any device and dtype).
    pub fn forward_composed(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let inv_std = (var + self.eps)?.sqrt()?.recip()?;
        let normed = centred.broadcast_mul(&inv_std)?;
        Ok(normed.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)?)
    }
}

impl candle_core::Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        LayerNorm::forward(self, x).map_err(candle_core::Error::wrap)
    }
}
