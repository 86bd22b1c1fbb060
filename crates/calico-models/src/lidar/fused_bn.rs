//! Batch normalisation fused with ReLU as one custom candle op with its own backward (CPU, f32).
//!
//! candle-nn's training-mode `BatchNorm` is a chain of about ten single-threaded element-wise
//! passes and two transposes (and about twice that in backward); at the tiny preset's sizes it
//! costs more than the convolution before it (see the crate docs' profile). This op does the
//! forward in two passes and the backward in two passes, parallel over channels with rayon, and
//! also folds in the ReLU. Parameter names and semantics match PyTorch's `BatchNorm2d` followed
//! by `ReLU` (biased batch variance for normalising, unbiased for the running estimate,
//! `running = (1 − momentum)·running + momentum·batch`). Other devices or dtypes fall back to
//! candle-nn's `BatchNorm` + `relu`.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, Var};
use candle_nn::{BatchNorm, BatchNormConfig, ModuleT, VarBuilder};
use rayon::prelude::*;

use crate::{Error, Result};

/// Batch norm + ReLU over the channel axis of `(b, c, ..)` tensors.
#[derive(Debug, Clone)]
pub struct BatchNormRelu {
    inner: BatchNorm,
    cfg: BatchNormConfig,
}

impl BatchNormRelu {
    /// Parameters `weight`, `bias`, `running_mean`, `running_var` under `vb`.
    pub fn new(c: usize, cfg: BatchNormConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            inner: candle_nn::batch_norm(c, cfg, vb)?,
            cfg,
        })
    }

    /// `relu(bn(x))`; updates the running statistics when `train`.
    ///
    /// # Shapes
    /// - `x`: `(b, c, ..)`; output: same shape
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let fallback = !x.device().is_cpu() || x.dtype() != DType::F32 || x.rank() < 2;
        let Some((weight, bias)) = self.inner.weight_and_bias().filter(|_| !fallback) else {
            return Ok(self.inner.forward_t(x, train)?.relu()?);
        };
        let x = x.contiguous()?;
        let running = if train {
            None
        } else {
            Some((
                self.inner.running_mean().flatten_all()?.to_vec1::<f32>()?,
                self.inner.running_var().flatten_all()?.to_vec1::<f32>()?,
            ))
        };
        let op = Arc::new(BatchNormReluOp {
            eps: self.cfg.eps as f32,
            running,
            stats: Mutex::new(None),
        });
        let y = x.apply_op3_arc(weight, bias, Arc::new(Box::new(OpRef(op.clone()))))?;
        if train {
            let st = op
                .stats
                .lock()
                .map_err(|_| Error::InvalidArgument("bn-relu: stats lock poisoned".into()))?
                .clone();
            if let Some(st) = st {
                let m = self.cfg.momentum;
                let unbias = st.n as f64 / (st.n as f64 - 1.0).max(1.0);
                let (dev, c) = (x.device(), weight.dim(0)?);
                let mean = Tensor::from_vec(st.mean, c, dev)?;
                let var = Tensor::from_vec(st.var_biased, c, dev)?;
                let rm = ((self.inner.running_mean() * (1.0 - m))? + (mean * m)?)?;
                let rv = ((self.inner.running_var() * (1.0 - m))? + (var * (m * unbias))?)?;
                // The running statistics are `Var`s of the VarMap: `from_tensor` shares their storage.
                Var::from_tensor(self.inner.running_mean())?.set(&rm)?;
                Var::from_tensor(self.inner.running_var())?.set(&rv)?;
            }
        }
        Ok(y)
    }
}

/// Batch statistics saved by the forward for the backward and the running-stat update.
#[derive(Debug, Clone)]
struct Stats {
    mean: Vec<f32>,
    invstd: Vec<f32>,
    var_biased: Vec<f32>,
    n: usize,
}

#[derive(Debug)]
struct BatchNormReluOp {
    eps: f32,
    /// `Some` in eval mode: the running mean and variance to normalise with.
    running: Option<(Vec<f32>, Vec<f32>)>,
    stats: Mutex<Option<Stats>>,
}

/// The op as handed to candle; the caller keeps another `Arc` to read the statistics.
struct OpRef(Arc<BatchNormReluOp>);

impl CustomOp3 for OpRef {
    fn name(&self) -> &'static str {
        self.0.name()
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
        self.0.cpu_fwd(s1, l1, s2, l2, s3, l3)
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.0.bwd(x, g, b, res, grad)
    }
}

/// `(b, c, s)` view of a contiguous `(b, c, ..)` layout.
fn bcs(shape: &Shape) -> (usize, usize, usize) {
    let d = shape.dims();
    let (b, c) = (d[0], d[1]);
    let s = d[2..].iter().product::<usize>();
    (b, c, s)
}

fn slice_f32<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("bn-relu: non-contiguous input"),
    }
}

/// Rows per parallel work item of the channel-last (`s == 1`) path.
const ROW_BLOCK: usize = 2048;

