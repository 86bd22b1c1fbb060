//! BEVDistill's dense feature distillation (docs/method.md §9.3): an MSE between student and teacher BEV
//! maps, weighted per cell by a foreground map of CenterPoint Gaussians drawn at ground-truth box centres.
//!
//! `L = Σ_{b,x,y} w_bxy Σ_c (s_bcxy − t_bcxy)² / Σ_{b,x,y} w_bxy` (0 when no cell has weight). Where
//! [`calico_ops::use_fused`] holds the loss is a fused custom op (one parallel pass per direction); everywhere
//! else its generic twin [`bevdistill_dense_composed`] (broadcast arithmetic and a sum). The teacher is
//! detached.

use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::bev_sample::BevFrame;
use crate::error::{Error, Result};

/// A ground-truth box in BEV: centre, length (along yaw), width, yaw. Yaw does not change the isotropic
/// CenterPoint Gaussian but is kept so callers can pass boxes unchanged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevBox {
    /// Centre `(x, y)`, metres.
    pub center_xy_m: [f32; 2],
    /// Length, metres.
    pub length_m: f32,
    /// Width, metres.
    pub width_m: f32,
    /// Heading about +z, radians.
    pub yaw_rad: f32,
}

impl From<&calico_geometry::Box3d> for BevBox {
    /// The BEV footprint of a nuScenes box (`size_wlh_m = [w, l, h]`).
    fn from(b: &calico_geometry::Box3d) -> Self {
        BevBox {
            center_xy_m: [b.center.x, b.center.y],
            length_m: b.size_wlh_m[1],
            width_m: b.size_wlh_m[0],
            yaw_rad: b.yaw_rad,
        }
    }
}

/// CenterPoint's `gaussian_radius((height, width), min_overlap)`, reproduced term by term (including its use
/// of `(b + sqrt(b² − 4ac)) / 2` for all three cases), in the units of the inputs (cells).
pub fn gaussian_radius(height: f64, width: f64, min_overlap: f64) -> f64 {
    let (a1, b1, c1) = (
        1.0,
        height + width,
        width * height * (1.0 - min_overlap) / (1.0 + min_overlap),
    );
    let r1 = (b1 + (b1 * b1 - 4.0 * a1 * c1).sqrt()) / 2.0;
    let (a2, b2, c2) = (4.0, 2.0 * (height + width), (1.0 - min_overlap) * width * height);
    let r2 = (b2 + (b2 * b2 - 4.0 * a2 * c2).sqrt()) / 2.0;
    let (a3, b3, c3) = (
        4.0 * min_overlap,
        -2.0 * min_overlap * (height + width),
        (min_overlap - 1.0) * width * height,
    );
    let r3 = (b3 + (b3 * b3 - 4.0 * a3 * c3).sqrt()) / 2.0;
    r1.min(r2).min(r3)
}

/// Foreground weights `[X, Y]` (flat `ix * ny + iy`) of one scene: the max over boxes of CenterPoint
/// Gaussians (`draw_heatmap_gaussian`, σ = (2r + 1)/6, values below `eps · max` zeroed), centred at the
/// truncated cell of each box centre, radius `max(min_radius, ⌊gaussian_radius(l/Δ, w/Δ)⌋)`.
pub fn foreground_weights(
    boxes: &[BevBox],
    frame: &BevFrame,
    nx: usize,
    ny: usize,
    min_overlap: f32,
    min_radius_cells: usize,
) -> Vec<f32> {
    let mut heat = vec![0f32; nx * ny];
    for b in boxes {
        let (l, w) = (b.length_m / frame.cell_m, b.width_m / frame.cell_m);
        if !(l > 0.0 && w > 0.0) {
            continue;
        }
        let r = (gaussian_radius(l as f64, w as f64, min_overlap as f64) as usize).max(min_radius_cells);
        let cx = (b.center_xy_m[0] - frame.x_min_m) / frame.cell_m;
        let cy = (b.center_xy_m[1] - frame.y_min_m) / frame.cell_m;
        if !(cx >= 0.0 && cy >= 0.0 && (cx as usize) < nx && (cy as usize) < ny) {
            continue;
        }
        draw_gaussian(&mut heat, nx, ny, cx as usize, cy as usize, r);
    }
    heat
}

fn draw_gaussian(heat: &mut [f32], nx: usize, ny: usize, cx: usize, cy: usize, r: usize) {
    let sigma = (2 * r + 1) as f64 / 6.0;
    let ri = r as i64;
    for dx in -ri..=ri {
        for dy in -ri..=ri {
            let (ix, iy) = (cx as i64 + dx, cy as i64 + dy);
            if ix < 0 || iy < 0 || ix >= nx as i64 || iy >= ny as i64 {
                continue;
            }
            let g = (-((dx * dx + dy * dy) as f64) / (2.0 * sigma * sigma)).exp();
            let g = if g < f64::EPSILON { 0.0 } else { g as f32 };
            let cell = &mut heat[ix as usize * ny + iy as usize];
            *cell = cell.max(g);
        }
    }
}

struct DenseOp {
    weights: Vec<f64>,
    dims: [usize; 4],
    grad_student: bool,
}

impl DenseOp {
    fn norm(&self) -> f64 {
        let s: f64 = self.weights.iter().sum();
        if s > 0.0 { 1.0 / s } else { 0.0 }
    }

