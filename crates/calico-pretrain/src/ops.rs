//! Device dispatch for the point sampler and the losses: calico-contrast's fused CPU kernels on the CPU, and
//! the same maths from plain candle ops elsewhere (the fused kernels are CPU-only).

use calico_contrast::{BevFrame, LossConfig, NceSpec, composed_nce, losses};
use candle_core::{DType, Tensor};

use crate::error::Result;

/// Bilinear samples of `map` `(b, c, x, y)` at metric points (cell-centre convention, zero outside) → `(n, c)`.
pub fn sample_bev(map: &Tensor, frame: &BevFrame, batch_index: &[u32], xy_m: &[[f32; 2]]) -> Result<Tensor> {
    if map.device().is_cpu() {
        return Ok(calico_contrast::sample_bev(map, frame, batch_index, xy_m)?);
    }
    let (b, c, nx, ny) = map.dims4()?;
    let flat = map.permute((0, 2, 3, 1))?.reshape((b * nx * ny, c))?; // (b*x*y, c)
    let n = xy_m.len();
    let mut idx = vec![vec![0u32; n]; 4];
    let mut wts = vec![vec![0f32; n]; 4];
    for (k, (&bi, &[x, y])) in batch_index.iter().zip(xy_m).enumerate() {
        let [u, v] = frame.grid_coords(x, y);
        let (u0, v0) = (u.floor(), v.floor());
        let (fu, fv) = (u - u0, v - v0);
        let corners = [
            (0.0, 0.0, (1.0 - fu) * (1.0 - fv)),
            (1.0, 0.0, fu * (1.0 - fv)),
            (0.0, 1.0, (1.0 - fu) * fv),
            (1.0, 1.0, fu * fv),
        ];
        for (j, (du, dv, w)) in corners.into_iter().enumerate() {
            let (iu, iv) = (u0 + du, v0 + dv);
            if iu >= 0.0 && iv >= 0.0 && (iu as usize) < nx && (iv as usize) < ny && (bi as usize) < b {
                idx[j][k] = ((bi as usize * nx + iu as usize) * ny + iv as usize) as u32;
                wts[j][k] = w;
            }
        }
    }
    let dev = map.device();
    let mut out = Tensor::zeros((n, c), map.dtype(), dev)?;
    for j in 0..4 {
        let rows = flat.index_select(&Tensor::from_slice(&idx[j], n, dev)?, 0)?;
        let w = Tensor::from_slice(&wts[j], (n, 1), dev)?.to_dtype(map.dtype())?;
        out = (out + rows.broadcast_mul(&w)?)?;
    }
    Ok(out)
}

fn nce(a: &Tensor, b: &Tensor, spec: NceSpec) -> Result<Tensor> {
    if a.device().is_cpu() {
        Ok(calico_contrast::fused_nce(a, b, spec)?)
    } else {
        Ok(composed_nce(a, b, &spec)?)
    }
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
    let raw = if student.device().is_cpu() {
        calico_contrast::bevdistill_dense(student, teacher, weights)?
    } else {
        calico_contrast::bevdistill_dense_composed(student, &teacher.detach(), weights)?
    };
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
