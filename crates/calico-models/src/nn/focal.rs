//! Sigmoid focal and Gaussian focal losses as one CPU custom op each way (forward: per-group sums;
//! backward: the logits gradient), instead of ~15 element-wise candle ops forward and ~30 backward.
//!
//! The losses (see `heads::losses` for the definitions and the composed reference versions) are
//! element-wise terms summed per group: the input is viewed as `(b, k, m)` and the op returns the
//! `k` sums over `b` and `m` (one per class for the map head; `k = 1` for a plain sum). Sums are f64
//! partials over fixed pieces of `PIECE` elements, combined in piece order, so the result does not
//! depend on the thread count; it differs from candle's f32 `sum_all` at rounding level.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Elements per work piece.
const PIECE: usize = 8192;

/// Which focal loss.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum FocalKind {
    /// `-[t·α⁺·(1-p)^γ·log p + (1-t)·α⁻·p^γ·log(1-p)]`.
    Sigmoid {
        /// Focusing exponent γ.
        gamma: f32,
        /// Weight of the positive term α⁺.
        a_pos: f32,
        /// Weight of the negative term α⁻.
        a_neg: f32,
    },
    /// CenterNet's `-[pos·(1-p)²·log p + (1-t)⁴·p²·log(1-p)]`, `p` clamped to `[1e-4, 1 - 1e-4]`.
    Gaussian,
}

/// `log(1 + exp(-|x|))`.
#[inline]
fn tail(x: f32) -> f32 {
    (-x.abs()).exp().ln_1p()
}

impl FocalKind {
    /// Loss term and its derivative by the logit, at logit `x` and target `t`.
    #[inline]
    fn term(self, x: f32, t: f32) -> (f32, f32) {
        match self {
            FocalKind::Sigmoid { gamma, a_pos, a_neg } => {
                let p = 1.0 / (1.0 + (-x).exp());
                let q = 1.0 - p;
                let tl = tail(x);
                let log_p = -((-x).max(0.0) + tl);
                let log_q = -(x.max(0.0) + tl);
                let (qg, pg) = (q.powf(gamma), p.powf(gamma));
                let pos = t * a_pos;
                let neg = (1.0 - t) * a_neg;
                let loss = -(pos * qg * log_p + neg * pg * log_q);
                // d/dx (1-p)^γ log p = (1-p)^γ (1 - p - γ p log p); d/dx p^γ log(1-p) = p^γ (γ (1-p) log(1-p) - p).
                let grad = -(pos * qg * (q - gamma * p * log_p) + neg * pg * (gamma * q * log_q - p));
                (loss, grad)
            }
            FocalKind::Gaussian => {
                const LO: f32 = 1e-4;
                const HI: f32 = 1.0 - 1e-4;
                let s = 1.0 / (1.0 + (-x).exp());
                let p = s.clamp(LO, HI);
                let q = 1.0 - p;
                let pos = if t >= 1.0 - 1e-6 { 1.0 } else { 0.0 };
                let nw = (1.0 - t).powi(4);
                let (log_p, log_q) = (p.ln(), q.ln());
                let loss = -(pos * q * q * log_p + nw * p * p * log_q);
                // dL/dp, then dp/dx = p (1-p) inside the clamp range, 0 outside.
                let dp = -(pos * (q * q / p - 2.0 * q * log_p) + nw * (2.0 * p * log_q - p * p / q));
                let grad = if s > LO && s < HI { dp * p * q } else { 0.0 };
                (loss, grad)
            }
        }
    }
}

/// `(logits, target)`, both `(b, k, m)` -> the `k` group sums of the loss (each group: `b·m` terms).
#[derive(Debug, Clone)]
pub(crate) struct FocalLoss {
    pub(crate) kind: FocalKind,
    pub(crate) groups: usize,
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("focal loss: {what} must be contiguous f32"),
    }
}

/// `(runs = b·k, m)` of the `(b, k, m)` operands, checked.
fn view(l1: &Layout, l2: &Layout, k: usize) -> candle_core::Result<(usize, usize)> {
    let (b, k1, m) = l1.shape().dims3()?;
    if l1.shape() != l2.shape() || k1 != k || m == 0 {
        candle_core::bail!(
            "focal loss: logits {:?}, target {:?}, {k} groups",
            l1.shape(),
            l2.shape()
        );
    }
    Ok((b * k, m))
}

impl CustomOp2 for FocalLoss {
    fn name(&self) -> &'static str {
        "calico-focal-loss"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, t) = (
            contiguous_f32(s1, l1, "logits")?,
            contiguous_f32(s2, l2, "target")?,
        );
        let k = self.groups;
        let (runs, m) = view(l1, l2, k)?;
        // Pieces never straddle a run: each run of `m` elements is cut at multiples of PIECE.
        let pieces = m.div_ceil(PIECE);
        let partial: Vec<f64> = (0..runs * pieces)
            .into_par_iter()
            .map(|p| {
                let (run, piece) = (p / pieces, p % pieces);
                let lo = run * m + piece * PIECE;
                let hi = (run * m + m).min(lo + PIECE);
                x[lo..hi]
                    .iter()
                    .zip(&t[lo..hi])
                    .map(|(&x, &t)| self.kind.term(x, t).0 as f64)
                    .sum()
            })
            .collect();
        let mut sums = vec![0f64; k];
        for (p, v) in partial.iter().enumerate() {
            sums[(p / pieces) % k] += v;
        }
        let out: Vec<f32> = sums.iter().map(|&v| v as f32).collect();
        Ok((CpuStorage::F32(out), Shape::from(k)))
    }

    fn bwd(
        &self,
        logits: &Tensor,
        target: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let scale = grad.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?;
        let op = FocalGrad {
            loss: self.clone(),
            scale,
        };
        Ok((Some(logits.apply_op2_no_bwd(target, &op)?), None))
    }
}

/// `(logits, target)` -> `scale[group] · dL/dlogit`, element-wise.
struct FocalGrad {
    loss: FocalLoss,
    scale: Vec<f32>,
}

impl FocalGrad {
    #[inline]
    fn kind_term_grad(&self, x: f32, t: f32) -> f32 {
        self.loss.kind.term(x, t).1
    }
}

impl CustomOp2 for FocalGrad {
    fn name(&self) -> &'static str {
        "calico-focal-loss-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, t) = (
            contiguous_f32(s1, l1, "logits")?,
            contiguous_f32(s2, l2, "target")?,
        );
        let k = self.loss.groups;
        let (_, m) = view(l1, l2, k)?;
        if self.scale.len() != k {
            candle_core::bail!(
                "focal loss backward: {} upstream gradients for {k} groups",
                self.scale.len()
            );
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(m)
            .zip(x.par_chunks(m).zip(t.par_chunks(m)))
            .enumerate()
            .for_each(|(run, (o, (x, t)))| {
                let s = self.scale[run % k];
                for ((o, &x), &t) in o.iter_mut().zip(x).zip(t) {
                    *o = s * self.kind_term_grad(x, t);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}
