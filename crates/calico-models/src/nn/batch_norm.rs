//! 2-D batch normalisation with train/eval modes (PyTorch `nn.BatchNorm2d`).
//!
//! Where [`calico_ops::use_fused`] holds (CPU, the default `fused` mode; f32) training and evaluation
//! run as one fused custom op (`batch_norm_op.rs`), optionally with the following ReLU. Everywhere else
//! (a GPU, `CALICO_OPS=generic`, other dtypes) the generic twin runs: the same maths composed from
//! candle ops that have a kernel and a backward on every device (`mean_keepdim`, `sqr`, `sqrt`,
//! broadcast arithmetic, `relu`), the gradient flowing through the batch mean and variance, and the
//! running statistics blended on the device (no host round trip).
//!
//! Both normalise with the biased batch variance and update the running mean and the *unbiased*
//! running variance with `running = (1 - momentum) * running + momentum * batch`, exactly as PyTorch
//! does (checked in `tests/nn_blocks.rs`). The parameters carry candle-nn's names (`weight`, `bias`,
//! `running_mean`, `running_var`). The running statistics are `Var`s in the `VarMap` (so they are
//! saved with the weights) but never receive a gradient; see [`crate::nn::is_running_stat`].

use std::cell::Cell;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Tensor, Var};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::Conv2d;
use super::batch_norm_op::{BatchNormOp, Stats};
use super::conv_bn_op::ConvBnOp;
use crate::{Error, Result};

/// What follows the normalisation: nothing, or a ReLU fused into the same pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Activation {
    /// The normalised values as they are.
    #[default]
    Identity,
    /// `max(0, ·)` of the normalised values.
    Relu,
}

impl Activation {
    /// Applies the activation with candle ops (the generic paths). The ReLU is `y · [y > 0]`, not candle's
    /// `relu`, whose backward passes the gradient where `y == 0`: the fused ops (and PyTorch) give it none.
    pub(crate) fn apply(self, y: Tensor) -> Result<Tensor> {
        Ok(match self {
            Activation::Identity => y,
            Activation::Relu => {
                let on = y.gt(0.0)?.to_dtype(y.dtype())?;
                (y * on)?
            }
        })
    }
}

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

/// SyncBN's moments: the mean and biased variance of `x` over `axes` and over every rank of `group` (two
/// passes, each a [`calico_dist::sync::all_reduce`] of per-channel sums, so the gradient flows to every
/// rank's input through the shared statistics), the centred values and the global count per channel.
fn synced_moments(
    x: &Tensor,
    axes: &[usize],
    channels: usize,
    group: &calico_dist::Group,
) -> Result<(Tensor, Tensor, Tensor, usize)> {
    let mut count = [(x.elem_count() / channels.max(1)) as f64];
    group.all_reduce_f64(&mut count)?;
    let n = count[0];
    let sum = calico_dist::sync::all_reduce(&x.sum_keepdim(axes)?, group)?;
    let mean = (sum / n)?;
    let centred = x.broadcast_sub(&mean)?;
    let sq = calico_dist::sync::all_reduce(&centred.sqr()?.sum_keepdim(axes)?, group)?;
    let var = (sq / n)?;
    Ok((mean, centred, var, n as usize))
}

/// Batch normalisation over the channel axis of `(b, c, ..)` tensors.
#[derive(Debug, Clone)]
pub struct BatchNorm2d {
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
            .ok_or(Error::MissingInput {
                what: "batch norm affine parameters",
            })?;
        // Variables from a VarMap share storage with it, so `set` updates the saved statistics.
        let running_mean = Var::from_tensor(inner.running_mean())?;
        let running_var = Var::from_tensor(inner.running_var())?;
        Ok(Self {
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
        self.forward_act_t(x, train, Activation::Identity)
    }

    /// `relu(batch_norm(x))`, fused into one pass on the CPU.
    ///
    /// # Shapes
    /// `x: (b, c, ..)` -> same shape
    pub fn forward_relu_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_act_t(x, train, Activation::Relu)
    }

    /// `act(batch_norm(x))`: the fused op where [`calico_ops::use_fused`] holds (f32), else the generic
    /// twin ([`BatchNorm2d::forward_generic`]).
    ///
    /// # Shapes
    /// `x: (b, c, ..)` -> same shape
    pub fn forward_act_t(&self, x: &Tensor, train: bool, act: Activation) -> Result<Tensor> {
        let fused = calico_ops::use_fused(x) && x.dtype() == DType::F32 && x.rank() >= 2;
        if !fused || (train && calico_dist::sync::current().is_some()) {
            return self.forward_generic(x, train, act);
        }
        let (op, stats) = self.op(train, act)?;
        let y = x.contiguous()?.apply_op3(&self.weight, &self.bias, op)?;
        self.finish(&stats, train)?;
        Ok(y)
    }

