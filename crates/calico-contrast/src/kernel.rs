//! Row-tiled, multi-threaded CPU kernels of the fused masked InfoNCE, free of candle types.
//!
//! Every contrastive loss of this crate is a weighted sum of *terms* over one similarity matrix
//! `s = a · bᵀ` (`[P, P]`, row `i` = anchor `i` of view a, column `k` = candidate `k` of view b). A term has a
//! [`PairRule`] that says which pairs are candidates (in the denominator) and which are positives, a
//! temperature, and per-point anchor weights `c` and positive weights `q = c / |Pos|` for the row direction
//! (anchors in view a) and optionally for the column direction (anchors in view b). Both relations are
//! symmetric in `(i, k)`, so the column direction reuses the same masks:
//!
//! `loss = Σ_i c_i · lse_{k ∈ Cand(i)}(s_ik / τ) − Σ_i q_i Σ_{k ∈ Pos(i)} s_ik / τ` (+ the same over columns).
//!
//! The diagonal pair `(i, i)` (the same physical point in both views) is always a candidate and a positive.
//! The forward pass makes one masked-max pass and one exp-sum pass per term and direction; the backward makes
//! one pass that writes `∂loss/∂s` row by row, `(c_i softmax_ik − q_i [pos]) / τ` summed over terms and
//! directions. Reductions use 8 independent lanes so that the compiler vectorises them.

use std::ops::{Add, Mul, Sub};

use rayon::prelude::*;

/// Which pairs `(i, k)`, `i != k`, are candidates and positives; the diagonal is always both.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairRule {
    /// PLRC: every point is a candidate; positives are the points of the anchor's region (region id ≥ 0).
    SameRegion,
    /// RAPC: the positive is the same point; points of the anchor's region are removed from the candidates
    /// (semantic-less anchors, id < 0, keep every candidate).
    RegionAware,
    /// InfoNCE: the positive is the same point; every point is a candidate.
    Instance,
}

impl PairRule {
    /// Whether `(i, k)` with `i != k` is a candidate.
    #[inline(always)]
    pub fn cand(self, ri: i32, rk: i32) -> bool {
        match self {
            PairRule::SameRegion | PairRule::Instance => true,
            PairRule::RegionAware => ri < 0 || rk != ri,
        }
    }

    /// Whether `(i, k)` with `i != k` is a positive.
    #[inline(always)]
    pub fn pos(self, ri: i32, rk: i32) -> bool {
        match self {
            PairRule::SameRegion => ri >= 0 && ri == rk,
            PairRule::RegionAware | PairRule::Instance => false,
        }
    }
}

