//! 2-D batch normalisation with train/eval modes (PyTorch `nn.BatchNorm2d`).
//!
//! On the CPU (f32) training and evaluation run as one fused custom op (`batch_norm_op.rs`),
//! optionally with the following ReLU; other devices and dtypes use candle-nn's `BatchNorm`.
//!
//! candle-nn's `BatchNorm::forward_t(x, true)` normalises with the biased batch variance, lets the
//! gradient flow through the batch mean and variance, and updates the running mean and the
//! *unbiased* running variance with `running = (1 - momentum) * running + momentum * batch`, exactly
//! as PyTorch does (checked in `tests/nn_blocks.rs`). This wrapper only fixes the config and the
//! parameter names (`weight`, `bias`, `running_mean`, `running_var`). The running statistics are
//! `Var`s in the `VarMap` (so they are saved with the weights) but never receive a gradient; see
//! [`crate::nn::is_running_stat`].

use std::cell::Cell;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Tensor, Var};
use candle_nn::{ModuleT, VarBuilder};
use serde::{Deserialize, Serialize};

use super::Conv2d;
use super::batch_norm_op::{BatchNormOp, Stats};
use super::conv_bn_op::ConvBnOp;
use crate::{Error, Result};

/// Batch-norm hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchNormConfig {
    /// Added to the variance before the square root.
    pub eps: f64,
    /// Weight of the batch statistic in the running average (PyTorch convention).
    pub momentum: f64,
}

impl BatchNormConfig {
    /// BEVFusion's BEV blocks and PillarFeatureNet (mmdet3d `BN`, eps 1e-3, momentum 0.01).
    pub fn bev() -> Self {
        Self {
            eps: 1e-3,
            momentum: 0.01,
        }
    }
}

impl Default for BatchNormConfig {
    /// PyTorch's defaults: eps 1e-5, momentum 0.1.
    fn default() -> Self {
        Self {
            eps: 1e-5,
            momentum: 0.1,
        }
    }
}

thread_local! {
    static MOMENTUM_OVERRIDE: Cell<Option<f64>> = const { Cell::new(None) };
}

/// While alive, every [`BatchNorm2d`] forward in training mode **on this thread** updates its running
/// statistics with `momentum` instead of its configured one.
///
/// This is what precise-BN recalibration needs (Wu & Johnson, "Rethinking 'Batch' in BatchNorm", 2021):
/// forwarding batch `k = 0, 1, ..` under `MomentumOverride::set(1 / (k + 1))` leaves every running
/// statistic equal to the plain average of the `k + 1` batch statistics, computed with the final weights.
/// Short schedules need it: with BEVFusion's momentum 0.01, 20 steps leave 82 % of the running statistics
/// at their initial values (mean 0, variance 1), and the evaluation-mode network is not the trained one.
/// Thread-local, so concurrent models on other threads are unaffected; dropping the guard restores the
/// previous state.
#[derive(Debug)]
pub struct MomentumOverride {
    previous: Option<f64>,
}

impl MomentumOverride {
    /// Overrides the momentum (in `(0, 1]`) on this thread until the guard is dropped.
    pub fn set(momentum: f64) -> Result<Self> {
        if !(momentum > 0.0 && momentum <= 1.0) {
            return Err(Error::InvalidArgument(format!(
                "batch norm momentum override {momentum} is not in (0, 1]"
            )));
        }
        let previous = MOMENTUM_OVERRIDE.with(|c| c.replace(Some(momentum)));
        Ok(Self { previous })
    }

    /// The override active on this thread, if any.
    pub fn current() -> Option<f64> {
        MOMENTUM_OVERRIDE.with(|c| c.get())
    }
}

impl Drop for MomentumOverride {
    fn drop(&mut self) {
        MOMENTUM_OVERRIDE.with(|c| c.set(self.previous));
    }
}

