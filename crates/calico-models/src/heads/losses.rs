//! Losses of the detection and segmentation heads: Gaussian focal (CenterNet, Zhou et al. 2019),
//! sigmoid focal (Lin et al., "Focal Loss for Dense Object Detection", ICCV 2017) and weighted L1.
//!
//! The focal losses run as one fused custom op with its own backward where
//! [`calico_ops::use_fused`] holds (f32; see `nn/focal.rs`): one pass forward, one pass backward, f64
//! partial sums in a fixed order. The `*_composed` versions, their generic twins, build the same
//! losses from primitive candle ops (every one with a kernel and a gradient on every device): the path
//! in the generic mode, on other devices and dtypes.

use candle_core::{DType, Tensor, Var};

use crate::Result;
use crate::nn::focal::{FocalKind, FocalLoss};

/// Whether the fused CPU op applies to `logits` / `target`.
fn fused(logits: &Tensor, target: &Tensor) -> bool {
    calico_ops::use_fused(logits)
        && logits.dtype() == DType::F32
        && target.dtype() == DType::F32
        && logits.elem_count() > 0
}

/// Per-group sums of the fused focal op; `logits`, `target` are reshaped to `(b, k, m)`.
fn focal_sums(logits: &Tensor, target: &Tensor, kind: FocalKind, b: usize, k: usize) -> Result<Tensor> {
    let m = logits.elem_count() / (b * k).max(1);
    let x = logits.contiguous()?.reshape((b, k, m))?;
    let t = target.contiguous()?.reshape((b, k, m))?;
    Ok(x.apply_op2(&t, FocalLoss { kind, groups: k })?)
}

fn check_same_shape(what: &'static str, logits: &Tensor, target: &Tensor) -> Result<()> {
    if logits.dims() != target.dims() {
        return Err(crate::Error::shape(what, logits.dims(), target.dims()));
    }
    Ok(())
}

/// `log(sigmoid(x))` and `log(1 - sigmoid(x))`, numerically stable: `-softplus(∓x)`.
fn log_sigmoids(logits: &Tensor) -> Result<(Tensor, Tensor)> {
    // softplus(x) = relu(x) + log(1 + exp(-|x|))
    let tail = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    let log_p = (logits.neg()?.relu()? + &tail)?.neg()?;
    let log_1mp = (logits.relu()? + &tail)?.neg()?;
    Ok((log_p, log_1mp))
}

/// Gaussian focal loss of CenterNet / mmdet3d `GaussianFocalLoss` (α = 2, γ = 4), summed.
///
/// `pos = target == 1` (a Gaussian peak), `loss = -Σ [pos·(1-p)^α·log p + (1-t)^γ·p^α·log(1-p)]`.
/// The caller divides by `max(num_pos, 1)`, as mmdet3d's `avg_factor`. Probabilities are clamped to
/// `[1e-4, 1 - 1e-4]` as mmdet3d's `clip_sigmoid`.
///
/// # Shapes
/// - `logits`, `target`: any shape, equal; output: scalar
pub fn gaussian_focal_loss_sum(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    check_same_shape("gaussian focal loss target", logits, target)?;
    if fused(logits, target) {
        return Ok(focal_sums(logits, target, FocalKind::Gaussian, 1, 1)?.reshape(())?);
    }
    gaussian_focal_loss_sum_composed(logits, target)
}

/// [`gaussian_focal_loss_sum`] composed from primitive candle ops (the generic twin).
pub fn gaussian_focal_loss_sum_composed(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let p = candle_nn::ops::sigmoid(logits)?.clamp(1e-4f32, 1.0 - 1e-4)?;
    let pos = target.ge(1.0 - 1e-6)?.to_dtype(logits.dtype())?;
    let neg_w = (1.0 - target)?.powf(4.0)?;
    let one_m_p = (1.0 - &p)?;
    let pos_loss = (p.log()? * one_m_p.sqr()? * pos)?;
    let neg_loss = (one_m_p.log()? * p.sqr()? * neg_w)?;
    Ok((pos_loss + neg_loss)?.sum_all()?.neg()?)
}

/// Sigmoid focal loss, summed over all elements.
///
/// `loss = -Σ [t·α·(1-p)^γ·log p + (1-t)·(1-α)·p^γ·log(1-p)]`; with `alpha = None` both terms have
/// weight 1 (BEVFusion's map head: γ = 2, no α).
///
/// # Shapes
/// - `logits`, `target`: any shape, equal, `target` in `[0, 1]`; output: scalar
pub fn sigmoid_focal_loss_sum(
    logits: &Tensor,
    target: &Tensor,
    gamma: f32,
    alpha: Option<f32>,
) -> Result<Tensor> {
    check_same_shape("sigmoid focal loss target", logits, target)?;
    if fused(logits, target) {
        return Ok(focal_sums(logits, target, sigmoid_kind(gamma, alpha), 1, 1)?.reshape(())?);
    }
    sigmoid_focal_loss_sum_composed(logits, target, gamma, alpha)
}

