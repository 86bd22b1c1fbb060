//! Fixed bilinear resampling of a 2-D map (zero padding outside), as one CPU custom op with its
//! own backward.
//!
//! The map head resamples the BEV map to its output grid with a fixed sampling pattern
//! (`grid_sample(align_corners=False)` at constant positions). Composed from candle ops this is four
//! `index_select`s along the last dimension, four broadcast multiplies and three adds forward, and in
//! backward four `index_add`s along a non-leading dimension (one element per index, single-threaded)
//! plus the gradient-accumulation temporaries. [`GridResample::forward`] does the forward in one
//! gather pass and the backward in one scatter pass, each parallel over the `(b, c)` planes (each
//! plane is written by exactly one work item, in a fixed order: the result does not depend on the
//! thread count). The forward sums the four corners in the composed order (bit-identical to
//! [`GridResample::forward_composed`]); the backward accumulates per input cell in output-cell order,
//! a different summation order from the composed `index_add`s (rounding-level differences).

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, D, DType, Device, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::{Error, Result};

/// The four bilinear corners of every output cell: flat input index and weight (0 outside).
#[derive(Debug, Clone)]
struct Taps {
    idx: Vec<[u32; 4]>,
    w: Vec<[f32; 4]>,
    n_in: usize,
}

/// A precomputed bilinear resampling from an `(nx_in, ny_in)` map to an `(nx_out, ny_out)` map.
#[derive(Debug, Clone)]
pub struct GridResample {
    taps: Arc<Taps>,
    corners: [Tensor; 4], // u32 flat indices into the input grid, (n_out,)
    weights: [Tensor; 4], // (1, 1, n_out)
    input: (usize, usize),
    out: (usize, usize),
}

impl GridResample {
    /// Builds the resampling; `coord(ox, oy)` gives the continuous input position `(u, v)` of output
    /// cell `(ox, oy)` in input cell-index units (input cell `(i, j)` has its centre at `(i, j)`).
    /// Corners outside the input get weight 0.
    pub fn from_fn(
        input: (usize, usize),
        out: (usize, usize),
        coord: impl Fn(usize, usize) -> (f32, f32),
        dev: &Device,
    ) -> Result<Self> {
        let (nx, ny) = input;
        let n = out.0 * out.1;
        let mut idx = Vec::with_capacity(n);
        let mut w = Vec::with_capacity(n);
        for ox in 0..out.0 {
            for oy in 0..out.1 {
                let (u, v) = coord(ox, oy);
                let (u0, v0) = (u.floor(), v.floor());
                let (fu, fv) = (u - u0, v - v0);
                let corners = [
                    (u0, v0, (1.0 - fu) * (1.0 - fv)),
                    (u0 + 1.0, v0, fu * (1.0 - fv)),
                    (u0, v0 + 1.0, (1.0 - fu) * fv),
                    (u0 + 1.0, v0 + 1.0, fu * fv),
                ];
                let mut ci = [0u32; 4];
                let mut cw = [0f32; 4];
                for (k, (cu, cv, wk)) in corners.into_iter().enumerate() {
                    if cu >= 0.0 && cv >= 0.0 && cu < nx as f32 && cv < ny as f32 {
                        ci[k] = cu as u32 * ny as u32 + cv as u32;
                        cw[k] = wk;
                    }
                }
                idx.push(ci);
                w.push(cw);
            }
        }
        let mut corners = Vec::with_capacity(4);
        let mut weights = Vec::with_capacity(4);
        for k in 0..4 {
            corners.push(Tensor::from_vec(
                idx.iter().map(|c| c[k]).collect::<Vec<_>>(),
                n,
                dev,
            )?);
            weights.push(Tensor::from_vec(
                w.iter().map(|c| c[k]).collect::<Vec<_>>(),
                (1, 1, n),
                dev,
            )?);
        }
        let four = |_| Error::InvalidArgument("grid resample: four corners".into());
        let corners: [Tensor; 4] = corners.try_into().map_err(four)?;
        let weights: [Tensor; 4] = weights.try_into().map_err(four)?;
        Ok(Self {
            taps: Arc::new(Taps {
                idx,
                w,
                n_in: nx * ny,
            }),
            corners,
            weights,
            input,
            out,
        })
    }