/// Precise-BN recalibration: calls `forward(k)` for `k in 0..batches`, each a training-mode forward pass
/// of the model (no optimizer step needed) under [`MomentumOverride`] `1 / (k + 1)`, so that afterwards
/// every running mean and variance the passes touched is the average of its `batches` batch statistics
/// under the current weights. `batches == 0` does nothing.
pub fn recalibrate_batch_norm<F, E>(batches: usize, mut forward: F) -> std::result::Result<(), E>
where
    F: FnMut(usize) -> std::result::Result<(), E>,
    E: From<Error>,
{
    for k in 0..batches {
        let _guard = MomentumOverride::set(1.0 / (k + 1) as f64)?;
        forward(k)?;
    }
    Ok(())
}

/// Batch normalisation over the channel axis of `(b, c, ..)` tensors.
#[derive(Debug, Clone)]
pub struct BatchNorm2d {
    inner: candle_nn::BatchNorm,
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    cfg: BatchNormConfig,
}

impl BatchNorm2d {
    /// Creates the layer for `channels` channels under `vb`.
    pub fn new(channels: usize, cfg: BatchNormConfig, vb: VarBuilder) -> Result<Self> {
        let ccfg = candle_nn::BatchNormConfig {
            eps: cfg.eps,
            remove_mean: true,
            affine: true,
            momentum: cfg.momentum,
        };
        let inner = candle_nn::batch_norm(channels, ccfg, vb)?;
        let (weight, bias) = inner
            .weight_and_bias()
            .map(|(w, b)| (w.clone(), b.clone()))
            .ok_or_else(|| Error::InvalidArgument("batch norm: affine parameters missing".into()))?;
        // Variables from a VarMap share storage with it, so `set` updates the saved statistics.
        let running_mean = Var::from_tensor(inner.running_mean())?;
        let running_var = Var::from_tensor(inner.running_var())?;
        Ok(Self {
            inner,
            weight,
            bias,
            running_mean,
            running_var,
            cfg,
        })
    }