/// The float types the kernels run on (f32 for training, f64 for finite-difference tests).
pub trait Real:
    Copy + Send + Sync + PartialOrd + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + 'static
{
    /// Additive identity.
    const ZERO: Self;
    /// A value whose exponential is (numerically) zero.
    const NEG_BIG: Self;
    /// Conversion from f64.
    fn of(v: f64) -> Self;
    /// Conversion to f64.
    fn f64(self) -> f64;
    /// `e^self` (f32: a branch-free Cephes polynomial, relative error below 2e-7; f64: `f64::exp`).
    fn exp_fast(self) -> Self;
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const NEG_BIG: Self = -1.0e30;
    #[inline(always)]
    fn of(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn exp_fast(self) -> Self {
        exp_f32(self)
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const NEG_BIG: Self = -1.0e300;
    #[inline(always)]
    fn of(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn exp_fast(self) -> Self {
        self.exp()
    }
}

/// Branch-free `e^x` for f32 (Cephes `expf` range reduction and polynomial), written so that loops over it
/// vectorise. Inputs below −87.3 give exactly 0 (never a denormal), inputs above 88.3 are clamped.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
    let under = x < -87.3;
    let xc = if under { -87.3 } else { x };
    let xc = if xc > 88.3 { 88.3 } else { xc };
    let t = xc * LOG2E + ROUND;
    let kf = t - ROUND;
    let r = xc - kf * C1 - kf * C2;
    let r2 = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let p = p * r2 + r + 1.0;
    // The low mantissa bits of t hold k exactly: 2^k built with integer ops only (vectorises, no saturation).
    let bits = t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23;
    let y = p * f32::from_bits(bits);
    if under { 0.0 } else { y }
}

/// The per-term weights the kernels need, in the kernel's float type.
pub struct KernelTerm<T> {
    /// Pair rule of the term.
    pub rule: PairRule,
    /// `1 / τ`.
    pub inv_tau: T,
    /// Row-direction anchor weights `c_i` (0 for points that are no anchor).
    pub c_row: Vec<T>,
    /// Row-direction positive weights `q_i = c_i / |Pos(i)|`.
    pub q_row: Vec<T>,
    /// Column-direction `(c_k, q_k)`, for symmetric terms.
    pub col: Option<(Vec<T>, Vec<T>)>,
}

/// Per-anchor statistics of one direction: `lse` of the scaled candidate logits and the sum of positive
/// similarities (unscaled). Non-anchors get `lse = +inf` and `pos = 0`.
pub struct DirStats {
    /// Log-sum-exp over candidates of `s / τ`, per anchor.
    pub lse: Vec<f64>,
    /// `Σ_{k ∈ Pos(i)} s_ik`, per anchor.
    pub pos_sum: Vec<f64>,
}

pub(crate) const LANES: usize = 8;

/// A pair rule as a type, so that each hot loop is compiled once per rule with the mask test inlined.
pub(crate) trait Rule: Send + Sync + 'static {
    const RULE: PairRule;
    #[inline(always)]
    fn cand(ri: i32, rk: i32) -> bool {
        Self::RULE.cand(ri, rk)
    }
    #[inline(always)]
    fn pos(ri: i32, rk: i32) -> bool {
        Self::RULE.pos(ri, rk)
    }
}

pub(crate) struct SameRegionR;
pub(crate) struct RegionAwareR;
pub(crate) struct InstanceR;
impl Rule for SameRegionR {
    const RULE: PairRule = PairRule::SameRegion;
}
impl Rule for RegionAwareR {
    const RULE: PairRule = PairRule::RegionAware;
}
impl Rule for InstanceR {
    const RULE: PairRule = PairRule::Instance;
}

/// Calls `$f::<T, R>(args)` with the rule type of `$rule`.
macro_rules! with_rule {
    ($rule:expr, $f:ident, $($arg:expr),*) => {
        match $rule {
            PairRule::SameRegion => $f::<_, SameRegionR>($($arg),*),
            PairRule::RegionAware => $f::<_, RegionAwareR>($($arg),*),
            PairRule::Instance => $f::<_, InstanceR>($($arg),*),
        }
    };
}
pub(crate) use with_rule;

#[inline(always)]
pub(crate) fn lane_max<T: Real>(acc: [T; LANES]) -> T {
    let mut m = acc[0];
    for &v in &acc[1..] {
        if v > m {
            m = v;
        }
    }
    m
}

#[inline(always)]
pub(crate) fn lane_sum<T: Real>(acc: [T; LANES]) -> f64 {
    acc.iter().map(|v| v.f64()).sum()
}

/// One lane step of the masked max and positive sum.
#[inline(always)]
fn max_pos_step<T: Real, R: Rule>(ri: i32, rk: i32, v: T, mx: &mut T, ps: &mut T) {
    let c = if R::cand(ri, rk) { v } else { T::NEG_BIG };
    *mx = if c > *mx { c } else { *mx };
    *ps = *ps + if R::pos(ri, rk) { v } else { T::ZERO };
}

/// One lane step of the masked exp-sum.
#[inline(always)]
fn exp_step<T: Real, R: Rule>(ri: i32, rk: i32, v: T, m: T, inv_tau: T, acc: &mut T) {
    let x = if R::cand(ri, rk) {
        (v - m) * inv_tau
    } else {
        T::NEG_BIG
    };
    *acc = *acc + x.exp_fast();
}

/// Whether the AVX2 copies of the hot loops can run (checked once by std, cached).
#[inline]
pub(crate) fn use_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Defines `$name`, which runs the `#[inline(always)]` body `$body` compiled for AVX2 when the CPU has it
/// (the body is inlined into a `#[target_feature(enable = "avx2")]` copy) and for the baseline otherwise.
macro_rules! multiversion {
    (fn $name:ident<$t:ident, $r:ident>($($arg:ident : $ty:ty),*) -> $ret:ty => $body:ident) => {
        fn $name<$t: Real, $r: Rule>($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn avx2<$t: Real, $r: Rule>($($arg: $ty),*) -> $ret {
                    $body::<$t, $r>($($arg),*)
                }
                if use_avx2() {
                    // SAFETY: `avx2` only needs the AVX2 instruction set, which was just detected on this CPU.
                    return unsafe { avx2::<$t, $r>($($arg),*) };
                }
            }
            $body::<$t, $r>($($arg),*)
        }
    };
}
pub(crate) use multiversion;

