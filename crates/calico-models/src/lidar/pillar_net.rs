//! PillarFeatureNet and the pillar → BEV scatter (PointPillars, CVPR 2019; BEVFusion
//! `backbones/pillar_encoder.py`: `PillarFeatureNet`, `PFNLayer`, `PointPillarsScatter`).

use candle_core::{D, Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::pillarize::{DECORATED_DIMS, PillarBatch};
use super::segment_max::segment_max;
use crate::nn::{BatchNorm2d, BatchNormConfig};
use crate::{Error, Result};

/// PillarFeatureNet configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PillarFeatureNetConfig {
    /// Output channels of each PFN layer; the last one is the pseudo-image width.
    pub feat_channels: Vec<usize>,
}

impl PillarFeatureNetConfig {
    /// BEVFusion PointPillars: 5 input channels (+5 decoration) → [64, 64].
    pub fn nuscenes() -> Self {
        Self {
            feat_channels: vec![64, 64],
        }
    }

    /// Small preset: one layer of 32 channels.
    pub fn tiny() -> Self {
        Self {
            feat_channels: vec![32],
        }
    }

    /// Channels of the pseudo-image.
    pub fn out_channels(&self) -> usize {
        self.feat_channels.last().copied().unwrap_or(0)
    }
}

/// One PFN layer: linear (no bias) → BN1d → ReLU → max over the points of a pillar (segment max
/// over the real points; no padded slots).
///
/// A non-last layer has `out/2` units and returns `concat(per-point, pillar max)`.
#[derive(Debug, Clone)]
struct PfnLayer {
    linear: Linear,
    norm: BatchNorm2d,
    last: bool,
}

impl PfnLayer {
    fn new(c_in: usize, c_out: usize, last: bool, vb: VarBuilder) -> Result<Self> {
        let units = if last { c_out } else { c_out / 2 };
        let linear = candle_nn::linear_no_bias(c_in, units, vb.pp("linear"))?;
        let norm = BatchNorm2d::new(units, BatchNormConfig::bev(), vb.pp("norm"))?;
        Ok(Self { linear, norm, last })
    }

    /// # Shapes
    /// - `x`: `(n_points, c_in)`; output `(p, units)` if last, else `(n_points, c_out)`
    fn forward_t(&self, x: &Tensor, pillars: &PillarBatch, train: bool) -> Result<Tensor> {
        let h = self.linear.forward(x)?; // (n, units)
        let h = self.norm.forward_relu_t(&h, train)?; // BN + ReLU, (n, units)
        let h_max = segment_max(&h, &pillars.offsets)?; // (p, units)
        if self.last {
            Ok(h_max)
        } else {
            let back = h_max.index_select(&pillars.point_pillar, 0)?; // (n, units)
            Ok(Tensor::cat(&[&h, &back], D::Minus1)?)
        }
    }
}

/// PointPillars' PillarFeatureNet (`encoders.lidar.backbone.pts_voxel_encoder` in BEVFusion).
#[derive(Debug, Clone)]
pub struct PillarFeatureNet {
    layers: Vec<PfnLayer>,
}

impl PillarFeatureNet {
    /// Builds the PFN layers under `vb` (`pfn_layers.{i}.linear`, `pfn_layers.{i}.norm`).
    pub fn new(cfg: &PillarFeatureNetConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.feat_channels.is_empty() || cfg.feat_channels.iter().any(|&c| c < 2) {
            return Err(Error::InvalidArgument(format!(
                "pillar feature net: feat_channels {:?} must be non-empty and ≥ 2",
                cfg.feat_channels
            )));
        }
        let vb = vb.pp("pfn_layers");
        let n = cfg.feat_channels.len();
        let mut layers = Vec::with_capacity(n);
        let mut c_in = DECORATED_DIMS;
        for (i, &c_out) in cfg.feat_channels.iter().enumerate() {
            layers.push(PfnLayer::new(c_in, c_out, i + 1 == n, vb.pp(i))?);
            c_in = c_out;
        }
        Ok(Self { layers })
    }

    /// Encodes the decorated points of every pillar into one feature vector per pillar.
    ///
    /// # Shapes
    /// - `pillars.features`: `(n_points, 10)`
    /// - output: `(p, c)`
    pub fn forward_t(&self, pillars: &PillarBatch, train: bool) -> Result<Tensor> {
        let mut h = pillars.features.clone();
        for layer in &self.layers {
            h = layer.forward_t(&h, pillars, train)?;
        }
        Ok(h)
    }
}

/// Scatters per-pillar features into a dense BEV pseudo-image, differentiably.
///
/// Each sample's `(p_b, c)` features are transposed (small) and `index_add`-ed along dim 1 into a
/// `(c, nx·ny)` zero grid, so the big grid is never transposed; `index_add`'s backward is an
/// `index_select` of the grid gradient (docs/candle-notes.md §1.7). An empty sample yields zeros.
///
/// # Shapes
/// - `pillar_feats`: `(p_total, c)`
/// - output: `(b, c, nx, ny)`, layout `[B, C, X, Y]` with flat cell `ix·ny + iy`
pub fn scatter_to_bev(pillar_feats: &Tensor, batch: &PillarBatch) -> Result<Tensor> {
    let c = pillar_feats.dim(1)?;
    let (nx, ny) = batch.grid;
    let mut grids = Vec::with_capacity(batch.samples.len());
    for (first, n, flat) in &batch.samples {
        let zeros = Tensor::zeros((c, nx * ny), pillar_feats.dtype(), pillar_feats.device())?;
        let grid = if *n == 0 {
            zeros
        } else {
            let src = pillar_feats.narrow(0, *first, *n)?.t()?.contiguous()?; // (c, p_b)
            zeros.index_add(flat, &src, 1)? // (c, nx·ny)
        };
        grids.push(grid.reshape((c, nx, ny))?);
    }
    Ok(Tensor::stack(&grids, 0)?)
}
