//! Training-mode batch norm (optionally fused with ReLU) as one CPU custom op with its own backward.
//!
//! candle-nn's training `BatchNorm` is about ten element-wise passes plus two transposes, and about
//! twice that in backward. This op makes two passes forward (per-channel statistics in f64, then
//! normalise) and two backward (per-channel sums of `g` and `g * x_hat`, then
//! `dx = w * invstd * (g - mean(g) - x_hat * mean(g * x_hat))`), parallel over channels and planes.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Per-channel batch statistics of the last forward.
#[derive(Debug, Clone)]
pub(crate) struct Stats {
    pub(crate) mean: Vec<f64>,
    /// Biased variance.
    pub(crate) var: Vec<f64>,
    pub(crate) invstd: Vec<f64>,
    /// Elements per channel.
    pub(crate) count: usize,
}

/// `(x: (b, c, s), weight: (c,), bias: (c,)) -> (b, c, s)`.
#[derive(Debug, Clone)]
pub(crate) struct BatchNormOp {
    pub(crate) eps: f64,
    pub(crate) relu: bool,
    pub(crate) stats: Arc<Mutex<Option<Stats>>>,
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("batch norm op: f32 contiguous inputs only"),
    }
}

fn dims(l: &Layout) -> candle_core::Result<(usize, usize, usize)> {
    let d = l.shape().dims();
    if d.len() < 2 {
        candle_core::bail!("batch norm op: input rank {} < 2", d.len());
    }
    Ok((d[0], d[1], d[2..].iter().product()))
}

/// Per-channel sums of `f(plane, channel)` over the `b` planes of each channel of `(b, c, s)` data.
fn channel_sums(b: usize, c: usize, f: impl Fn(usize, usize) -> (f64, f64) + Sync) -> Vec<(f64, f64)> {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            (0..b)
                .map(|bi| f(bi * c + ch, ch))
                .fold((0.0, 0.0), |a, x| (a.0 + x.0, a.1 + x.1))
        })
        .collect()
}

impl CustomOp3 for BatchNormOp {
    fn name(&self) -> &'static str {
        "calico-batch-norm"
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
        let (x, w, bias) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let (b, c, s) = dims(l1)?;
        if w.len() != c || bias.len() != c || b * s < 2 {
            candle_core::bail!(
                "batch norm op: {c} channels, weight {} bias {}, {} values per channel",
                w.len(),
                bias.len(),
                b * s
            );
        }
        let n = (b * s) as f64;
        let sums = channel_sums(b, c, |p, _| {
            (x[p * s..(p + 1) * s].iter().map(|&v| v as f64).sum(), 0.0)
        });
        let mean: Vec<f64> = sums.iter().map(|v| v.0 / n).collect();
        let sq = channel_sums(b, c, |p, ch| {
            (
                x[p * s..(p + 1) * s]
                    .iter()
                    .map(|&v| (v as f64 - mean[ch]).powi(2))
                    .sum(),
                0.0,
            )
        });
        let var: Vec<f64> = sq.iter().map(|v| v.0 / n).collect();
        let invstd: Vec<f64> = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(s)
            .zip(x.par_chunks(s))
            .enumerate()
            .for_each(|(p, (yp, xp))| {
                let ch = p % c;
                let scale = (w[ch] as f64 * invstd[ch]) as f32;
                let shift = (bias[ch] as f64 - mean[ch] * w[ch] as f64 * invstd[ch]) as f32;
                for (yo, &xi) in yp.iter_mut().zip(xp) {
                    let v = xi * scale + shift;
                    *yo = if self.relu { v.max(0.0) } else { v };
                }
            });
        let mut st = self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("batch norm stats poisoned".into()))?;
        *st = Some(Stats {
            mean,
            var,
            invstd,
            count: b * s,
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let stats = self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("batch norm stats poisoned".into()))?
            .clone()
            .ok_or_else(|| candle_core::Error::Msg("batch norm backward before forward".into()))?;
        let (bsz, c) = (x.dim(0)?, x.dim(1)?);
        let s = x.elem_count() / (bsz * c);
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let mut gv = grad.flatten_all()?.to_vec1::<f32>()?;
        if self.relu {
            let yv = res.flatten_all()?.to_vec1::<f32>()?;
            gv.par_iter_mut().zip(yv.par_iter()).for_each(|(g, &y)| {
                if y <= 0.0 {
                    *g = 0.0;
                }
            });
        }
        let wv = w.to_vec1::<f32>()?;
        let (mean, invstd) = (&stats.mean, &stats.invstd);
        let sums = channel_sums(bsz, c, |p, ch| {
            let (xs, gs) = (&xv[p * s..(p + 1) * s], &gv[p * s..(p + 1) * s]);
            let mut sg = 0f64;
            let mut sgx = 0f64;
            for (&xi, &gi) in xs.iter().zip(gs) {
                sg += gi as f64;
                sgx += gi as f64 * (xi as f64 - mean[ch]) * invstd[ch];
            }
            (sg, sgx)
        });
        let n = stats.count as f64;
        let mut dx = vec![0f32; xv.len()];
        dx.par_chunks_mut(s).enumerate().for_each(|(p, dp)| {
            let ch = p % c;
            let (sg, sgx) = sums[ch];
            let k = wv[ch] as f64 * invstd[ch];
            let (xs, gs) = (&xv[p * s..(p + 1) * s], &gv[p * s..(p + 1) * s]);
            for ((d, &xi), &gi) in dp.iter_mut().zip(xs).zip(gs) {
                let xhat = (xi as f64 - mean[ch]) * invstd[ch];
                *d = (k * (gi as f64 - sg / n - xhat * sgx / n)) as f32;
            }
        });
        let dev = x.device();
        let dx = Tensor::from_vec(dx, x.shape(), dev)?;
        let dw = Tensor::from_vec(sums.iter().map(|v| v.1 as f32).collect::<Vec<_>>(), c, dev)?;
        let db = Tensor::from_vec(sums.iter().map(|v| v.0 as f32).collect::<Vec<_>>(), c, dev)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}