fn sigmoid_kind(gamma: f32, alpha: Option<f32>) -> FocalKind {
    let (a_pos, a_neg) = match alpha {
        Some(a) => (a, 1.0 - a),
        None => (1.0, 1.0),
    };
    FocalKind::Sigmoid { gamma, a_pos, a_neg }
}

/// [`sigmoid_focal_loss_sum`] per class: the sums over `b` and the spatial dims of each of the `k`
/// channels.
///
/// # Shapes
/// - `logits`, `target`: `(b, k, ..)`, equal; output `(k,)`
pub fn sigmoid_focal_loss_per_class(
    logits: &Tensor,
    target: &Tensor,
    gamma: f32,
    alpha: Option<f32>,
) -> Result<Tensor> {
    check_same_shape("sigmoid focal loss target", logits, target)?;
    let (b, k) = (logits.dim(0)?, logits.dim(1)?);
    if fused(logits, target) {
        return focal_sums(logits, target, sigmoid_kind(gamma, alpha), b, k);
    }
    // The generic twin: the element-wise terms, summed over every axis but the class axis.
    let terms = sigmoid_focal_terms(logits, target, gamma, alpha)?;
    let axes: Vec<usize> = (0..terms.rank()).filter(|&d| d != 1).collect();
    Ok(terms.sum(axes.as_slice())?)
}

/// [`sigmoid_focal_loss_sum`] composed from primitive candle ops (the generic twin).
pub fn sigmoid_focal_loss_sum_composed(
    logits: &Tensor,
    target: &Tensor,
    gamma: f32,
    alpha: Option<f32>,
) -> Result<Tensor> {
    Ok(sigmoid_focal_terms(logits, target, gamma, alpha)?.sum_all()?)
}

/// The element-wise sigmoid focal loss terms (same shape as `logits`), from primitive candle ops.
fn sigmoid_focal_terms(logits: &Tensor, target: &Tensor, gamma: f32, alpha: Option<f32>) -> Result<Tensor> {
    let p = candle_nn::ops::sigmoid(logits)?;
    let (log_p, log_1mp) = log_sigmoids(logits)?;
    let one_m_p = (1.0 - &p)?;
    let (a_pos, a_neg) = match alpha {
        Some(a) => (a as f64, 1.0 - a as f64),
        None => (1.0, 1.0),
    };
    let pos = ((target * one_m_p.powf(gamma as f64)?)? * log_p)?.affine(a_pos, 0.0)?;
    let neg = (((1.0 - target)? * p.powf(gamma as f64)?)? * log_1mp)?.affine(a_neg, 0.0)?;
    Ok((pos + neg)?.neg()?)
}

/// Weighted L1: `Σ w·|pred - target|`.
///
/// # Shapes
/// - `pred`, `target`: `(.., k)`; `weight` broadcastable to them; output: scalar
pub fn weighted_l1_sum(pred: &Tensor, target: &Tensor, weight: &Tensor) -> Result<Tensor> {
    Ok((pred - target)?.abs()?.broadcast_mul(weight)?.sum_all()?)
}

/// Sum of the squared gradient norms of `vars` (for clipping and tests).
pub fn grad_norm(grads: &candle_core::backprop::GradStore, vars: &[Var]) -> Result<f32> {
    let mut total = 0f32;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            total += g.sqr()?.sum_all()?.to_scalar::<f32>()?;
        }
    }
    Ok(total.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    #[test]
    fn gaussian_focal_reference_values() -> Result<()> {
        // Hand computation: x = 0 → p = 0.5. pos (t=1): -(0.25·ln 0.5) = 0.173287;
        // neg with t = 0.5: -(0.5^4 · 0.25 · ln 0.5) = 0.0108304.
        let l = gaussian_focal_loss_sum(&t(&[0.0, 0.0]), &t(&[1.0, 0.5]))?.to_scalar::<f32>()?;
        assert!((l - (0.173_287 + 0.010_830_4)).abs() < 1e-5, "{l}");
        Ok(())
    }

    #[test]
    fn sigmoid_focal_reference_values() -> Result<()> {
        // x = 2, t = 1, γ = 2, α = 0.25: p = 0.880797; 0.25·(0.119203)^2·(-ln p) = 0.000450891.
        let l = sigmoid_focal_loss_sum(&t(&[2.0]), &t(&[1.0]), 2.0, Some(0.25))?.to_scalar::<f32>()?;
        assert!((l - 4.508_91e-4).abs() < 1e-7, "{l}");
        // x = 2, t = 0, no α: p^2·(-ln(1-p)) = 0.775803·2.126928 = 1.650079.
        let l = sigmoid_focal_loss_sum(&t(&[2.0]), &t(&[0.0]), 2.0, None)?.to_scalar::<f32>()?;
        assert!((l - 1.650_08).abs() < 1e-4, "{l}");
        // Stable at large logits.
        let l = sigmoid_focal_loss_sum(&t(&[80.0, -80.0]), &t(&[1.0, 0.0]), 2.0, None)?.to_scalar::<f32>()?;
        assert!(l.is_finite() && l < 1e-6);
        Ok(())
    }
}