multiversion!(fn row_stats<T, R>(row: &[T], i: usize, regions: &[i32], inv_tau: T) -> (f64, f64) => row_stats_body);
multiversion!(fn col_block<T, R>(s: &[T], p: usize, k0: usize, regions: &[i32], inv_tau: T) -> Vec<(f64, f64)> => col_block_body);
multiversion!(fn add_term_row_r<T, R>(g: &mut [T], row: &[T], i: usize, regions: &[i32], bt: &BwdTerm<T>) -> () => add_term_row_body);

/// Masked max, exp-sum and positive sum of one anchor row.
#[inline(always)]
fn row_stats_body<T: Real, R: Rule>(row: &[T], i: usize, regions: &[i32], inv_tau: T) -> (f64, f64) {
    let ri = regions[i];
    let n8 = row.len() / LANES * LANES;
    let (mut mx, mut ps) = ([row[i]; LANES], [T::ZERO; LANES]);
    for (cs, rs) in row[..n8]
        .chunks_exact(LANES)
        .zip(regions[..n8].chunks_exact(LANES))
    {
        for j in 0..LANES {
            max_pos_step::<T, R>(ri, rs[j], cs[j], &mut mx[j], &mut ps[j]);
        }
    }
    for k in n8..row.len() {
        max_pos_step::<T, R>(ri, regions[k], row[k], &mut mx[0], &mut ps[0]);
    }
    let m = lane_max(mx);
    let mut acc = [T::ZERO; LANES];
    for (cs, rs) in row[..n8]
        .chunks_exact(LANES)
        .zip(regions[..n8].chunks_exact(LANES))
    {
        for j in 0..LANES {
            exp_step::<T, R>(ri, rs[j], cs[j], m, inv_tau, &mut acc[j]);
        }
    }
    for k in n8..row.len() {
        exp_step::<T, R>(ri, regions[k], row[k], m, inv_tau, &mut acc[0]);
    }
    let mut sum = lane_sum(acc);
    if !R::cand(ri, ri) {
        sum += ((row[i] - m) * inv_tau).exp_fast().f64();
    }
    let mut pos = lane_sum(ps);
    if !R::pos(ri, ri) {
        pos += row[i].f64();
    }
    (m.f64() * inv_tau.f64() + sum.ln(), pos)
}

fn row_pass_r<T: Real, R: Rule>(s: &[T], p: usize, regions: &[i32], inv_tau: T, c: &[T]) -> DirStats {
    let out: Vec<(f64, f64)> = (0..p)
        .into_par_iter()
        .with_min_len(8)
        .map(|i| {
            if c[i].f64() == 0.0 {
                (f64::INFINITY, 0.0)
            } else {
                row_stats::<T, R>(&s[i * p..(i + 1) * p], i, regions, inv_tau)
            }
        })
        .collect();
    let (lse, pos_sum) = out.into_iter().unzip();
    DirStats { lse, pos_sum }
}

