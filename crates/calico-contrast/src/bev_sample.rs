//! Differentiable bilinear sampling of BEV feature maps `[B, C, X, Y]` at metric point locations.
//!
//! Convention (docs/method.md §4.1, cell centres): a point at `(x, y)` metres has continuous grid coordinates
//! `u = (x − x_min)/Δ − 0.5`, `v = (y − y_min)/Δ − 0.5`, so the centre of cell `(ix, iy)` is `(u, v) = (ix, iy)`.
//! The feature is the bilinear blend of the four surrounding cells; corners outside the map contribute zero
//! (as `grid_sample` with zero padding). Where [`calico_ops::use_fused`] holds (the CPU in the default `fused`
//! mode, f32 or f64) the sampler is a custom op: the forward gathers, the backward scatters `w · ∂L/∂out` into
//! a gradient map, parallel over channel planes (no write conflicts). Everywhere else its generic twin runs:
//! the map made channel-last once, then four `index_select`s of the corner rows (indices and weights computed
//! on the host from the points) blended by the weights; `index_select`'s backward is an `index_add`.

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// The metric placement of a BEV map: the `(x_min, y_min)` corner and the cell size Δ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevFrame {
    /// `x` of the lower edge of cell column 0, metres.
    pub x_min_m: f32,
    /// `y` of the lower edge of cell row 0, metres.
    pub y_min_m: f32,
    /// Cell edge Δ = voxel size × BEV stride, metres.
    pub cell_m: f32,
}

impl BevFrame {
    /// A frame; fails unless the values are finite and `cell_m > 0`.
    pub fn new(x_min_m: f32, y_min_m: f32, cell_m: f32) -> Result<Self> {
        if !(x_min_m.is_finite() && y_min_m.is_finite() && cell_m.is_finite() && cell_m > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "bev frame ({x_min_m}, {y_min_m}, {cell_m}) is not valid"
            )));
        }
        Ok(BevFrame {
            x_min_m,
            y_min_m,
            cell_m,
        })
    }

    /// The frame of a [`calico_geometry::BevGrid`] (its lower range corner and cell size).
    pub fn from_grid(grid: &calico_geometry::BevGrid) -> Self {
        BevFrame {
            x_min_m: grid.x_range_m()[0],
            y_min_m: grid.y_range_m()[0],
            cell_m: grid.cell_m(),
        }
    }

    /// Continuous grid coordinates `(u, v)` of a metric point (cell-centre convention).
    pub fn grid_coords(&self, x_m: f32, y_m: f32) -> [f32; 2] {
        [
            (x_m - self.x_min_m) / self.cell_m - 0.5,
            (y_m - self.y_min_m) / self.cell_m - 0.5,
        ]
    }
}

/// The four bilinear corners of one point: flat spatial indices `ix * Y + iy` and weights (0 outside).
#[derive(Debug, Clone, Copy)]
struct Corners {
    batch: usize,
    idx: [usize; 4],
    w: [f64; 4],
}

fn corners(frame: &BevFrame, batch: usize, x_m: f32, y_m: f32, nx: usize, ny: usize) -> Corners {
    let [u, v] = frame.grid_coords(x_m, y_m);
    let (u, v) = (u as f64, v as f64);
    let (u0, v0) = (u.floor(), v.floor());
    let (fu, fv) = (u - u0, v - v0);
    let mut c = Corners {
        batch,
        idx: [0; 4],
        w: [0.0; 4],
    };
    let cand = [
        (0.0, 0.0, (1.0 - fu) * (1.0 - fv)),
        (1.0, 0.0, fu * (1.0 - fv)),
        (0.0, 1.0, (1.0 - fu) * fv),
        (1.0, 1.0, fu * fv),
    ];
    for (j, (du, dv, w)) in cand.into_iter().enumerate() {
        let (iu, iv) = (u0 + du, v0 + dv);
        if iu >= 0.0 && iv >= 0.0 && iu < nx as f64 && iv < ny as f64 {
            c.idx[j] = iu as usize * ny + iv as usize;
            c.w[j] = w;
        }
    }
    c
}

