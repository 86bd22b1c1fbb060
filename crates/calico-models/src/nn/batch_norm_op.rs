//! Batch norm (optionally fused with the following ReLU) as one CPU custom op with its own backward.
//!
//! candle-nn's training `BatchNorm` is about ten element-wise passes plus two transposes, and about
//! twice that in backward. This op reads the input once for the statistics (f64 sums shifted by
//! each channel's first value, so no cancellation) and once to normalise; the backward is one op
//! that reads `x`, `y` and `g` once for the per-channel sums of `g` and `g·x̂` and once more for
//! `dx = γ·invstd·(g − mean(g) − x̂·mean(g·x̂))` (with `g` masked by `y > 0` after a ReLU), and
//! returns `dx`, `dγ`, `dβ` in one buffer. Work is split into fixed pieces (one `(b, c)` plane, or a
//! block of rows for channel-last `(n, c)` input) whose partial sums are reduced in a fixed order,
//! so the result does not depend on the thread count. Eval mode (running statistics) is the same
//! op without the batch-statistics terms.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::gemm::in_pool;
use super::simd;

/// Per-channel batch statistics of the last forward.
#[derive(Debug, Clone)]
pub(crate) struct Stats {
    pub(crate) mean: Vec<f64>,
    /// Biased variance.
    pub(crate) var: Vec<f64>,
    pub(crate) invstd: Vec<f64>,
    /// Elements per channel.
    pub(crate) count: usize,
    gamma: Vec<f32>,
}

/// `(x: (b, c, s..), weight: (c,), bias: (c,)) -> (b, c, s..)`.
#[derive(Debug, Clone)]
pub(crate) struct BatchNormOp {
    pub(crate) eps: f64,
    pub(crate) relu: bool,
    /// `Some((mean, var))`: normalise with these (eval mode) instead of the batch statistics.
    pub(crate) running: Option<(Vec<f64>, Vec<f64>)>,
    pub(crate) stats: Arc<Mutex<Option<Stats>>>,
}

/// Planes at least this long are one work item each; shorter ones are grouped into row blocks.
const PLANE_MIN: usize = 2048;
/// Elements per row block.
const BLOCK_ELEMS: usize = 1 << 15;

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("batch norm op: f32 contiguous inputs only"),
    }
}

/// `(b, c, s)` of a `(b, c, ..)` shape.
fn bcs(shape: &Shape) -> candle_core::Result<(usize, usize, usize)> {
    let d = shape.dims();
    if d.len() < 2 {
        candle_core::bail!("batch norm op: input rank {} < 2", d.len());
    }
    Ok((d[0], d[1], d[2..].iter().product()))
}

fn rows_per_block(c: usize, s: usize) -> usize {
    (BLOCK_ELEMS / (c * s).max(1)).max(1)
}

/// Per-channel sums of `run(channel, lo, hi)` over every contiguous run `lo..hi` of one channel.
fn channel_sums(
    b: usize,
    c: usize,
    s: usize,
    run: impl Fn(usize, usize, usize) -> [f64; 2] + Sync,
) -> Vec<[f64; 2]> {
    let mut out = vec![[0.0; 2]; c];
    let mut add = |ch: usize, v: [f64; 2]| {
        out[ch][0] += v[0];
        out[ch][1] += v[1];
    };
    if s >= PLANE_MIN {
        let parts: Vec<[f64; 2]> = (0..b * c)
            .into_par_iter()
            .map(|p| run(p % c, p * s, (p + 1) * s))
            .collect();
        parts.into_iter().enumerate().for_each(|(p, v)| add(p % c, v));
    } else {
        let rpb = rows_per_block(c, s);
        let parts: Vec<Vec<[f64; 2]>> = (0..b.div_ceil(rpb))
            .into_par_iter()
            .map(|k| {
                let mut acc = vec![[0.0; 2]; c];
                for bi in k * rpb..((k + 1) * rpb).min(b) {
                    for (ch, a) in acc.iter_mut().enumerate() {
                        let lo = (bi * c + ch) * s;
                        let v = run(ch, lo, lo + s);
                        a[0] += v[0];
                        a[1] += v[1];
                    }
                }
                acc
            })
            .collect();
        for part in parts {
            part.into_iter().enumerate().for_each(|(ch, v)| add(ch, v));
        }
    }
    out
}

/// Calls `f(channel, lo, out_run)` on every contiguous run of one channel of `out`, in parallel.
fn for_each_run(out: &mut [f32], c: usize, s: usize, f: impl Fn(usize, usize, &mut [f32]) + Sync) {
    if s >= PLANE_MIN {
        out.par_chunks_mut(s)
            .enumerate()
            .for_each(|(p, run)| f(p % c, p * s, run));
    } else {
        let block = rows_per_block(c, s) * c * s;
        out.par_chunks_mut(block).enumerate().for_each(|(k, rows)| {
            for (r, run) in rows.chunks_mut(s).enumerate() {
                f(r % c, k * block + r * s, run);
            }
        });
    }
}

impl BatchNormOp {
    /// Mean and biased variance per channel (f64, shifted by each channel's first value).
    fn batch_stats(x: &[f32], b: usize, c: usize, s: usize) -> (Vec<f64>, Vec<f64>) {
        let n = (b * s) as f64;
        let sums = channel_sums(b, c, s, |ch, lo, hi| {
            simd::shifted_sums(&x[lo..hi], x[ch * s] as f64)
        });
        let mean = (0..c).map(|ch| x[ch * s] as f64 + sums[ch][0] / n).collect();
        let var = sums
            .iter()
            .map(|v| ((v[1] - v[0] * v[0] / n) / n).max(0.0))
            .collect();
        (mean, var)
    }

