//! The per-point projection head: MLP `C → hidden → out` with BatchNorm (batch statistics in training) and
//! ReLU between, and an L2-normalised output (docs/method.md §4.1, §11 #8). The BatchNorm is calico-models'
//! `BatchNorm2d` (PyTorch's `BatchNorm1d` semantics on `[N, C]`, momentum 0.1), so that a data-parallel run
//! normalises over the points of the whole global batch like every other BatchNorm.

use calico_models::nn::{BatchNorm2d, BatchNormConfig};
use candle_core::Tensor;
use candle_nn::{Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Sizes of a projection head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProjectionHeadConfig {
    /// Input channels C (the BEV feature channels).
    pub in_dim: usize,
    /// Hidden width (256).
    pub hidden_dim: usize,
    /// Output width (128).
    pub out_dim: usize,
    /// BatchNorm epsilon.
    pub bn_eps: f64,
    /// Epsilon added to the norm before dividing.
    pub norm_eps: f64,
}

impl ProjectionHeadConfig {
    /// CALICO's head on a `c`-channel BEV: `c → 256 → 128`.
    pub fn calico(in_dim: usize) -> Self {
        ProjectionHeadConfig {
            in_dim,
            hidden_dim: 256,
            out_dim: 128,
            bn_eps: 1e-5,
            norm_eps: 1e-12,
        }
    }
}

/// `Linear → BatchNorm → ReLU → Linear → L2-normalise`, on `[N, C]` point features.
#[derive(Debug, Clone)]
pub struct ProjectionHead {
    fc1: Linear,
    bn: BatchNorm2d,
    fc2: Linear,
    norm_eps: f64,
}

impl ProjectionHead {
    /// Builds the head; variables are `fc1.*`, `bn.*` and `fc2.*` under `vb`.
    pub fn new(cfg: &ProjectionHeadConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.in_dim == 0 || cfg.hidden_dim == 0 || cfg.out_dim == 0 {
            return Err(Error::InvalidArgument(format!(
                "projection head sizes must be positive: {cfg:?}"
            )));
        }
        let fc1 = candle_nn::linear(cfg.in_dim, cfg.hidden_dim, vb.pp("fc1"))?;
        let bn_cfg = BatchNormConfig {
            eps: cfg.bn_eps,
            momentum: 0.1,
        };
        let bn = BatchNorm2d::new(cfg.hidden_dim, bn_cfg, vb.pp("bn"))?;
        let fc2 = candle_nn::linear(cfg.hidden_dim, cfg.out_dim, vb.pp("fc2"))?;
        Ok(ProjectionHead {
            fc1,
            bn,
            fc2,
            norm_eps: cfg.norm_eps,
        })
    }

    /// `[N, C] → [N, out]`, rows of unit L2 norm; `train` selects batch statistics (and updates the running
    /// ones) or the running statistics.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.fc1.forward(x)?; // [N, hidden]
        let h = self.bn.forward_relu_t(&h, train)?;
        let z = self.fc2.forward(&h)?; // [N, out]
        l2_normalize(&z, self.norm_eps)
    }
}

/// Divides every row by its L2 norm (plus `eps` inside the square root).
pub fn l2_normalize(z: &Tensor, eps: f64) -> Result<Tensor> {
    let norm = (z.sqr()?.sum_keepdim(1)? + eps)?.sqrt()?;
    Ok(z.broadcast_div(&norm)?)
}