    /// Normalises with batch statistics (and updates the running ones) when `train`, else with the
    /// running statistics.
    ///
    /// # Shapes
    /// `x: (b, c, ..)` -> same shape
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_impl(x, train, false)
    }

    /// `relu(batch_norm(x))`, fused into one pass on the CPU in training.
    ///
    /// # Shapes
    /// `x: (b, c, ..)` -> same shape
    pub fn forward_relu_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_impl(x, train, true)
    }

    fn forward_impl(&self, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
        let fused = x.device().is_cpu() && x.dtype() == DType::F32 && x.rank() >= 2;
        if !fused && train && MomentumOverride::current().is_some() {
            let y = self.forward_recalibrate(x)?;
            return Ok(if relu { y.relu()? } else { y });
        }
        if !fused {
            let y = self.inner.forward_t(x, train)?;
            return Ok(if relu { y.relu()? } else { y });
        }
        let (op, stats) = self.op(train, relu)?;
        let y = x.contiguous()?.apply_op3(&self.weight, &self.bias, op)?;
        self.finish(&stats, train)?;
        Ok(y)
    }

    /// `bn(conv(x))` [+ ReLU]: on the CPU (f32, a conv without bias, dilation 1, one group) one
    /// fused op (`conv_bn_op.rs`) whose backward skips one full-size gradient accumulation;
    /// otherwise the two layers in turn. Same results either way.
    pub(crate) fn forward_conv_t(
        &self,
        conv: &Conv2d,
        x: &Tensor,
        train: bool,
        relu: bool,
    ) -> Result<Tensor> {
        let geo = match conv.fused_geometry(x) {
            Some(geo) if x.dtype() == DType::F32 && self.weight.dtype() == DType::F32 => geo,
            _ => return self.forward_impl(&conv.forward(x)?, train, relu),
        };
        let (bn, stats) = self.op(train, relu)?;
        let gb = Tensor::cat(&[&self.weight, &self.bias], 0)?;
        let w = conv.inner().weight().contiguous()?;
        let y = x.contiguous()?.apply_op3(&w, &gb, ConvBnOp::new(geo, bn))?;
        self.finish(&stats, train)?;
        Ok(y)
    }

    /// The fused op for this layer: batch statistics when `train`, else the running ones.
    fn op(&self, train: bool, relu: bool) -> Result<(BatchNormOp, Arc<Mutex<Option<Stats>>>)> {
        let running = if train {
            None
        } else {
            let f64s = |t: &Tensor| -> Result<Vec<f64>> {
                Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
            };
            Some((
                f64s(self.running_mean.as_tensor())?,
                f64s(self.running_var.as_tensor())?,
            ))
        };
        let stats = Arc::new(Mutex::new(None));
        let op = BatchNormOp {
            eps: self.cfg.eps,
            relu,
            running,
            stats: stats.clone(),
        };
        Ok((op, stats))
    }

    /// After a training forward of the fused op: the running-statistics update.
    fn finish(&self, stats: &Mutex<Option<Stats>>, train: bool) -> Result<()> {
        if train {
            let st = stats
                .lock()
                .map_err(|_| Error::InvalidArgument("batch norm stats poisoned".into()))?
                .clone()
                .ok_or_else(|| Error::InvalidArgument("batch norm: forward produced no statistics".into()))?;
            self.update_running(&st)?;
        }
        Ok(())
    }

    /// Training-mode forward with tensor ops (devices without the fused op), updating the running
    /// statistics through [`Self::update_running`] so a [`MomentumOverride`] applies.
    fn forward_recalibrate(&self, x: &Tensor) -> Result<Tensor> {
        let c = x.dim(1)?;
        let xf = x.to_dtype(DType::F32)?;
        let per_channel = xf.transpose(0, 1)?.contiguous()?.reshape((c, ()))?; // (c, n)
        let count = per_channel.dim(1)?;
        let mean = per_channel.mean(1)?;
        let var = per_channel.broadcast_sub(&mean.unsqueeze(1)?)?.sqr()?.mean(1)?;
        let f64s = |t: &Tensor| -> Result<Vec<f64>> { Ok(t.to_dtype(DType::F64)?.to_vec1::<f64>()?) };
        let (mean_v, var_v) = (f64s(&mean)?, f64s(&var)?);
        let invstd = var_v.iter().map(|v| 1.0 / (v + self.cfg.eps).sqrt()).collect();
        self.update_running(&Stats::new(mean_v, var_v, invstd, count))?;
        let mut shape = vec![1usize; x.rank()];
        shape[1] = c;
        let scale = (self.weight.to_dtype(DType::F32)? / (var + self.cfg.eps)?.sqrt()?)?;
        let shift = (self.bias.to_dtype(DType::F32)? - (&mean * &scale)?)?;
        let y = xf
            .broadcast_mul(&scale.reshape(shape.as_slice())?)?
            .broadcast_add(&shift.reshape(shape.as_slice())?)?;
        Ok(y.to_dtype(x.dtype())?)
    }

    /// `running = (1 - momentum) * running + momentum * batch`, with the unbiased batch variance
    /// (`momentum` is the configured one unless a [`MomentumOverride`] is active on this thread).
    fn update_running(&self, st: &Stats) -> Result<()> {
        let m = MomentumOverride::current().unwrap_or(self.cfg.momentum);
        let n = st.count as f64;
        let unbias = if n > 1.0 { n / (n - 1.0) } else { 1.0 };
        let dev = self.running_mean.device();
        let mean = Tensor::from_vec(
            st.mean.iter().map(|&v| v as f32).collect::<Vec<_>>(),
            st.mean.len(),
            dev,
        )?;
        let var = Tensor::from_vec(
            st.var.iter().map(|&v| (v * unbias) as f32).collect::<Vec<_>>(),
            st.var.len(),
            dev,
        )?;
        let dtype = self.running_mean.dtype();
        let rm = ((self.running_mean.as_tensor() * (1.0 - m))? + (mean.to_dtype(dtype)? * m)?)?;
        let rv = ((self.running_var.as_tensor() * (1.0 - m))? + (var.to_dtype(dtype)? * m)?)?;
        self.running_mean.set(&rm)?;
        self.running_var.set(&rv)?;
        Ok(())
    }

    /// The running mean (a `(c,)` tensor).
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }

    /// The running variance (a `(c,)` tensor).
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }
}
