//! Softmax with a backward pass (candle-nn's `softmax_last_dim` has none).

use candle_core::{DType, Tensor, shape::Dim};

use super::rowwise::SoftmaxLastDim;

use crate::Result;

/// Numerically stable softmax over `dim` (a fused custom op with backward for the last dimension of
/// f32 CPU tensors, else composed from `max`, `exp`, `sum` and `div`).
///
/// # Shapes
/// `x: any` -> same shape, each slice along `dim` sums to 1.
pub fn softmax<T: Dim>(x: &Tensor, dim: T) -> Result<Tensor> {
    let dim = dim.to_index(x.shape(), "softmax")?;
    if dim + 1 == x.rank() && x.device().is_cpu() && x.dtype() == DType::F32 {
        return Ok(x.contiguous()?.apply_op1(SoftmaxLastDim)?);
    }
    softmax_composed(x, dim)
}

/// The composed softmax (any device and dtype).
pub fn softmax_composed<T: Dim>(x: &Tensor, dim: T) -> Result<Tensor> {
    let dim = dim.to_index(x.shape(), "softmax")?;
    let max = x.max_keepdim(dim)?;
    let exp = x.broadcast_sub(&max)?.exp()?;
    let sum = exp.sum_keepdim(dim)?;
    Ok(exp.broadcast_div(&sum)?)
}
