//! The point sampler and the losses of the pre-training stages, as calico-contrast computes them: each one
//! runs its fused CPU kernel or its generic twin (any device, `CALICO_OPS=generic`) as `calico_ops` decides.

use calico_contrast::{BevFrame, LossConfig, NceSpec, losses, masked_nce};
use candle_core::{DType, Tensor};

use crate::error::Result;

/// Bilinear samples of `map` `(b, c, x, y)` at metric points (cell-centre convention, zero outside) → `(n, c)`.
pub fn sample_bev(map: &Tensor, frame: &BevFrame, batch_index: &[u32], xy_m: &[[f32; 2]]) -> Result<Tensor> {
    Ok(calico_contrast::sample_bev(map, frame, batch_index, xy_m)?)
}

fn nce(a: &Tensor, b: &Tensor, spec: NceSpec) -> Result<Tensor> {
    Ok(masked_nce(a, b, spec)?)
}

/// `L_PRC` of one scene.
pub fn prc(z1: &Tensor, z2: &Tensor, regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    nce(z1, z2, losses::prc_spec(regions, cfg))
}

/// PLRC alone (docs/method.md §4.3) of one scene.
pub fn plrc(z1: &Tensor, z2: &Tensor, regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    nce(z1, z2, losses::plrc_spec(regions, cfg))
}

/// RAPC alone (docs/method.md §4.4) of one scene.
pub fn rapc(z1: &Tensor, z2: &Tensor, regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    nce(z1, z2, losses::rapc_spec(regions, cfg))
}

/// PointContrast PointInfoNCE of one scene.
pub fn point_contrast(z1: &Tensor, z2: &Tensor, cfg: &LossConfig) -> Result<Tensor> {
    nce(z1, z2, losses::point_contrast_spec(z1.dims2()?.0, cfg))
}

/// PLRC on grid regions of one scene.
pub fn plrc_grid(z1: &Tensor, z2: &Tensor, grid_regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    nce(z1, z2, losses::plrc_grid_spec(grid_regions, cfg))
}

/// `L_RAD` of one scene (teacher detached).
pub fn rad(student: &Tensor, teacher: &Tensor, regions: &[i32], cfg: &LossConfig) -> Result<Tensor> {
    nce(student, &teacher.detach(), losses::rad_spec(regions, cfg))
}

/// SimIPU-style loss of one scene: intra-modal (LiDAR views) plus inter-modal (LiDAR view 1 vs camera).
pub fn simipu(z1: &Tensor, z2: &Tensor, z_cam: &Tensor, cfg: &LossConfig) -> Result<Tensor> {
    let p = z1.dims2()?.0;
    let s = &cfg.simipu;
    let intra = nce(z1, z2, losses::symmetric_instance_spec(p, s.tau, s.intra_weight))?;
    let inter = nce(
        z1,
        z_cam,
        losses::symmetric_instance_spec(p, s.tau, s.inter_weight),
    )?;
    Ok((intra + inter)?)
}

/// BEVDistill's dense loss (teacher detached), times its configured weight.
pub fn bevdistill(student: &Tensor, teacher: &Tensor, weights: &[f32], cfg: &LossConfig) -> Result<Tensor> {
    let raw = calico_contrast::bevdistill_dense(student, teacher, weights)?;
    Ok((raw * cfg.bevdistill.loss_weight)?)
}

/// The mean of per-scene scalar losses.
pub fn mean(losses: &[Tensor]) -> Result<Tensor> {
    Ok(calico_contrast::losses::mean_over_scenes(losses)?)
}

/// A scalar tensor's value as f64.
pub fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}