    /// `act(bn(conv(x)))`: where [`calico_ops::use_fused`] holds (f32, a conv without bias, dilation
    /// 1, one group) one fused op (`conv_bn_op.rs`) whose backward skips one full-size gradient
    /// accumulation; otherwise the two layers in turn. Same results either way.
    pub(crate) fn forward_conv_t(
        &self,
        conv: &Conv2d,
        x: &Tensor,
        train: bool,
        act: Activation,
    ) -> Result<Tensor> {
        let synced = train && calico_dist::sync::current().is_some();
        let geo = match conv.fused_geometry(x) {
            Some(geo) if x.dtype() == DType::F32 && self.weight.dtype() == DType::F32 && !synced => geo,
            _ => return self.forward_act_t(&conv.forward(x)?, train, act),
        };
        let (bn, stats) = self.op(train, act)?;
        let gb = Tensor::cat(&[&self.weight, &self.bias], 0)?;
        let w = conv.inner().weight().contiguous()?;
        let y = x.contiguous()?.apply_op3(&w, &gb, ConvBnOp::new(geo, bn))?;
        self.finish(&stats, train)?;
        Ok(y)
    }

    /// The fused op for this layer: batch statistics when `train`, else the running ones.
    fn op(&self, train: bool, act: Activation) -> Result<(BatchNormOp, Arc<Mutex<Option<Stats>>>)> {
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
            relu: act == Activation::Relu,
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
                .map_err(|_| Error::Poisoned {
                    what: "batch norm statistics",
                })?
                .clone()
                .ok_or_else(|| Error::InvalidArgument("batch norm: forward produced no statistics".into()))?;
            self.update_running(&st)?;
        }
        Ok(())
    }

    /// The generic twin of the fused op, from candle ops with a kernel and a backward on every device:
    /// batch statistics over every axis but the channel axis (the gradient flows through them), the
    /// running statistics blended on the device (a [`MomentumOverride`] applies), or in evaluation the
    /// running statistics; then `act`. Half-precision inputs are normalised in f32.
    ///
    /// # Shapes
    /// `x: (b, c, ..)` -> same shape
    pub fn forward_generic(&self, x: &Tensor, train: bool, act: Activation) -> Result<Tensor> {
        let rank = x.rank();
        let c = self.weight.dim(0)?;
        if rank < 2 || x.dim(1)? != c {
            return Err(Error::ShapeMismatch {
                what: "batch norm input",
                expected: format!("(b, {c}, ..)"),
                got: format!("{:?}", x.dims()),
            });
        }
        let dtype = match x.dtype() {
            DType::F16 | DType::BF16 => DType::F32,
            d => d,
        };
        let xf = x.to_dtype(dtype)?;
        let mut shape = vec![1usize; rank];
        shape[1] = c;
        let gamma = self.weight.to_dtype(dtype)?.reshape(shape.as_slice())?;
        let beta = self.bias.to_dtype(dtype)?.reshape(shape.as_slice())?;
        let y = if train {
            let axes: Vec<usize> = (0..rank).filter(|&d| d != 1).collect();
            let (mean, centred, var, count) = match calico_dist::sync::current() {
                None => {
                    let count = x.elem_count() / c.max(1);
                    let mean = xf.mean_keepdim(axes.as_slice())?;
                    let centred = xf.broadcast_sub(&mean)?;
                    let var = centred.sqr()?.mean_keepdim(axes.as_slice())?; // biased
                    (mean, centred, var, count)
                }
                Some(group) => synced_moments(&xf, axes.as_slice(), c, &group)?,
            };
            if count < 2 {
                return Err(Error::InvalidArgument(format!(
                    "batch norm: {count} value per channel in training, need at least 2"
                )));
            }
            let unbias = count as f64 / (count as f64 - 1.0);
            self.blend_running(
                &mean.detach().flatten_all()?,
                &(var.detach().flatten_all()? * unbias)?,
            )?;
            let inv_std = (var + self.cfg.eps)?.sqrt()?.recip()?;
            centred
                .broadcast_mul(&inv_std.broadcast_mul(&gamma)?)?
                .broadcast_add(&beta)?
        } else {
            let rm = self
                .running_mean
                .as_tensor()
                .to_dtype(dtype)?
                .reshape(shape.as_slice())?;
            let rv = self
                .running_var
                .as_tensor()
                .to_dtype(dtype)?
                .reshape(shape.as_slice())?;
            let scale = (rv + self.cfg.eps)?.sqrt()?.recip()?.broadcast_mul(&gamma)?;
            xf.broadcast_sub(&rm)?
                .broadcast_mul(&scale)?
                .broadcast_add(&beta)?
        };
        act.apply(y.to_dtype(x.dtype())?)
    }

    /// `running = (1 - momentum) * running + momentum * batch` from the fused op's statistics, with
    /// the unbiased batch variance.
    fn update_running(&self, st: &Stats) -> Result<()> {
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
        self.blend_running(&mean, &var)
    }

    /// Blends the batch `mean` and unbiased `var` (`(c,)` tensors on the layer's device) into the running
    /// statistics (`momentum` is the configured one unless a [`MomentumOverride`] is active on this
    /// thread).
    fn blend_running(&self, mean: &Tensor, var: &Tensor) -> Result<()> {
        let m = MomentumOverride::current().unwrap_or(self.cfg.momentum);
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