struct BilinearOp {
    corners: Vec<Corners>,
    by_batch: Vec<Vec<usize>>,
    dims: [usize; 4],
}

impl BilinearOp {
    fn fwd<T: WithDType>(&self, map: &[T]) -> Vec<T> {
        let [_, c, nx, ny] = self.dims;
        let plane = nx * ny;
        let mut out = vec![T::zero(); self.corners.len() * c];
        out.par_chunks_mut(c.max(1))
            .zip(&self.corners)
            .for_each(|(row, k)| {
                let base = k.batch * c * plane;
                for (ch, o) in row.iter_mut().enumerate() {
                    let p = &map[base + ch * plane..base + (ch + 1) * plane];
                    let mut acc = 0.0;
                    for j in 0..4 {
                        acc += k.w[j] * p[k.idx[j]].to_f64();
                    }
                    *o = T::from_f64(acc);
                }
            });
        out
    }

    fn bwd_map<T: WithDType>(&self, g: &[T]) -> Vec<T> {
        let [b, c, nx, ny] = self.dims;
        let plane = nx * ny;
        let mut out = vec![T::zero(); b * c * plane];
        out.par_chunks_mut(plane.max(1)).enumerate().for_each(|(bc, p)| {
            let (bi, ch) = (bc / c, bc % c);
            for &n in &self.by_batch[bi] {
                let k = &self.corners[n];
                let gv = g[n * c + ch].to_f64();
                for j in 0..4 {
                    p[k.idx[j]] = T::from_f64(p[k.idx[j]].to_f64() + k.w[j] * gv);
                }
            }
        });
        out
    }
}

fn slice_of<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [T]> {
    let data = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("bilinear-bev-sample: the map must be contiguous"),
    }
}

