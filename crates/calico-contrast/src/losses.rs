//! The point-contrastive losses of CALICO (PLRC, RAPC, PRC, RAD) and of the point-level baselines
//! (PointContrast, PLRC-grid, SimIPU), each as an [`NceSpec`] run by [`masked_nce`] (the fused op on the CPU, its generic twin elsewhere).
//!
//! Inputs are the projected, L2-normalised features of the *same* sampled points in two views, `[P, D]`
//! each, and the region id of every point (`−1` = semantic-less). All losses are per scene (negatives come
//! from the same scene, docs/method.md §11 #11); average over the scenes of a batch with
//! [`mean_over_scenes`].

use std::collections::HashMap;

use candle_core::Tensor;

use crate::config::LossConfig;
use crate::error::{Error, Result};
use crate::fused::{NceSpec, NceTerm, masked_nce};
use crate::kernel::PairRule;

/// Anchor weights of a symmetric PLRC term: `weight / (2 N)` on the `N` semantic-rich points, 0 elsewhere.
fn plrc_weights(regions: &[i32], weight: f64) -> Vec<f64> {
    let n = regions.iter().filter(|&&r| r >= 0).count();
    let w = if n == 0 { 0.0 } else { weight * 0.5 / n as f64 };
    regions.iter().map(|&r| if r >= 0 { w } else { 0.0 }).collect()
}

fn uniform(p: usize, weight: f64) -> Vec<f64> {
    vec![if p == 0 { 0.0 } else { weight / p as f64 }; p]
}

/// PLRC (docs/method.md §4.3), symmetric: anchors are the semantic-rich points, positives the points of the
/// same region, candidates all sampled points (semantic-less ones are the extra negatives).
///
/// `L = ½ [ −(1/N) Σ_{i rich} (1/|Pos(i)|) Σ_{j ∈ Pos(i)} log softmax_S(z¹ᵢ·z²/τ)_j ] + ½ [view 2 as anchors]`.
/// With no semantic-rich point the loss is 0 (no anchors).
pub fn plrc_spec(regions: &[i32], cfg: &LossConfig) -> NceSpec {
    NceSpec {
        regions: regions.to_vec(),
        terms: vec![plrc_term(regions, cfg.plrc_tau, 1.0)],
    }
}

fn plrc_term(regions: &[i32], tau: f64, weight: f64) -> NceTerm {
    NceTerm {
        rule: PairRule::SameRegion,
        tau,
        anchor_weight: plrc_weights(regions, weight),
        symmetric: true,
    }
}

fn rapc_term(regions: &[i32], tau: f64, weight: f64) -> NceTerm {
    let w = uniform(regions.len(), 0.5 * weight);
    NceTerm {
        rule: PairRule::RegionAware,
        tau,
        anchor_weight: w,
        symmetric: true,
    }
}

/// RAPC (docs/method.md §4.4), symmetric: every point is an anchor with the same point in the other view as
/// positive; other points of the anchor's region are removed from the negatives.
pub fn rapc_spec(regions: &[i32], cfg: &LossConfig) -> NceSpec {
    NceSpec {
        regions: regions.to_vec(),
        terms: vec![rapc_term(regions, cfg.rapc_tau, 1.0)],
    }
}

/// PRC (docs/method.md §4.5): `α · PLRC + (1 − α) · RAPC` over one similarity matrix.
pub fn prc_spec(regions: &[i32], cfg: &LossConfig) -> NceSpec {
    let a = cfg.prc_alpha;
    NceSpec {
        regions: regions.to_vec(),
        terms: vec![
            plrc_term(regions, cfg.plrc_tau, a),
            rapc_term(regions, cfg.rapc_tau, 1.0 - a),
        ],
    }
}

/// RAD anchor weights (docs/method.md §5.2): `1 / (|R| · N_S)` per point of region `S`, all semantic-less
/// points forming one background region; every region present then weighs the same.
pub fn rad_weights(regions: &[i32]) -> Vec<f64> {
    let mut counts: HashMap<i32, usize> = HashMap::new();
    for &r in regions {
        *counts.entry(r.max(-1)).or_default() += 1;
    }
    let nreg = counts.len() as f64;
    regions
        .iter()
        .map(|r| 1.0 / (nreg * counts.get(&(*r).max(-1)).copied().unwrap_or(1) as f64))
        .collect()
}

