//! Softmax with a backward pass (candle-nn's `softmax_last_dim` has none).

use candle_core::{DType, Tensor, shape::Dim};

use super::rowwise::SoftmaxLastDim;

use crate::Result;

/// Numerically stable softmax over `dim`: a fused custom op with backward for the last dimension of
/// f32 tensors where [`calico_ops::use_fused`] holds, else the generic twin (`softmax_composed`).
///
/// # Shapes
/// `x: any` -> same shape, each slice along `dim` sums to 1.
pub fn softmax<T: Dim>(x: &Tensor, dim: T) -> Result<Tensor> {
    let dim = dim.to_index(x.shape(), "softmax")?;
    if dim + 1 == x.rank() && calico_ops::use_fused(x) && x.dtype() == DType::F32 {
        return Ok(x.contiguous()?.apply_op1(SoftmaxLastDim)?);
    }
    softmax_composed(x, dim)
}

/// The generic twin: softmax from `max`, `exp`, `sum` and `div` (a kernel and a backward on every
/// device, unlike candle-nn's `softmax_last_dim`).
pub fn softmax_composed<T: Dim>(x: &Tensor, dim: T) -> Result<Tensor> {
    let dim = dim.to_index(x.shape(), "softmax")?;
    let max = x.max_keepdim(dim)?;
    let exp = x.broadcast_sub(&max)?.exp()?;
    let sum = exp.sum_keepdim(dim)?;
    Ok(exp.broadcast_div(&sum)?)
}