impl CustomOp1 for BilinearOp {
    fn name(&self) -> &'static str {
        "bilinear-bev-sample"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let shape = Shape::from((self.corners.len(), self.dims[1]));
        match s {
            CpuStorage::F32(_) => Ok((CpuStorage::F32(self.fwd(slice_of::<f32>(s, l)?)), shape)),
            CpuStorage::F64(_) => Ok((CpuStorage::F64(self.fwd(slice_of::<f64>(s, l)?)), shape)),
            _ => candle_core::bail!("bilinear-bev-sample: the map must be f32 or f64"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let g = grad.contiguous()?.flatten_all()?;
        let out = match arg.dtype() {
            DType::F32 => Tensor::from_vec(self.bwd_map(&g.to_vec1::<f32>()?), arg.shape(), &Device::Cpu)?,
            DType::F64 => Tensor::from_vec(self.bwd_map(&g.to_vec1::<f64>()?), arg.shape(), &Device::Cpu)?,
            dt => candle_core::bail!("bilinear-bev-sample: unsupported dtype {dt:?}"),
        };
        Ok(Some(out))
    }
}

/// Bilinearly samples `map` (`[B, C, X, Y]`, f32/f64, any device) at points `(batch_index[n], xy_m[n])`;
/// returns `[N, C]`, differentiable with respect to the map (the fused op or its generic twin, see the module
/// docs).
pub fn sample_bev(map: &Tensor, frame: &BevFrame, batch_index: &[u32], xy_m: &[[f32; 2]]) -> Result<Tensor> {
    let (b, c, nx, ny) = map.dims4()?;
    if batch_index.len() != xy_m.len() {
        return Err(Error::ShapeMismatch {
            what: "bev sample batch indices",
            expected: xy_m.len().to_string(),
            got: batch_index.len().to_string(),
        });
    }
    if let Some(&bad) = batch_index.iter().find(|&&i| i as usize >= b) {
        return Err(Error::InvalidArgument(format!(
            "batch index {bad} out of range for {b} maps"
        )));
    }
    let corners: Vec<Corners> = batch_index
        .iter()
        .zip(xy_m)
        .map(|(&bi, &[x, y])| corners(frame, bi as usize, x, y, nx, ny))
        .collect();
    if !(calico_ops::use_fused(map) && matches!(map.dtype(), DType::F32 | DType::F64)) {
        return sample_bev_generic(map, &corners);
    }
    let mut by_batch = vec![Vec::new(); b];
    for (n, &bi) in batch_index.iter().enumerate() {
        by_batch[bi as usize].push(n);
    }
    let op = BilinearOp {
        corners,
        by_batch,
        dims: [b, c, nx, ny],
    };
    Ok(map.contiguous()?.apply_op1(op)?)
}

/// The generic twin of the sampling op: the channel-last map `[B·X·Y, C]`, four `index_select`s of corner rows
/// and their weighted sum.
fn sample_bev_generic(map: &Tensor, corners: &[Corners]) -> Result<Tensor> {
    let (b, c, nx, ny) = map.dims4()?;
    let n = corners.len();
    let dev = map.device();
    let flat = map.permute((0, 2, 3, 1))?.reshape((b * nx * ny, c))?;
    let mut out: Option<Tensor> = None;
    for j in 0..4 {
        let idx: Vec<u32> = corners
            .iter()
            .map(|k| (k.batch * nx * ny + k.idx[j]) as u32)
            .collect();
        let w: Vec<f64> = corners.iter().map(|k| k.w[j]).collect();
        let rows = flat.index_select(&Tensor::from_vec(idx, n, dev)?, 0)?;
        let w = Tensor::from_vec(w, (n, 1), dev)?.to_dtype(map.dtype())?;
        let term = rows.broadcast_mul(&w)?;
        out = Some(match out {
            None => term,
            Some(acc) => (acc + term)?,
        });
    }
    Ok(match out {
        Some(t) => t,
        None => Tensor::zeros((n, c), map.dtype(), dev)?,
    })
}

/// [`sample_bev`] on the map of a [`calico_geometry::BevGrid`]; fails if the map's `[X, Y]` is not the grid's.
pub fn sample_bev_on_grid(
    map: &Tensor,
    grid: &calico_geometry::BevGrid,
    batch_index: &[u32],
    xy_m: &[[f32; 2]],
) -> Result<Tensor> {
    let (_, _, nx, ny) = map.dims4()?;
    if [nx, ny] != grid.dims() {
        return Err(Error::ShapeMismatch {
            what: "bev map spatial size vs grid",
            expected: format!("{:?}", grid.dims()),
            got: format!("{:?}", [nx, ny]),
        });
    }
    sample_bev(map, &BevFrame::from_grid(grid), batch_index, xy_m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_centres_return_the_cell_value_and_outside_is_zero() {
        // map[0, 0, ix, iy] = 10 ix + iy on a 3 x 4 grid, cell 2 m, origin (-3, -4).
        let v: Vec<f32> = (0..12).map(|i| (10 * (i / 4) + i % 4) as f32).collect();
        let map = Tensor::from_vec(v, (1, 1, 3, 4), &Device::Cpu).unwrap();
        let f = BevFrame::new(-3.0, -4.0, 2.0).unwrap();
        // Centre of cell (1, 2) is x = -3 + 3 = 0, y = -4 + 5 = 1; halfway to (2, 2) is x = 1.
        let out = sample_bev(&map, &f, &[0, 0, 0], &[[0.0, 1.0], [1.0, 1.0], [100.0, 0.0]]).unwrap();
        let o = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(o[0], 12.0);
        assert!((o[1] - 17.0).abs() < 1e-6);
        assert_eq!(o[2], 0.0);
    }

    #[test]
    fn frame_from_grid_matches_the_geometry_convention() {
        let grid = calico_geometry::BevGrid::new([-3.0, 3.0], [-4.0, 4.0], 2.0).unwrap();
        let f = BevFrame::from_grid(&grid);
        assert_eq!(f.grid_coords(0.3, -1.7), grid.continuous_coords(0.3, -1.7));
        let map = Tensor::zeros((1, 2, 3, 4), DType::F32, &Device::Cpu).unwrap();
        assert!(sample_bev_on_grid(&map, &grid, &[0], &[[0.0, 0.0]]).is_ok());
        let wrong = Tensor::zeros((1, 2, 4, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(sample_bev_on_grid(&wrong, &grid, &[0], &[[0.0, 0.0]]).is_err());
    }
}
