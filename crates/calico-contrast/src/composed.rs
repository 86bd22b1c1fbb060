//! The same masked InfoNCE as [`crate::fused`], composed from plain candle ops: the generic twin that runs on
//! every device (and with `CALICO_OPS=generic`), and the reference the fused op is tested against.
//!
//! `l = a·bᵀ/τ`; candidates are kept by adding `−1e9` to the other logits before `log_sum_exp`; the positive
//! term is `Σ (q ⊗ 1) ⊙ pos ⊙ l`. The pair masks are built on the features' device from the region ids
//! (`eq`, `ge` and broadcast arithmetic), so only `P` ids and weights travel to the device, never a `P x P`
//! mask. Memory and time are several `[P, P]` passes per term.

use candle_core::{DType, Device, Tensor};

use crate::error::Result;
use crate::fused::{NceSpec, check_features};
use crate::kernel::PairRule;

/// The per-pair masks of one pair rule, as 0/1 tensors of the features' dtype.
struct PairMasks {
    /// `[P, P]`: 1 on the diagonal.
    eye: Tensor,
    /// `[P, P]`: 1 where the two points share a region id.
    same: Tensor,
    /// `[P, 1]`: 1 where the anchor is semantic-rich (region id ≥ 0).
    rich: Tensor,
}

impl PairMasks {
    fn new(regions: &[i32], dtype: DType, dev: &Device) -> Result<Self> {
        let p = regions.len();
        let ids = Tensor::from_vec(regions.iter().map(|&r| r as i64).collect::<Vec<_>>(), p, dev)?;
        let (ri, rk) = (ids.reshape((p, 1))?, ids.reshape((1, p))?);
        Ok(PairMasks {
            eye: Tensor::eye(p, dtype, dev)?,
            same: ri.broadcast_eq(&rk)?.to_dtype(dtype)?,
            rich: ri.ge(0i64)?.to_dtype(dtype)?,
        })
    }

    /// `(candidate bias, positives)`: the bias is 0 on candidates and −1e9 elsewhere (`None`: every pair
    /// is a candidate); positives are 0/1. The diagonal is always both.
    fn of(&self, rule: PairRule) -> Result<(Option<Tensor>, Tensor)> {
        match rule {
            PairRule::SameRegion => {
                let pos = self.same.broadcast_mul(&self.rich)?.maximum(&self.eye)?;
                Ok((None, pos))
            }
            PairRule::RegionAware => {
                // Candidate: the diagonal, any pair of a semantic-less anchor, or a pair across regions.
                let other = (1.0 - &self.same)?.broadcast_maximum(&(1.0 - &self.rich)?)?;
                let cand = other.maximum(&self.eye)?;
                Ok((Some(((cand - 1.0)? * 1e9)?), self.eye.clone()))
            }
            PairRule::Instance => Ok((None, self.eye.clone())),
        }
    }
}

/// The masked InfoNCE of `spec` between `a` and `b`, from composed candle ops (any device).
pub fn composed_nce(a: &Tensor, b: &Tensor, spec: &NceSpec) -> Result<Tensor> {
    spec.validate()?;
    let p = spec.regions.len();
    check_features(a, b, p)?;
    let (dt, dev) = (a.dtype(), a.device());
    let masks = PairMasks::new(&spec.regions, dt, dev)?;
    let sim = a.matmul(&b.t()?)?;
    let mut total = Tensor::zeros((), dt, dev)?;
    for term in &spec.terms {
        let (cand, pos) = masks.of(term.rule)?;
        let l = (&sim * (1.0 / term.tau))?;
        let masked = match &cand {
            Some(bias) => (&l + bias)?,
            None => l.clone(),
        };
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