    /// Resamples `x`: the fused op where [`calico_ops::use_fused`] holds (f32), its generic twin
    /// [`Self::forward_composed`] elsewhere.
    ///
    /// # Shapes
    /// - `x`: `(b, c, nx_in, ny_in)`; output `(b, c, nx_out, ny_out)`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, nx, ny) = x.dims4()?;
        if (nx, ny) != self.input {
            return Err(Error::shape(
                "grid resample input",
                ("b", "c", self.input.0, self.input.1),
                x.dims(),
            ));
        }
        if !(calico_ops::use_fused(x) && x.dtype() == DType::F32) {
            return self.forward_composed(x);
        }
        let op = ResampleOp(self.taps.clone());
        Ok(x.contiguous()?
            .apply_op1(op)?
            .reshape((b, c, self.out.0, self.out.1))?)
    }

    /// The generic twin: the same resampling composed from candle ops (`index_select` + multiply +
    /// add, each with a kernel and a backward on every device).
    pub fn forward_composed(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, nx, ny) = x.dims4()?;
        let flat = x.reshape((b, c, nx * ny))?;
        let mut acc: Option<Tensor> = None;
        for (idx, w) in self.corners.iter().zip(&self.weights) {
            let term = flat.index_select(idx, D::Minus1)?.broadcast_mul(w)?; // (b, c, n_out)
            acc = Some(match acc {
                Some(a) => (a + term)?,
                None => term,
            });
        }
        let out = acc.ok_or_else(|| Error::InvalidArgument("grid resample: no corners".into()))?;
        Ok(out.reshape((b, c, self.out.0, self.out.1))?)
    }
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("grid resample: {what} must be contiguous f32"),
    }
}

/// Forward: `(b, c, nx_in, ny_in)` contiguous -> `(b·c, n_out)`.
struct ResampleOp(Arc<Taps>);

impl CustomOp1 for ResampleOp {
    fn name(&self) -> &'static str {
        "calico-grid-resample"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "input")?;
        let t = &self.0;
        let n_out = t.idx.len();
        if t.n_in == 0 || n_out == 0 || !x.len().is_multiple_of(t.n_in) {
            candle_core::bail!("grid resample: input {:?} for {} cells", l.shape(), t.n_in);
        }
        let planes = x.len() / t.n_in;
        let mut out = vec![0f32; planes * n_out];
        out.par_chunks_mut(n_out)
            .zip(x.par_chunks(t.n_in))
            .for_each(|(o, xp)| {
                for ((o, idx), w) in o.iter_mut().zip(&t.idx).zip(&t.w) {
                    // Same order as the composed op: ((t0 + t1) + t2) + t3.
                    let terms = [0, 1, 2, 3].map(|k| xp[idx[k] as usize] * w[k]);
                    *o = ((terms[0] + terms[1]) + terms[2]) + terms[3];
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((planes, n_out))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let g = grad.contiguous()?;
        let dx = g.apply_op1_no_bwd(&ResampleGrad(self.0.clone()))?;
        Ok(Some(dx.reshape(arg.shape())?))
    }
}

/// Backward: `(b·c, n_out)` -> `(b·c, n_in)`, a scatter of each output cell to its four corners.
struct ResampleGrad(Arc<Taps>);

impl CustomOp1 for ResampleGrad {
    fn name(&self) -> &'static str {
        "calico-grid-resample-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s, l, "gradient")?;
        let t = &self.0;
        let n_out = t.idx.len();
        if n_out == 0 || !g.len().is_multiple_of(n_out) {
            candle_core::bail!(
                "grid resample backward: gradient {:?} for {n_out} cells",
                l.shape()
            );
        }
        let planes = g.len() / n_out;
        let mut dx = vec![0f32; planes * t.n_in];
        dx.par_chunks_mut(t.n_in)
            .zip(g.par_chunks(n_out))
            .for_each(|(d, gp)| {
                for ((&go, idx), w) in gp.iter().zip(&t.idx).zip(&t.w) {
                    for k in 0..4 {
                        d[idx[k] as usize] += w[k] * go;
                    }
                }
            });
        Ok((CpuStorage::F32(dx), Shape::from((planes, t.n_in))))
    }
}