/// RAD (docs/method.md §5.2): per-point InfoNCE from student `s_i` to teacher `t_k` (positive `t_i`),
/// region-normalised.
pub fn rad_spec(regions: &[i32], cfg: &LossConfig) -> NceSpec {
    let term = NceTerm {
        rule: PairRule::Instance,
        tau: cfg.rad_tau,
        anchor_weight: rad_weights(regions),
        symmetric: false,
    };
    NceSpec {
        regions: regions.to_vec(),
        terms: vec![term],
    }
}

/// PointContrast's PointInfoNCE (docs/method.md §9.1): one direction, diagonal positives, τ = 0.4.
pub fn point_contrast_spec(p: usize, cfg: &LossConfig) -> NceSpec {
    let term = NceTerm {
        rule: PairRule::Instance,
        tau: cfg.point_contrast_tau,
        anchor_weight: uniform(p, 1.0),
        symmetric: false,
    };
    NceSpec {
        regions: vec![-1; p],
        terms: vec![term],
    }
}

/// PLRC with a random BEV grid partition as regions (docs/method.md §9.2), scaled by `loss_scale`;
/// `grid_regions` from [`crate::sampler::random_grid_regions`].
pub fn plrc_grid_spec(grid_regions: &[i32], cfg: &LossConfig) -> NceSpec {
    let g = &cfg.plrc_grid;
    NceSpec {
        regions: grid_regions.to_vec(),
        terms: vec![plrc_term(grid_regions, g.tau, g.loss_scale)],
    }
}

/// Symmetric InfoNCE with diagonal positives, weighted (one SimIPU term).
pub fn symmetric_instance_spec(p: usize, tau: f64, weight: f64) -> NceSpec {
    let term = NceTerm {
        rule: PairRule::Instance,
        tau,
        anchor_weight: uniform(p, 0.5 * weight),
        symmetric: true,
    };
    NceSpec {
        regions: vec![-1; p],
        terms: vec![term],
    }
}

/// PLRC between the projected point features of view 1 (`z1`) and view 2 (`z2`).
pub fn plrc(z1: &Tensor, z2: &Tensor, regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    masked_nce(z1, z2, plrc_spec(regions, cfg))
}

/// RAPC between `z1` and `z2`.
pub fn rapc(z1: &Tensor, z2: &Tensor, regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    masked_nce(z1, z2, rapc_spec(regions, cfg))
}

/// PRC = α·PLRC + (1 − α)·RAPC between `z1` and `z2`.
pub fn prc(z1: &Tensor, z2: &Tensor, regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    masked_nce(z1, z2, prc_spec(regions, cfg))
}

/// RAD between the student (camera) features and the teacher (LiDAR) features; the teacher is detached.
pub fn rad(student: &Tensor, teacher: &Tensor, regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    masked_nce(student, &teacher.detach(), rad_spec(regions, cfg))
}

/// PointContrast PointInfoNCE from `z1` (anchors) to `z2`.
pub fn point_contrast(z1: &Tensor, z2: &Tensor, cfg: &LossConfig) -> Result<Tensor> {
    masked_nce(z1, z2, point_contrast_spec(z1.dims2()?.0, cfg))
}

/// PLRC-grid baseline between `z1` and `z2` with grid-cell regions.
pub fn plrc_grid(z1: &Tensor, z2: &Tensor, grid_regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    masked_nce(z1, z2, plrc_grid_spec(grid_regions, cfg))
}

/// SimIPU-style loss: `w_intra · NCE(z1, z2) + w_inter · NCE(z1, z_cam)`, both symmetric, in-batch negatives.
///
/// `z_cam` holds the camera (image) features of the same points; SimIPU's MoCo queue is not reproduced.
pub fn simipu(z1: &Tensor, z2: &Tensor, z_cam: &Tensor, cfg: &LossConfig) -> Result<Tensor> {
    let p = z1.dims2()?.0;
    let s = &cfg.simipu;
    let intra = masked_nce(z1, z2, symmetric_instance_spec(p, s.tau, s.intra_weight))?;
    let inter = masked_nce(z1, z_cam, symmetric_instance_spec(p, s.tau, s.inter_weight))?;
    Ok((intra + inter)?)
}

/// The mean of per-scene scalar losses.
pub fn mean_over_scenes(losses: &[Tensor]) -> Result<Tensor> {
    let first = losses
        .first()
        .ok_or_else(|| Error::InvalidArgument("no scene losses to average".into()))?;
    let mut total = first.clone();
    for l in &losses[1..] {
        total = (total + l)?;
    }
    Ok((total / losses.len() as f64)?)
}
