//! The same masked InfoNCE as [`crate::fused`], composed from plain candle ops (the reference the fused op is
//! tested against, and the slow path a reader can check by eye).
//!
//! `l = a·bᵀ/τ`; candidates are kept by adding `−1e9` to the other logits before `log_sum_exp`; the positive
//! term is `Σ (q ⊗ 1) ⊙ pos ⊙ l`. Memory and time are several `[P, P]` passes per term.

use candle_core::{DType, Device, Tensor};

use crate::error::Result;
use crate::fused::{NceSpec, check_features};

fn pair_masks(
    spec: &NceSpec,
    rule: crate::kernel::PairRule,
    dtype: DType,
    dev: &Device,
) -> Result<(Tensor, Tensor)> {
    let r = &spec.regions;
    let p = r.len();
    let mut cand = vec![0f64; p * p];
    let mut pos = vec![0f64; p * p];
    for i in 0..p {
        for k in 0..p {
            let diag = i == k;
            cand[i * p + k] = if diag || rule.cand(r[i], r[k]) { 0.0 } else { -1e9 };
            pos[i * p + k] = if diag || rule.pos(r[i], r[k]) { 1.0 } else { 0.0 };
        }
    }
    let cand = Tensor::from_vec(cand, (p, p), dev)?.to_dtype(dtype)?;
    let pos = Tensor::from_vec(pos, (p, p), dev)?.to_dtype(dtype)?;
    Ok((cand, pos))
}

/// The masked InfoNCE of `spec` between `a` and `b`, from composed candle ops (any device).
pub fn composed_nce(a: &Tensor, b: &Tensor, spec: &NceSpec) -> Result<Tensor> {
    spec.validate()?;
    let p = spec.regions.len();
    check_features(a, b, p)?;
    let (dt, dev) = (a.dtype(), a.device());
    let sim = a.matmul(&b.t()?)?;
    let mut total = Tensor::zeros((), dt, dev)?;
    for term in &spec.terms {
        let (cand, pos) = pair_masks(spec, term.rule, dt, dev)?;
        let l = (&sim * (1.0 / term.tau))?;
        let masked = (&l + &cand)?;
        let c = Tensor::from_vec(term.anchor_weight.clone(), p, dev)?.to_dtype(dt)?;
        let q = Tensor::from_vec(spec.positive_weights(term), p, dev)?.to_dtype(dt)?;
        let pos_l = (&l * &pos)?;
        let lse_row = masked.log_sum_exp(1)?;
        let row = ((&c * &lse_row)?.sum_all()? - (pos_l.sum(1)? * &q)?.sum_all()?)?;
        total = (total + row)?;
        if term.symmetric {
            let lse_col = masked.log_sum_exp(0)?;
            let col = ((&c * &lse_col)?.sum_all()? - (pos_l.sum(0)? * &q)?.sum_all()?)?;
            total = (total + col)?;
        }
    }
    Ok(total)
}
