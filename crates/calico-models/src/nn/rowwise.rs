//! Row-wise (last-dimension) layer norm and softmax as CPU custom ops with their own backward.
//!
//! The composed versions cost about eight element-wise passes forward and more backward, each a
//! separate candle kernel; these make one pass per row forward and one backward, parallel over rows.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("{what}: f32 contiguous inputs only"),
    }
}

fn last_dim(l: &Layout) -> candle_core::Result<usize> {
    match l.shape().dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => candle_core::bail!("row-wise op: empty last dimension"),
    }
}

/// Softmax over the last dimension.
pub(crate) struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "calico-softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = slice(s, l, "softmax")?;
        let d = last_dim(l)?;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(d).zip(x.par_chunks(d)).for_each(|(yr, xr)| {
            let m = xr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut z = 0f32;
            for (yo, &xi) in yr.iter_mut().zip(xr) {
                *yo = (xi - m).exp();
                z += *yo;
            }
            let inv = 1.0 / z;
            yr.iter_mut().for_each(|v| *v *= inv);
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        // dx = y * (g - sum(g * y)).
        let d = res.dim(candle_core::D::Minus1)?;
        let y = res.flatten_all()?.to_vec1::<f32>()?;
        let g = grad.flatten_all()?.to_vec1::<f32>()?;
        let mut dx = vec![0f32; y.len()];
        dx.par_chunks_mut(d)
            .zip(y.par_chunks(d).zip(g.par_chunks(d)))
            .for_each(|(dr, (yr, gr))| {
                let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                for ((o, &yi), &gi) in dr.iter_mut().zip(yr).zip(gr) {
                    *o = yi * (gi - dot);
                }
            });
        Ok(Some(Tensor::from_vec(dx, res.shape(), res.device())?))
    }
}

/// Layer norm over the last dimension: `(x, weight, bias) -> (x - mean) / sqrt(var + eps) * w + b`.
pub(crate) struct LayerNormLastDim {
    pub(crate) eps: f32,
}

impl CustomOp3 for LayerNormLastDim {
    fn name(&self) -> &'static str {
        "calico-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, w, b) = (
            slice(s1, l1, "layer norm")?,
            slice(s2, l2, "layer norm")?,
            slice(s3, l3, "layer norm")?,
        );
        let d = last_dim(l1)?;
        if w.len() != d || b.len() != d {
            candle_core::bail!("layer norm: dim {d}, weight {}, bias {}", w.len(), b.len());
        }
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(d).zip(x.par_chunks(d)).for_each(|(yr, xr)| {
            let (mean, inv) = row_stats(xr, self.eps);
            for (((yo, &xi), &wi), &bi) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                *yo = (xi - mean) * inv * wi + bi;
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = x.dim(candle_core::D::Minus1)?;
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let gv = grad.flatten_all()?.to_vec1::<f32>()?;
        let wv = w.to_vec1::<f32>()?;
        let rows = xv.len() / d;
        // Per-row dx, plus per-chunk partial sums of dw = sum(g * xhat) and db = sum(g).
        let chunk = rows.div_ceil(rayon::current_num_threads().max(1) * 4).max(1);
        let mut dx = vec![0f32; xv.len()];
        let partial: Vec<(Vec<f32>, Vec<f32>)> = dx
            .par_chunks_mut(chunk * d)
            .zip(xv.par_chunks(chunk * d).zip(gv.par_chunks(chunk * d)))
            .map(|(dxc, (xc, gc))| {
                let (mut dw, mut db) = (vec![0f32; d], vec![0f32; d]);
                for ((dr, xr), gr) in dxc.chunks_mut(d).zip(xc.chunks(d)).zip(gc.chunks(d)) {
                    let (mean, inv) = row_stats(xr, self.eps);
                    let (mut s_gw, mut s_gwx) = (0f32, 0f32);
                    for i in 0..d {
                        let xhat = (xr[i] - mean) * inv;
                        let gw = gr[i] * wv[i];
                        s_gw += gw;
                        s_gwx += gw * xhat;
                        dw[i] += gr[i] * xhat;
                        db[i] += gr[i];
                    }
                    let n = d as f32;
                    for i in 0..d {
                        let xhat = (xr[i] - mean) * inv;
                        dr[i] = inv * (gr[i] * wv[i] - s_gw / n - xhat * s_gwx / n);
                    }
                }
                (dw, db)
            })
            .collect();
        let (mut dw, mut db) = (vec![0f32; d], vec![0f32; d]);
        for (pw, pb) in &partial {
            dw.iter_mut().zip(pw).for_each(|(a, b)| *a += b);
            db.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, d, dev)?),
            Some(Tensor::from_vec(db, d, dev)?),
        ))
    }
}

/// Mean and `1 / sqrt(biased var + eps)` of a row (accumulated in f64).
fn row_stats(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean as f32, (1.0 / (var + eps as f64).sqrt()) as f32)
}
