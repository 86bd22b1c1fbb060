//! AdamW with inspectable, saveable state, gradient clipping, and learning-rate schedules.
//!
//! candle-nn's `AdamW` keeps its moments private, so a run that stops cannot resume with the same optimizer
//! state. This one keeps the first and second moments as named tensors (`optim.m.<var>`, `optim.v.<var>`)
//! that [`crate::Checkpoint`] writes next to the weights, so `k` steps, a stop and `k` more steps give the same
//! weights as `2k` steps in one go.

use std::collections::HashMap;

use candle_core::{DType, Tensor, Var, backprop::GradStore};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Hyper-parameters of [`AdamW`] (PyTorch's defaults for the betas and eps).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    /// Peak learning rate; the schedule scales it.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// Clip the global gradient L2 norm to this value (BEVFusion: 35), if set.
    pub grad_clip_norm: Option<f64>,
}

impl AdamWConfig {
    /// The CALICO pre-training optimizer (docs/method.md §4.6: AdamW lr 1e-4, weight decay 0.01).
    pub fn calico_pretrain() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            grad_clip_norm: Some(35.0),
        }
    }
}

/// What one optimizer step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Global gradient L2 norm before clipping.
    pub grad_norm: f64,
    /// Learning rate used for this step.
    pub lr: f64,
    /// Seconds this rank spent in collectives during the step (0 in one process; set by [`crate::Phase::train`]).
    pub comm_s: f64,
}

struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    /// Factor of the step's learning rate for this variable (a PyTorch parameter group's `lr`).
    lr_scale: f64,
}

/// AdamW over the variables of a [`VarMap`], in the order of their names (deterministic).
pub struct AdamW {
    cfg: AdamWConfig,
    slots: Vec<Slot>,
    step: u64,
}

impl AdamW {
    /// Takes every variable of `varmap` (sorted by name), with zero moments.
    pub fn new(varmap: &VarMap, cfg: AdamWConfig) -> Result<Self> {
        Self::from_named(named_vars(varmap), cfg)
    }

    /// Takes the given named variables (the order given is kept), with zero moments.
    pub fn from_named(vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        if !(cfg.lr >= 0.0 && (0.0..1.0).contains(&cfg.beta1) && (0.0..1.0).contains(&cfg.beta2)) {
            return Err(Error::InvalidArgument(format!(
                "adamw hyper-parameters out of range: {cfg:?}"
            )));
        }
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                let m = var.as_tensor().zeros_like()?;
                let v = var.as_tensor().zeros_like()?;
                Ok(Slot {
                    name,
                    var,
                    m,
                    v,
                    lr_scale: 1.0,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { cfg, slots, step: 0 })
    }

    /// The variables, in the optimizer's order (by name).
    pub fn vars(&self) -> impl Iterator<Item = &Var> {
        self.slots.iter().map(|s| &s.var)
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The configuration.
    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// Scales the learning rate (and so the decoupled weight decay) of every variable whose name starts with
    /// `prefix` by `scale` from now on; the number of variables affected. Not part of the saved state: a
    /// resumed run sets it again from its config.
    pub fn set_lr_scale(&mut self, prefix: &str, scale: f64) -> Result<usize> {
        if !(scale.is_finite() && scale >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "learning-rate scale {scale} of {prefix:?} must be finite and >= 0"
            )));
        }
        let mut n = 0;
        for slot in self.slots.iter_mut().filter(|s| s.name.starts_with(prefix)) {
            slot.lr_scale = scale;
            n += 1;
        }
        Ok(n)
    }

    /// One update with learning rate `lr` from the gradients in `grads`. Variables without a gradient are left
    /// unchanged (their moments too), as in PyTorch.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<StepStats> {
        let mut sum_sq = 0.0f64;
        for slot in &self.slots {
            if let Some(g) = grads.get(slot.var.as_tensor()) {
                sum_sq += g.to_dtype(DType::F64)?.sqr()?.sum_all()?.to_scalar::<f64>()?;
            }
        }
        let grad_norm = sum_sq.sqrt();
        if !grad_norm.is_finite() {
            return Err(Error::NonFiniteLoss {
                phase: None,
                step: self.step,
                value: grad_norm,
                checkpoint: None,
            });
        }
        let clip = match self.cfg.grad_clip_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bias1 = 1.0 - b1.powi(t);
        let bias2 = 1.0 - b2.powi(t);
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            let lr = lr * slot.lr_scale;
            let decay = 1.0 - lr * self.cfg.weight_decay;
            let g = if clip < 1.0 {
                g.affine(clip, 0.0)?
            } else {
                g.clone()
            };
            slot.m = ((&slot.m * b1)? + (&g * (1.0 - b1))?)?;
            slot.v = ((&slot.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let m_hat = (&slot.m / bias1)?;
            let v_hat = (&slot.v / bias2)?;
            let update = (m_hat / (v_hat.sqrt()? + self.cfg.eps)?)?;
            let theta = ((slot.var.as_tensor() * decay)? - (update * lr)?)?;
            slot.var.set(&theta)?;
        }
        Ok(StepStats {
            grad_norm,
            lr,
            comm_s: 0.0,
        })
    }

    /// The optimizer state as named tensors (`optim.m.<var>`, `optim.v.<var>`), for a checkpoint.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        self.slots
            .iter()
            .flat_map(|s| {
                [
                    (format!("optim.m.{}", s.name), s.m.clone()),
                    (format!("optim.v.{}", s.name), s.v.clone()),
                ]
            })
            .collect()
    }

    /// Restores the moments and the step count written by [`AdamW::state_tensors`].
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        for slot in &mut self.slots {
            for (prefix, target) in [("optim.m.", &mut slot.m), ("optim.v.", &mut slot.v)] {
                let key = format!("{prefix}{}", slot.name);
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| Error::InvalidArgument(format!("missing {key}")))?;
                if t.shape() != target.shape() {
                    return Err(Error::InvalidArgument(format!(
                        "{key} has shape {:?}, the variable {:?}",
                        t.shape(),
                        target.shape()
                    )));
                }
                *target = t.to_device(target.device())?.to_dtype(target.dtype())?;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// The variables of a `VarMap` sorted by name (the VarMap itself is a hash map: unsorted).
pub fn named_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap
        .data()
        .lock()
        .map(|d| d.clone())
        .unwrap_or_else(|poisoned| poisoned.into_inner().clone());
    let mut vars: Vec<_> = data.into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// Learning-rate schedule: linear warm-up then cosine decay (BEVFusion's camera+LiDAR schedule shape).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CosineSchedule {
    /// Warm-up steps (linear from `warmup_ratio * lr` to `lr`).
    pub warmup_steps: u64,
    /// Learning-rate factor at step 0 of the warm-up (BEVFusion: 1/3).
    pub warmup_ratio: f64,
    /// Final learning-rate factor at the last step (BEVFusion: 1e-3).
    pub min_ratio: f64,
}

impl CosineSchedule {
    /// The factor (0..=1) that multiplies the peak learning rate at `step` of `total_steps`.
    pub fn factor(&self, step: u64, total_steps: u64) -> f64 {
        if step < self.warmup_steps {
            let t = step as f64 / self.warmup_steps.max(1) as f64;
            return self.warmup_ratio + (1.0 - self.warmup_ratio) * t;
        }
        let span = total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let t = ((step - self.warmup_steps) as f64 / span).min(1.0);
        self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
    }
}