/// Per-channel sums `Σ f(k, j)` over every element, where `k` indexes `(b, c)` planes (or rows
/// when `s == 1`) and `j` the element; returns `c` sums of each of the two accumulators.
fn channel_sums<F>(len: usize, c: usize, s: usize, f: F) -> Vec<(f64, f64)>
where
    F: Fn(usize, usize) -> (f64, f64) + Sync,
{
    if s == 1 {
        // Channel-last rows: partial sums per block of rows, then a reduction.
        let rows = len / c.max(1);
        let blocks = rows.div_ceil(ROW_BLOCK);
        (0..blocks)
            .into_par_iter()
            .map(|bk| {
                let mut acc = vec![(0f64, 0f64); c];
                for r in bk * ROW_BLOCK..((bk + 1) * ROW_BLOCK).min(rows) {
                    for (ci, a) in acc.iter_mut().enumerate() {
                        let (u, v) = f(r * c + ci, ci);
                        a.0 += u;
                        a.1 += v;
                    }
                }
                acc
            })
            .reduce(
                || vec![(0f64, 0f64); c],
                |mut x, y| {
                    x.iter_mut().zip(&y).for_each(|(a, b)| {
                        a.0 += b.0;
                        a.1 += b.1;
                    });
                    x
                },
            )
    } else {
        let b = len / (c * s).max(1);
        (0..c)
            .into_par_iter()
            .map(|ci| {
                let mut acc = (0f64, 0f64);
                for bi in 0..b {
                    let base = (bi * c + ci) * s;
                    for j in base..base + s {
                        let (u, v) = f(j, ci);
                        acc.0 += u;
                        acc.1 += v;
                    }
                }
                acc
            })
            .collect()
    }
}

/// Applies `f(index, channel, &mut out)` to every output element, in parallel.
fn for_each_out<F>(out: &mut [f32], c: usize, s: usize, f: F)
where
    F: Fn(usize, usize, &mut f32) + Sync,
{
    if s == 1 {
        out.par_chunks_mut(ROW_BLOCK * c)
            .enumerate()
            .for_each(|(bk, chunk)| {
                let base = bk * ROW_BLOCK * c;
                for (j, o) in chunk.iter_mut().enumerate() {
                    f(base + j, j % c, o);
                }
            });
    } else {
        out.par_chunks_mut(s).enumerate().for_each(|(k, chunk)| {
            let base = k * s;
            let ci = k % c;
            for (j, o) in chunk.iter_mut().enumerate() {
                f(base + j, ci, o);
            }
        });
    }
}

/// Per-channel mean and biased variance (two passes, f64 accumulation).
fn channel_stats(x: &[f32], c: usize, s: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (x.len() / c.max(1)) as f64;
    let mean: Vec<f64> = channel_sums(x.len(), c, s, |j, _| (x[j] as f64, 0.0))
        .iter()
        .map(|v| v.0 / n)
        .collect();
    let var = channel_sums(x.len(), c, s, |j, ci| ((x[j] as f64 - mean[ci]).powi(2), 0.0));
    (
        mean.iter().map(|&m| m as f32).collect(),
        var.iter().map(|v| (v.0 / n) as f32).collect(),
    )
}

