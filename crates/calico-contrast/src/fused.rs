//! The fused masked InfoNCE as a candle [`CustomOp2`] on the two feature matrices, with its own backward.
//!
//! Forward: `s = a · bᵀ` with the multi-threaded `gemm` crate (the GEMM candle uses) into a buffer the op
//! owns, then the statistics pass: the single-exp pass of `crate::fast` when the feature norms bound the
//! logits (always for L2-normalised features and τ ≥ 0.025), otherwise the exact two-pass kernels of
//! [`crate::kernel`]. The log-sum-exps and `s` are cached in the op. Backward: one parallel pass overwrites
//! the cached `s` with `∂loss/∂s` (no second P x P allocation) and two candle GEMMs give
//! `∂loss/∂a = g · b` and `∂loss/∂b = gᵀ · a` (only for tracked inputs). [`masked_nce`] runs it where
//! [`calico_ops::use_fused`] holds (CPU tensors of dtype f32 or f64, the default `fused` mode) and its generic
//! twin [`crate::composed_nce`] everywhere else.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Shape, Tensor, WithDType};

use crate::error::{Error, Result};
use crate::fast::{self, FastBwdTerm};
use crate::kernel::{self, BwdTerm, DirStats, KernelTerm, PairRule, Real};

/// One term of a masked InfoNCE: a pair rule, a temperature and per-point anchor weights.
#[derive(Debug, Clone)]
pub struct NceTerm {
    /// Candidates and positives.
    pub rule: PairRule,
    /// Temperature τ.
    pub tau: f64,
    /// Anchor weight `c_i` of every point (0 = not an anchor); the loss of anchor `i` is multiplied by it.
    pub anchor_weight: Vec<f64>,
    /// Whether the points of view b are anchors too (against view a), with the same weights.
    pub symmetric: bool,
}

/// A full masked InfoNCE: the region id of every point (−1 = semantic-less) and the terms to sum.
#[derive(Debug, Clone)]
pub struct NceSpec {
    /// Region id per point, shared by both views (the same point indices).
    pub regions: Vec<i32>,
    /// Terms, summed.
    pub terms: Vec<NceTerm>,
}

impl NceSpec {
    /// Checks the lengths, temperatures and weights.
    pub fn validate(&self) -> Result<()> {
        let p = self.regions.len();
        for t in &self.terms {
            if t.anchor_weight.len() != p {
                return Err(Error::ShapeMismatch {
                    what: "nce term anchor weights",
                    expected: p.to_string(),
                    got: t.anchor_weight.len().to_string(),
                });
            }
            if !(t.tau.is_finite() && t.tau > 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "temperature must be positive, got {}",
                    t.tau
                )));
            }
            if t.anchor_weight.iter().any(|w| !w.is_finite()) {
                return Err(Error::InvalidArgument("non-finite anchor weight".into()));
            }
        }
        Ok(())
    }

    /// The positive weights `q_i = c_i / |Pos(i)|` of a term.
    pub fn positive_weights(&self, term: &NceTerm) -> Vec<f64> {
        let counts = match term.rule {
            PairRule::SameRegion => {
                let mut m: HashMap<i32, usize> = HashMap::new();
                for &r in self.regions.iter().filter(|&&r| r >= 0) {
                    *m.entry(r).or_default() += 1;
                }
                self.regions
                    .iter()
                    .map(|r| m.get(r).copied().unwrap_or(1))
                    .collect::<Vec<_>>()
            }
            PairRule::RegionAware | PairRule::Instance => vec![1; self.regions.len()],
        };
        term.anchor_weight
            .iter()
            .zip(counts)
            .map(|(c, n)| c / n as f64)
            .collect()
    }

    fn kernel_terms<T: Real>(&self) -> Vec<KernelTerm<T>> {
        self.terms
            .iter()
            .map(|t| {
                let c: Vec<T> = t.anchor_weight.iter().map(|&v| T::of(v)).collect();
                let q: Vec<T> = self.positive_weights(t).into_iter().map(T::of).collect();
                let col = t.symmetric.then(|| (c.clone(), q.clone()));
                KernelTerm {
                    rule: t.rule,
                    inv_tau: T::of(1.0 / t.tau),
                    c_row: c,
                    q_row: q,
                    col,
                }
            })
            .collect()
    }
}