    fn fwd<T: WithDType>(&self, s: &[T], t: &[T]) -> f64 {
        let [_, c, nx, ny] = self.dims;
        let plane = nx * ny;
        let total: f64 = s
            .par_chunks(plane)
            .zip(t.par_chunks(plane))
            .enumerate()
            .map(|(bc, (sp, tp))| {
                let w = &self.weights[(bc / c) * plane..(bc / c + 1) * plane];
                sp.iter()
                    .zip(tp)
                    .zip(w)
                    .map(|((a, b), w)| w * (a.to_f64() - b.to_f64()).powi(2))
                    .sum::<f64>()
            })
            .sum();
        total * self.norm()
    }

    fn bwd<T: WithDType>(&self, s: &[T], t: &[T], scale: f64) -> Vec<T> {
        let [_, c, nx, ny] = self.dims;
        let plane = nx * ny;
        let k = 2.0 * scale * self.norm();
        let mut g = vec![T::zero(); s.len()];
        g.par_chunks_mut(plane)
            .zip(s.par_chunks(plane).zip(t.par_chunks(plane)))
            .enumerate()
            .for_each(|(bc, (gp, (sp, tp)))| {
                let w = &self.weights[(bc / c) * plane..(bc / c + 1) * plane];
                for j in 0..plane {
                    gp[j] = T::from_f64(k * w[j] * (sp[j].to_f64() - tp[j].to_f64()));
                }
            });
        g
    }
}

fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [T]> {
    let d = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&d[a..b]),
        None => candle_core::bail!("bevdistill-dense: maps must be contiguous"),
    }
}

impl CustomOp2 for DenseOp {
    fn name(&self) -> &'static str {
        "bevdistill-dense"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let out = match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                CpuStorage::F32(vec![self.fwd(slice::<f32>(s1, l1)?, slice::<f32>(s2, l2)?) as f32])
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                CpuStorage::F64(vec![self.fwd(slice::<f64>(s1, l1)?, slice::<f64>(s2, l2)?)])
            }
            _ => candle_core::bail!("bevdistill-dense: maps must both be f32 or both f64"),
        };
        Ok((out, Shape::from(())))
    }

    fn bwd(
        &self,
        s: &Tensor,
        t: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        if !self.grad_student {
            return Ok((None, None));
        }
        let scale = grad
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?
            .first()
            .copied()
            .unwrap_or(0.0);
        let (sf, tf) = (s.flatten_all()?, t.flatten_all()?);
        let g = match s.dtype() {
            DType::F32 => Tensor::from_vec(
                self.bwd(&sf.to_vec1::<f32>()?, &tf.to_vec1::<f32>()?, scale),
                s.shape(),
                &Device::Cpu,
            )?,
            DType::F64 => Tensor::from_vec(
                self.bwd(&sf.to_vec1::<f64>()?, &tf.to_vec1::<f64>()?, scale),
                s.shape(),
                &Device::Cpu,
            )?,
            dt => candle_core::bail!("bevdistill-dense: unsupported dtype {dt:?}"),
        };
        Ok((Some(g), None))
    }
}

/// BEVDistill dense loss between `student` and `teacher` maps (`[B, C, X, Y]`, any device) with per-cell
/// foreground `weights` (`B · X · Y`, from [`foreground_weights`] per scene); the teacher is detached.
pub fn bevdistill_dense(student: &Tensor, teacher: &Tensor, weights: &[f32]) -> Result<Tensor> {
    let (b, c, nx, ny) = student.dims4()?;
    if teacher.dims() != student.dims() {
        return Err(Error::ShapeMismatch {
            what: "bevdistill teacher map",
            expected: format!("{:?}", student.dims()),
            got: format!("{:?}", teacher.dims()),
        });
    }
    if weights.len() != b * nx * ny {
        return Err(Error::ShapeMismatch {
            what: "bevdistill weights",
            expected: (b * nx * ny).to_string(),
            got: weights.len().to_string(),
        });
    }
    if !(calico_ops::use_fused(student) && matches!(student.dtype(), DType::F32 | DType::F64)) {
        return bevdistill_dense_composed(student, teacher, weights);
    }
    let op = DenseOp {
        weights: weights.iter().map(|&w| w as f64).collect(),
        dims: [b, c, nx, ny],
        grad_student: student.track_op(),
    };
    Ok(student
        .contiguous()?
        .apply_op2(&teacher.detach().contiguous()?, op)?)
}

/// The generic twin: the same loss from composed candle ops (any device; the teacher is detached).
pub fn bevdistill_dense_composed(student: &Tensor, teacher: &Tensor, weights: &[f32]) -> Result<Tensor> {
    let (b, _, nx, ny) = student.dims4()?;
    if weights.len() != b * nx * ny {
        return Err(Error::ShapeMismatch {
            what: "bevdistill weights",
            expected: (b * nx * ny).to_string(),
            got: weights.len().to_string(),
        });
    }
    let w =
        Tensor::from_vec(weights.to_vec(), (b, 1, nx, ny), student.device())?.to_dtype(student.dtype())?;
    let total: f64 = weights.iter().map(|&v| v as f64).sum();
    let d = (student - teacher.detach())?.sqr()?;
    let num = d.broadcast_mul(&w)?.sum_all()?;
    Ok((num * if total > 0.0 { 1.0 / total } else { 0.0 })?)
}