impl CustomOp3 for BatchNormReluOp {
    fn name(&self) -> &'static str {
        "bn-relu"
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
        let x = slice_f32(s1, l1)?;
        let (gamma, beta) = (slice_f32(s2, l2)?, slice_f32(s3, l3)?);
        let (_, c, s) = bcs(l1.shape());
        if gamma.len() != c || beta.len() != c {
            candle_core::bail!("bn-relu: {} channels but affine of {}", c, gamma.len())
        }
        let (mean, var) = match &self.running {
            Some((m, v)) => (m.clone(), v.clone()),
            None => channel_stats(x, c, s),
        };
        let invstd: Vec<f32> = var.iter().map(|&v| 1.0 / (v + self.eps).sqrt()).collect();
        let scale: Vec<f32> = invstd.iter().zip(gamma).map(|(i, g)| i * g).collect();
        let shift: Vec<f32> = (0..c).map(|ci| beta[ci] - mean[ci] * scale[ci]).collect();
        let mut y = vec![0f32; x.len()];
        for_each_out(&mut y, c, s, |j, ci, o| {
            *o = (x[j] * scale[ci] + shift[ci]).max(0.0)
        });
        if let Ok(mut st) = self.stats.lock() {
            *st = Some(Stats {
                mean,
                invstd,
                var_biased: var,
                n: x.len() / c.max(1),
            });
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let st = self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("bn-relu: poisoned".into()))?
            .clone();
        let Some(st) = st else {
            candle_core::bail!("bn-relu: backward before forward")
        };
        let (_, c, s) = bcs(x.shape());
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let yv = res.flatten_all()?.to_vec1::<f32>()?;
        let gv = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let gam = gamma.to_vec1::<f32>()?;
        // Per channel: dbeta = Σ g·[y > 0], dgamma = Σ g·[y > 0]·x̂.
        let (mean, invstd) = (&st.mean, &st.invstd);
        let sums = channel_sums(xv.len(), c, s, |j, ci| {
            if yv[j] > 0.0 {
                let g = gv[j] as f64;
                (g, g * ((xv[j] - mean[ci]) * invstd[ci]) as f64)
            } else {
                (0.0, 0.0)
            }
        });
        let train = self.running.is_none();
        let n = st.n as f32;
        let db: Vec<f32> = sums.iter().map(|v| v.0 as f32 / n).collect();
        let dg: Vec<f32> = sums.iter().map(|v| v.1 as f32 / n).collect();
        let mut dx = vec![0f32; xv.len()];
        for_each_out(&mut dx, c, s, |j, ci, o| {
            let g = if yv[j] > 0.0 { gv[j] } else { 0.0 };
            let scale = gam[ci] * invstd[ci];
            *o = if train {
                scale * (g - db[ci] - (xv[j] - mean[ci]) * invstd[ci] * dg[ci])
            } else {
                scale * g
            };
        });
        let dev = x.device();
        let dx = Tensor::from_vec(dx, x.shape(), dev)?;
        let dgamma = Tensor::from_vec(sums.iter().map(|v| v.1 as f32).collect::<Vec<_>>(), c, dev)?;
        let dbeta = Tensor::from_vec(sums.iter().map(|v| v.0 as f32).collect::<Vec<_>>(), c, dev)?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    fn check(shape: &[usize], train: bool) -> Result<()> {
        let dev = Device::Cpu;
        let c = shape[1];
        let cfg = BatchNormConfig {
            eps: 1e-3,
            remove_mean: true,
            affine: true,
            momentum: 0.1,
        };
        let (vm_a, vm_b) = (VarMap::new(), VarMap::new());
        let fused = BatchNormRelu::new(c, cfg, VarBuilder::from_varmap(&vm_a, DType::F32, &dev))?;
        let plain = candle_nn::batch_norm(c, cfg, VarBuilder::from_varmap(&vm_b, DType::F32, &dev))?;
        // Same non-trivial affine parameters and running statistics in both.
        for vm in [&vm_a, &vm_b] {
            let d = vm
                .data()
                .lock()
                .map_err(|_| Error::InvalidArgument("lock".into()))?;
            d["weight"].set(&Tensor::arange(1f32, 1.0 + c as f32, &dev)?.affine(0.5, 0.0)?)?;
            d["bias"].set(&Tensor::arange(0f32, c as f32, &dev)?.affine(0.1, -0.2)?)?;
            d["running_mean"].set(&Tensor::arange(0f32, c as f32, &dev)?.affine(0.05, 0.0)?)?;
            d["running_var"].set(&Tensor::arange(1f32, 1.0 + c as f32, &dev)?)?;
        }
        let n: usize = shape.iter().product();
        let xs: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 101) as f32 / 50.0 - 1.0) * (1.0 + (i % 3) as f32))
            .collect();
        let x = Var::from_tensor(&Tensor::from_vec(xs, shape, &dev)?)?;
        let w: Vec<f32> = (0..n).map(|i| ((i * 13 % 17) as f32 - 8.0) / 8.0).collect();
        let w = Tensor::from_vec(w, shape, &dev)?;
        let ya = fused.forward_t(x.as_tensor(), train)?;
        let yb = plain.forward_t(x.as_tensor(), train)?.relu()?;
        let diff =
            |a: &Tensor, b: &Tensor| -> Result<f32> { Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?) };
        assert!(diff(&ya, &yb)? < 1e-5, "forward");
        let ga = (ya * &w)?.sum_all()?.backward()?;
        let gb = (yb * &w)?.sum_all()?.backward()?;
        assert!(
            diff(
                ga.get(x.as_tensor())
                    .ok_or(Error::InvalidArgument("no grad".into()))?,
                gb.get(x.as_tensor())
                    .ok_or(Error::InvalidArgument("no grad".into()))?
            )? < 1e-4,
            "dx"
        );
        let (da, db) = (
            vm_a.data()
                .lock()
                .map_err(|_| Error::InvalidArgument("lock".into()))?,
            vm_b.data()
                .lock()
                .map_err(|_| Error::InvalidArgument("lock".into()))?,
        );
        for name in ["weight", "bias"] {
            let (a, b) = (ga.get(da[name].as_tensor()), gb.get(db[name].as_tensor()));
            let (Some(a), Some(b)) = (a, b) else {
                panic!("{name}: missing gradient")
            };
            assert!(diff(a, b)? < 1e-3, "{name}");
        }
        for name in ["running_mean", "running_var"] {
            assert!(diff(da[name].as_tensor(), db[name].as_tensor())? < 1e-5, "{name}");
        }
        Ok(())
    }

    #[test]
    fn matches_candle_batch_norm_relu() -> Result<()> {
        for train in [true, false] {
            check(&[2, 3, 5, 7], train)?; // planes
            check(&[3000, 4], train)?; // channel-last rows, more than one row block
        }
        Ok(())
    }
}