/// The similarity matrix kept from the forward; the backward overwrites it with `∂L/∂s`.
enum SimBuf {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

/// The float types the fused op runs on, with their [`SimBuf`] variant.
trait FusedFloat: Real + WithDType {
    fn wrap(v: Vec<Self>) -> SimBuf;
    fn unwrap(b: SimBuf) -> Option<Vec<Self>>;
}

impl FusedFloat for f32 {
    fn wrap(v: Vec<Self>) -> SimBuf {
        SimBuf::F32(v)
    }
    fn unwrap(b: SimBuf) -> Option<Vec<Self>> {
        if let SimBuf::F32(v) = b { Some(v) } else { None }
    }
}

impl FusedFloat for f64 {
    fn wrap(v: Vec<Self>) -> SimBuf {
        SimBuf::F64(v)
    }
    fn unwrap(b: SimBuf) -> Option<Vec<Self>> {
        if let SimBuf::F64(v) = b { Some(v) } else { None }
    }
}

struct Cache {
    s: SimBuf,
    lse: Vec<(Vec<f64>, Option<Vec<f64>>)>,
    /// Per-term shifts σ when the single-exp fast path was taken.
    fast_sigma: Option<Vec<f64>>,
}

/// The largest row L2 norm of a `[P, D]` row-major matrix.
fn max_row_norm<T: Real>(x: &[T], d: usize) -> f64 {
    x.chunks(d.max(1))
        .map(|r| r.iter().map(|v| v.f64() * v.f64()).sum::<f64>())
        .fold(0.0, f64::max)
        .sqrt()
}

/// The fused op; build a fresh one per call (it caches the forward statistics for its backward).
struct FusedNceOp {
    spec: Arc<NceSpec>,
    grad_a: bool,
    grad_b: bool,
    cache: Mutex<Option<Cache>>,
}

fn contiguous_slice<'a, T: WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a [T]> {
    let data = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("fused_nce: {what} must be contiguous"),
    }
}

impl FusedNceOp {
    fn forward<T: FusedFloat>(
        &self,
        a: &[T],
        la: &Layout,
        b: &[T],
        lb: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (pa, d) = la.shape().dims2()?;
        let (pb, db) = lb.shape().dims2()?;
        let p = self.spec.regions.len();
        if pa != p || pb != p || d != db {
            candle_core::bail!(
                "fused_nce: features {:?} and {:?} do not match {p} regions",
                la.dims(),
                lb.dims()
            );
        }
        let mut s = vec![T::ZERO; p * p];
        kernel::gemm_abt(a, b, p, d, &mut s).map_err(candle_core::Error::Msg)?;
        let terms = self.spec.kernel_terms::<T>();
        let (loss, lse, fast_sigma) = {
            let sv = &s[..];
            let regions = &self.spec.regions;
            let bound = max_row_norm(a, d) * max_row_norm(b, d);
            let sigma: Vec<f64> = terms.iter().map(|t| bound * t.inv_tau.f64()).collect();
            let fast_ok = sigma.iter().all(|&sg| 2.0 * sg <= fast::max_two_sigma::<T>());
            let stats: Vec<(DirStats, Option<DirStats>)> = if fast_ok {
                let sig_t: Vec<T> = sigma.iter().map(|&v| T::of(v)).collect();
                fast::forward(sv, p, regions, &terms, &sig_t)
            } else {
                terms
                    .iter()
                    .map(|t| {
                        let row = kernel::row_pass(sv, p, regions, t.rule, t.inv_tau, &t.c_row);
                        let col = t
                            .col
                            .as_ref()
                            .map(|(cc, _)| kernel::col_pass(sv, p, regions, t.rule, t.inv_tau, cc));
                        (row, col)
                    })
                    .collect()
            };
            let mut loss = 0.0;
            let mut lse = Vec::with_capacity(terms.len());
            for (t, (row, col)) in terms.iter().zip(stats) {
                let inv = t.inv_tau.f64();
                loss += kernel::direction_loss(&row, &t.c_row, &t.q_row, inv);
                if let (Some((cc, qc)), Some(col)) = (&t.col, &col) {
                    loss += kernel::direction_loss(col, cc, qc, inv);
                }
                lse.push((row.lse, col.map(|c| c.lse)));
            }
            (loss, lse, fast_ok.then_some(sigma))
        };
        if self.grad_a || self.grad_b {
            let mut cache = self
                .cache
                .lock()
                .map_err(|_| candle_core::Error::Msg("fused_nce: poisoned".into()))?;
            *cache = Some(Cache {
                s: T::wrap(s),
                lse,
                fast_sigma,
            });
        }
        let out = T::to_cpu_storage(&[T::of(loss)]);
        Ok((out, Shape::from(())))
    }