/// Row-direction statistics for every anchor with `c[i] != 0` (parallel over rows).
pub fn row_pass<T: Real>(
    s: &[T],
    p: usize,
    regions: &[i32],
    rule: PairRule,
    inv_tau: T,
    c: &[T],
) -> DirStats {
    with_rule!(rule, row_pass_r, s, p, regions, inv_tau, c)
}

const COL_BLOCK: usize = 64;

/// Column-direction statistics of the strip of columns `k0..k0 + 64` (two passes over the strip).
#[inline(always)]
fn col_block_body<T: Real, R: Rule>(
    s: &[T],
    p: usize,
    k0: usize,
    regions: &[i32],
    inv_tau: T,
) -> Vec<(f64, f64)> {
    let w = COL_BLOCK.min(p - k0);
    let rk = &regions[k0..k0 + w];
    let mut mx: Vec<T> = (0..w).map(|j| s[(k0 + j) * p + k0 + j]).collect();
    let mut ps = vec![T::ZERO; w];
    for i in 0..p {
        let ri = regions[i];
        let row = &s[i * p + k0..i * p + k0 + w];
        for (((v, r), m), q) in row.iter().zip(rk).zip(mx.iter_mut()).zip(ps.iter_mut()) {
            max_pos_step::<T, R>(ri, *r, *v, m, q);
        }
    }
    let mut acc = vec![T::ZERO; w];
    for i in 0..p {
        let ri = regions[i];
        let row = &s[i * p + k0..i * p + k0 + w];
        for (((v, r), m), a) in row.iter().zip(rk).zip(&mx).zip(acc.iter_mut()) {
            exp_step::<T, R>(ri, *r, *v, *m, inv_tau, a);
        }
    }
    (0..w)
        .map(|j| {
            let k = k0 + j;
            let diag = s[k * p + k];
            let mut sum = acc[j].f64();
            if !R::cand(rk[j], rk[j]) {
                sum += ((diag - mx[j]) * inv_tau).exp_fast().f64();
            }
            let mut pos = ps[j].f64();
            if !R::pos(rk[j], rk[j]) {
                pos += diag.f64();
            }
            (mx[j].f64() * inv_tau.f64() + sum.ln(), pos)
        })
        .collect()
}

fn col_pass_r<T: Real, R: Rule>(s: &[T], p: usize, regions: &[i32], inv_tau: T, c: &[T]) -> DirStats {
    let blocks: Vec<usize> = (0..p).step_by(COL_BLOCK).collect();
    let out: Vec<(f64, f64)> = blocks
        .into_par_iter()
        .flat_map_iter(|k0| col_block::<T, R>(s, p, k0, regions, inv_tau))
        .collect();
    let (mut lse, mut pos_sum): (Vec<f64>, Vec<f64>) = out.into_iter().unzip();
    for k in 0..p {
        if c[k].f64() == 0.0 {
            lse[k] = f64::INFINITY;
            pos_sum[k] = 0.0;
        }
    }
    DirStats { lse, pos_sum }
}

/// Column-direction statistics for every anchor column with `c[k] != 0` (parallel over column strips).
pub fn col_pass<T: Real>(
    s: &[T],
    p: usize,
    regions: &[i32],
    rule: PairRule,
    inv_tau: T,
    c: &[T],
) -> DirStats {
    with_rule!(rule, col_pass_r, s, p, regions, inv_tau, c)
}

/// The loss contribution of one direction: `Σ c·lse − Σ q·pos/τ`.
pub fn direction_loss<T: Real>(stats: &DirStats, c: &[T], q: &[T], inv_tau: f64) -> f64 {
    let mut total = 0.0;
    for i in 0..c.len() {
        let ci = c[i].f64();
        if ci != 0.0 {
            total += ci * stats.lse[i] - q[i].f64() * stats.pos_sum[i] * inv_tau;
        }
    }
    total
}