    /// Normalises `x` of `shape` (`(b, c, ..)`, contiguous) with `w`, `bias` (`(c,)` each) and
    /// records the statistics the backward needs in `self.stats`.
    pub(crate) fn forward_f32(
        &self,
        x: &[f32],
        shape: &Shape,
        w: &[f32],
        bias: &[f32],
    ) -> candle_core::Result<Vec<f32>> {
        in_pool(|| self.forward_here(x, shape, w, bias))
    }

    fn forward_here(
        &self,
        x: &[f32],
        shape: &Shape,
        w: &[f32],
        bias: &[f32],
    ) -> candle_core::Result<Vec<f32>> {
        let (b, c, s) = bcs(shape)?;
        let train = self.running.is_none();
        if w.len() != c || bias.len() != c || (train && b * s < 2) {
            candle_core::bail!(
                "batch norm op: {c} channels, weight {} bias {}, {} values per channel",
                w.len(),
                bias.len(),
                b * s
            );
        }
        let (mean, var) = match &self.running {
            Some((m, v)) if m.len() == c && v.len() == c => (m.clone(), v.clone()),
            Some(_) => candle_core::bail!("batch norm op: running statistics are not of {c} channels"),
            None => Self::batch_stats(x, b, c, s),
        };
        let invstd: Vec<f64> = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        let scale: Vec<f32> = (0..c).map(|ch| (w[ch] as f64 * invstd[ch]) as f32).collect();
        let shift: Vec<f32> = (0..c)
            .map(|ch| (bias[ch] as f64 - mean[ch] * w[ch] as f64 * invstd[ch]) as f32)
            .collect();
        let mut y = vec![0f32; x.len()];
        let relu = self.relu;
        for_each_run(&mut y, c, s, |ch, lo, out| {
            let len = out.len();
            simd::scale_shift(out, &x[lo..lo + len], scale[ch], shift[ch], relu);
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
            gamma: w.to_vec(),
        });
        Ok(y)
    }
}

impl BatchNormOp {
    /// The backward of the last forward as one flat `[dx, dγ, dβ]` tensor, for the output gradient
    /// `grad`, the op's input `x` and its output `res`.
    pub(crate) fn backward_flat(
        &self,
        x: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let stats = self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("batch norm stats poisoned".into()))?
            .clone()
            .ok_or_else(|| candle_core::Error::Msg("batch norm backward before forward".into()))?;
        let op = BatchNormGrad {
            stats,
            relu: self.relu,
            train: self.running.is_none(),
        };
        grad.contiguous()?
            .apply_op3_no_bwd(&x.contiguous()?, &res.contiguous()?, &op)
    }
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
        let y = self.forward_f32(x, l1.shape(), w, bias)?;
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
        let n = x.elem_count();
        let c = w.elem_count();
        let g = self.backward_flat(x, res, grad)?;
        let dx = g.narrow(0, 0, n)?.reshape(x.shape())?;
        let dw = g.narrow(0, n, c)?;
        let db = g.narrow(0, n + c, c)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `(g, x, y)` -> flat `[dx, dγ, dβ]`.
struct BatchNormGrad {
    stats: Stats,
    relu: bool,
    train: bool,
}

impl CustomOp3 for BatchNormGrad {
    fn name(&self) -> &'static str {
        "calico-batch-norm-grad"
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
        let (g, x, y) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let (b, c, s) = bcs(l2.shape())?;
        let out = in_pool(|| self.run(g, x, y, (b, c, s)))?;
        Ok((CpuStorage::F32(out), Shape::from(x.len() + 2 * c)))
    }
}

impl BatchNormGrad {
    /// `[dx, dγ, dβ]` for contiguous `g`, `x`, `y` of `(b, c, s)`.
    fn run(
        &self,
        g: &[f32],
        x: &[f32],
        y: &[f32],
        (b, c, s): (usize, usize, usize),
    ) -> candle_core::Result<Vec<f32>> {
        let st = &self.stats;
        if g.len() != x.len() || y.len() != x.len() || st.mean.len() != c || st.gamma.len() != c {
            candle_core::bail!(
                "batch norm backward: {} gradients, {} inputs, {} outputs, {} statistics for {c} channels",
                g.len(),
                x.len(),
                y.len(),
                st.mean.len()
            );
        }
        let relu = self.relu;
        let mean32: Vec<f32> = st.mean.iter().map(|&m| m as f32).collect();
        let sums = channel_sums(b, c, s, |ch, lo, hi| {
            let v = simd::grad_sums(&g[lo..hi], &x[lo..hi], &y[lo..hi], mean32[ch], relu);
            [v[0], v[1] * st.invstd[ch]]
        });
        let n = st.count as f64;
        let coef: Vec<[f32; 4]> = (0..c)
            .map(|ch| {
                let k = st.gamma[ch] as f64 * st.invstd[ch];
                let (mg, mgx) = if self.train {
                    (sums[ch][0] / n, sums[ch][1] / n)
                } else {
                    (0.0, 0.0)
                };
                // dx = k·(g' − mg − (x − mean)·invstd·mgx)
                [k as f32, mg as f32, (st.invstd[ch] * mgx) as f32, mean32[ch]]
            })
            .collect();
        let mut out = vec![0f32; x.len() + 2 * c];
        let (dx, rest) = out.split_at_mut(x.len());
        for_each_run(dx, c, s, |ch, lo, run| {
            let len = run.len();
            let (gs, xs, ys) = (&g[lo..lo + len], &x[lo..lo + len], &y[lo..lo + len]);
            simd::bn_input_grad(run, gs, xs, ys, coef[ch], relu);
        });
        for ch in 0..c {
            rest[ch] = sums[ch][1] as f32;
            rest[c + ch] = sums[ch][0] as f32;
        }
        Ok(out)
    }
}