    fn backward<T: FusedFloat>(&self, a: &Tensor, b: &Tensor, grad: &Tensor) -> BwdResult {
        let scale = grad
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?
            .first()
            .copied()
            .unwrap_or(0.0);
        let cache = self
            .cache
            .lock()
            .map_err(|_| candle_core::Error::Msg("fused_nce: poisoned".into()))?
            .take()
            .ok_or_else(|| {
                candle_core::Error::Msg("fused_nce: backward called twice or without forward".into())
            })?;
        let terms = self.spec.kernel_terms::<T>();
        let p = self.spec.regions.len();
        let Cache { s, lse, fast_sigma } = cache;
        let mut g =
            T::unwrap(s).ok_or_else(|| candle_core::Error::Msg("fused_nce: cached dtype differs".into()))?;
        let regions = &self.spec.regions;
        match &fast_sigma {
            Some(sigma) => {
                let bt: Vec<FastBwdTerm<T>> = terms
                    .iter()
                    .zip(&lse)
                    .zip(sigma)
                    .map(|((t, (lr, lc)), &sg)| FastBwdTerm::new(t, T::of(sg), lr, lc.as_deref(), scale))
                    .collect();
                fast::backward_in_place(&mut g, p, regions, &bt);
            }
            None => {
                let bt: Vec<BwdTerm<T>> = terms
                    .iter()
                    .zip(&lse)
                    .map(|(t, (lr, lc))| BwdTerm::new(t, lr, lc.as_deref(), scale))
                    .collect();
                kernel::backward_in_place(&mut g, p, regions, &bt);
            }
        }
        let g = Tensor::from_vec(g, (p, p), &Device::Cpu)?;
        let ga = if self.grad_a {
            Some(g.matmul(&b.detach())?)
        } else {
            None
        };
        let gb = if self.grad_b {
            Some(g.t()?.matmul(&a.detach())?)
        } else {
            None
        };
        Ok((ga, gb))
    }
}

type BwdResult = candle_core::Result<(Option<Tensor>, Option<Tensor>)>;

impl CustomOp2 for FusedNceOp {
    fn name(&self) -> &'static str {
        "fused-masked-nce"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                let a = contiguous_slice::<f32>(s1, l1, "a")?;
                let b = contiguous_slice::<f32>(s2, l2, "b")?;
                self.forward(a, l1, b, l2)
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                let a = contiguous_slice::<f64>(s1, l1, "a")?;
                let b = contiguous_slice::<f64>(s2, l2, "b")?;
                self.forward(a, l1, b, l2)
            }
            _ => candle_core::bail!("fused_nce: features must both be f32 or both f64"),
        }
    }

    fn bwd(&self, a: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> BwdResult {
        match a.dtype() {
            DType::F32 => self.backward::<f32>(a, b, grad),
            DType::F64 => self.backward::<f64>(a, b, grad),
            dt => candle_core::bail!("fused_nce: unsupported dtype {dt:?}"),
        }
    }
}

/// The masked InfoNCE of `spec` between features `a` and `b` (`[P, D]` each, f32 or f64, any device).
///
/// Where [`calico_ops::use_fused`] holds, the fused op of this module; everywhere else (a GPU,
/// `CALICO_OPS=generic`) its generic twin [`crate::composed_nce`]. Returns a scalar tensor; gradients flow
/// to whichever of `a`, `b` is tracked.
pub fn masked_nce(a: &Tensor, b: &Tensor, spec: NceSpec) -> Result<Tensor> {
    spec.validate()?;
    check_features(a, b, spec.regions.len())?;
    if !(calico_ops::use_fused(a) && matches!(a.dtype(), DType::F32 | DType::F64)) {
        return crate::composed::composed_nce(a, b, &spec);
    }
    let op = FusedNceOp {
        spec: Arc::new(spec),
        grad_a: a.track_op(),
        grad_b: b.track_op(),
        cache: Mutex::new(None),
    };
    Ok(a.contiguous()?.apply_op2(&b.contiguous()?, op)?)
}

/// Checks that `a` and `b` are `[P, D]` with the same `D` and dtype.
pub(crate) fn check_features(a: &Tensor, b: &Tensor, p: usize) -> Result<()> {
    let (pa, da) = a.dims2()?;
    let (pb, db) = b.dims2()?;
    if pa != p || pb != p || da != db {
        return Err(Error::ShapeMismatch {
            what: "point features",
            expected: format!("[{p}, D] twice"),
            got: format!("{:?} and {:?}", a.dims(), b.dims()),
        });
    }
    if a.dtype() != b.dtype() {
        return Err(Error::DTypeMismatch {
            what: "point features of view b",
            expected: a.dtype(),
            got: b.dtype(),
        });
    }
    Ok(())
}