/// What the backward needs of one term: its weights pre-multiplied by `scale / τ`, and the forward `lse`s.
pub struct BwdTerm<T> {
    rule: PairRule,
    inv_tau: T,
    c_row: Vec<T>,
    q_row: Vec<T>,
    lse_row: Vec<T>,
    col: Option<(Vec<T>, Vec<T>, Vec<T>)>,
}

impl<T: Real> BwdTerm<T> {
    /// Builds the backward data of `term` from the forward statistics; `scale` is the upstream gradient.
    pub fn new(term: &KernelTerm<T>, lse_row: &[f64], lse_col: Option<&[f64]>, scale: f64) -> Self {
        let f = scale * term.inv_tau.f64();
        let mul = |v: &[T]| v.iter().map(|x| T::of(x.f64() * f)).collect::<Vec<T>>();
        let cast = |v: &[f64]| v.iter().map(|&x| T::of(x)).collect::<Vec<T>>();
        let col = match (&term.col, lse_col) {
            (Some((cc, qc)), Some(lc)) => Some((mul(cc), mul(qc), cast(lc))),
            _ => None,
        };
        BwdTerm {
            rule: term.rule,
            inv_tau: term.inv_tau,
            c_row: mul(&term.c_row),
            q_row: mul(&term.q_row),
            lse_row: cast(lse_row),
            col,
        }
    }
}

/// Row anchor `i` only: adds `c_i softmax_ik − q_i [pos]` (weights pre-scaled) to `g`.
#[inline(always)]
fn bwd_row_only<T: Real, R: Rule>(g: &mut [T], row: &[T], ri: i32, regions: &[i32], w: [T; 4]) {
    let [ci, qi, li, inv_tau] = w;
    for ((gk, v), rk) in g.iter_mut().zip(row).zip(regions) {
        let er = (*v * inv_tau - li).exp_fast();
        let soft = if R::cand(ri, *rk) { ci * er } else { T::ZERO };
        let pw = if R::pos(ri, *rk) { qi } else { T::ZERO };
        *gk = *gk + (soft - pw);
    }
}

/// Column anchors, and row anchor `i` when `row_w` is given: adds both directions' terms to `g`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn bwd_row_col<T: Real, R: Rule>(
    g: &mut [T],
    row: &[T],
    ri: i32,
    regions: &[i32],
    row_w: Option<(T, T, T)>,
    inv_tau: T,
    (cc, qc, lc): (&[T], &[T], &[T]),
) {
    let it = g.iter_mut().zip(row).zip(regions).zip(cc).zip(qc).zip(lc);
    match row_w {
        Some((ci, qi, li)) => {
            for (((((gk, v), rk), c), q), l) in it {
                let x = *v * inv_tau;
                let er = (x - li).exp_fast();
                let ec = (x - *l).exp_fast();
                let soft = if R::cand(ri, *rk) {
                    ci * er + *c * ec
                } else {
                    T::ZERO
                };
                let pw = if R::pos(ri, *rk) { qi + *q } else { T::ZERO };
                *gk = *gk + (soft - pw);
            }
        }
        None => {
            for (((((gk, v), rk), c), q), l) in it {
                let ec = (*v * inv_tau - *l).exp_fast();
                let soft = if R::cand(ri, *rk) { *c * ec } else { T::ZERO };
                let pw = if R::pos(ri, *rk) { *q } else { T::ZERO };
                *gk = *gk + (soft - pw);
            }
        }
    }
}

/// Adds the off-diagonal-rule gradient of one term to row `i` of `∂loss/∂s`.
#[inline(always)]
fn add_term_row_body<T: Real, R: Rule>(g: &mut [T], row: &[T], i: usize, regions: &[i32], bt: &BwdTerm<T>) {
    let ri = regions[i];
    let row_w = (bt.c_row[i].f64() != 0.0).then(|| (bt.c_row[i], bt.q_row[i], bt.lse_row[i]));
    match (&bt.col, row_w) {
        (Some((cc, qc, lc)), rw) => bwd_row_col::<T, R>(g, row, ri, regions, rw, bt.inv_tau, (cc, qc, lc)),
        (None, Some((ci, qi, li))) => bwd_row_only::<T, R>(g, row, ri, regions, [ci, qi, li, bt.inv_tau]),
        (None, None) => {}
    }
}

/// The exact diagonal entry `∂loss/∂s_ii` of one term (the diagonal is always candidate and positive).
fn diag_term<T: Real>(s_ii: T, i: usize, bt: &BwdTerm<T>) -> T {
    let x = s_ii * bt.inv_tau;
    let mut v = T::ZERO;
    if bt.c_row[i].f64() != 0.0 {
        v = v + bt.c_row[i] * (x - bt.lse_row[i]).exp_fast() - bt.q_row[i];
    }
    if let Some((cc, qc, lc)) = &bt.col
        && cc[i].f64() != 0.0
    {
        v = v + cc[i] * (x - lc[i]).exp_fast() - qc[i];
    }
    v
}

/// Overwrites `s` (`[P, P]`, row-major) with `∂loss/∂s`, one parallel pass over rows for every term
/// (each row is copied to a scratch buffer first, so the pass is in place).
pub fn backward_in_place<T: Real>(s: &mut [T], p: usize, regions: &[i32], terms: &[BwdTerm<T>]) {
    s.par_chunks_mut(p).enumerate().with_min_len(4).for_each_init(
        || vec![T::ZERO; p],
        |row, (i, gi)| {
            row.copy_from_slice(gi);
            gi.iter_mut().for_each(|v| *v = T::ZERO);
            let mut d = T::ZERO;
            for bt in terms {
                with_rule!(bt.rule, add_term_row_r, gi, row, i, regions, bt);
                d = d + diag_term(row[i], i, bt);
            }
            gi[i] = d;
        },
    );
}

/// `A · Bᵀ` for row-major `a`, `b` (`[P, D]` each) into `out` (`[P, P]`), with the multi-threaded `gemm` crate.
pub fn gemm_abt<T: Real>(a: &[T], b: &[T], p: usize, d: usize, out: &mut [T]) -> Result<(), String> {
    if a.len() != p * d || b.len() != p * d || out.len() != p * p {
        return Err(format!(
            "gemm_abt: lengths {} {} {} do not match p = {p}, d = {d}",
            a.len(),
            b.len(),
            out.len()
        ));
    }
    if p == 0 {
        return Ok(());
    }
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    let (pi, di) = (p as isize, d as isize);
    // SAFETY: the three slices were checked above to hold exactly p·d, p·d and p·p elements, and the strides
    // below address only inside them: out[i][j] at i·p + j, a[i][k] at i·d + k, bᵀ[k][j] = b[j][k] at j·d + k.
    unsafe {
        gemm::gemm(
            p,
            p,
            d,
            out.as_mut_ptr(),
            1,
            pi,
            false,
            a.as_ptr(),
            1,
            di,
            b.as_ptr(),
            di,
            1,
            T::ZERO,
            T::of(1.0),
            false,
            false,
            false,
            par,
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_f32_matches_std_to_2e7_relative() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let rel = ((exp_f32(x) as f64 - (x as f64).exp()) / (x as f64).exp()).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 2e-7, "worst relative error {worst}");
        assert!(exp_f32(-1.0e30) < 2e-38);
        assert!(exp_f32(f32::NEG_INFINITY) < 2e-38);
    }

    #[test]
    fn region_aware_excludes_same_region_but_not_self() {
        let r = PairRule::RegionAware;
        assert!(!r.cand(3, 3));
        assert!(r.cand(3, 4));
        assert!(r.cand(-1, -1));
        assert!(PairRule::SameRegion.pos(2, 2));
        assert!(!PairRule::SameRegion.pos(-1, -1));
    }
}
