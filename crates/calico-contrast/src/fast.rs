//! The single-exp fast path of the fused InfoNCE, used when the feature norms bound the logits.
//!
//! With `σ = max‖a‖ · max‖b‖ / τ`, every logit satisfies `|s_ik/τ| ≤ σ`, so `e_ik = exp(s_ik/τ − σ)` never
//! overflows, and when `2σ ≤ 80` the largest candidate of every row and column (at least the diagonal,
//! `≥ −σ`) stays far above f32 underflow. One shared shift then serves both directions: the forward computes
//! `e` once per element (per distinct τ) and accumulates row sums, column sums and positive sums in a single
//! pass over `s`; the backward recomputes `e` once and writes
//! `∂L/∂s_ik = cand·e_ik·(A_i + B_k) − pos·(Q_i + Q'_k)` with per-row `A_i = c_i e^{σ − lse_i}/τ` and per-column
//! `B_k = c'_k e^{σ − lse'_k}/τ`. L2-normalised features with τ ≥ 0.025 always take this path; anything else
//! falls back to the exact two-pass kernels of [`crate::kernel`].

use rayon::prelude::*;

use crate::kernel::{
    DirStats, InstanceR, KernelTerm, LANES, PairRule, Real, RegionAwareR, Rule, SameRegionR, lane_sum,
    multiversion, use_avx2, with_rule,
};

/// The largest `2σ` (in units of the exponent) for which the fast path is exact enough in `T`.
pub fn max_two_sigma<T: Real>() -> f64 {
    if std::mem::size_of::<T>() == 4 {
        80.0
    } else {
        600.0
    }
}

#[inline(always)]
fn exp_fill_body<T: Real>(e: &mut [T], row: &[T], inv_tau: T, sigma: T) {
    for (o, v) in e.iter_mut().zip(row) {
        *o = (*v * inv_tau - sigma).exp_fast();
    }
}

/// `e[k] = exp(row[k]/τ − σ)`, AVX2 when available.
fn exp_fill<T: Real>(e: &mut [T], row: &[T], inv_tau: T, sigma: T) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn avx2<T: Real>(e: &mut [T], row: &[T], inv_tau: T, sigma: T) {
            exp_fill_body(e, row, inv_tau, sigma)
        }
        if use_avx2() {
            // SAFETY: `avx2` only needs the AVX2 instruction set, which was just detected on this CPU.
            return unsafe { avx2(e, row, inv_tau, sigma) };
        }
    }
    exp_fill_body(e, row, inv_tau, sigma)
}

/// Column accumulators of one term for one block of rows.
struct ColAcc<T> {
    sum: Vec<T>,
    pos: Vec<T>,
}

/// Row `i`: the masked row sums, and (if `col` is given) the column sums and positive sums.
#[inline(always)]
fn accumulate_body<T: Real, R: Rule>(
    e: &[T],
    row: &[T],
    ri: i32,
    regions: &[i32],
    col: Option<&mut ColAcc<T>>,
) -> (f64, f64) {
    let n8 = row.len() / LANES * LANES;
    let (mut rs, mut rp) = ([T::ZERO; LANES], [T::ZERO; LANES]);
    match col {
        Some(acc) => {
            let it = e[..n8]
                .chunks_exact(LANES)
                .zip(row[..n8].chunks_exact(LANES))
                .zip(regions[..n8].chunks_exact(LANES))
                .zip(acc.sum[..n8].chunks_exact_mut(LANES))
                .zip(acc.pos[..n8].chunks_exact_mut(LANES));
            for ((((ec, sc), rc), cs), cp) in it {
                for j in 0..LANES {
                    let ce = if R::cand(ri, rc[j]) { ec[j] } else { T::ZERO };
                    let ps = if R::pos(ri, rc[j]) { sc[j] } else { T::ZERO };
                    rs[j] = rs[j] + ce;
                    rp[j] = rp[j] + ps;
                    cs[j] = cs[j] + ce;
                    cp[j] = cp[j] + ps;
                }
            }
            for k in n8..row.len() {
                let ce = if R::cand(ri, regions[k]) { e[k] } else { T::ZERO };
                let ps = if R::pos(ri, regions[k]) { row[k] } else { T::ZERO };
                rs[0] = rs[0] + ce;
                rp[0] = rp[0] + ps;
                acc.sum[k] = acc.sum[k] + ce;
                acc.pos[k] = acc.pos[k] + ps;
            }
        }
        None => {
            let it = e[..n8]
                .chunks_exact(LANES)
                .zip(row[..n8].chunks_exact(LANES))
                .zip(regions[..n8].chunks_exact(LANES));
            for ((ec, sc), rc) in it {
                for j in 0..LANES {
                    rs[j] = rs[j] + if R::cand(ri, rc[j]) { ec[j] } else { T::ZERO };
                    rp[j] = rp[j] + if R::pos(ri, rc[j]) { sc[j] } else { T::ZERO };
                }
            }
            for k in n8..row.len() {
                rs[0] = rs[0] + if R::cand(ri, regions[k]) { e[k] } else { T::ZERO };
                rp[0] = rp[0] + if R::pos(ri, regions[k]) { row[k] } else { T::ZERO };
            }
        }
    }
    (lane_sum(rs), lane_sum(rp))
}

multiversion!(fn accumulate<T, R>(e: &[T], row: &[T], ri: i32, regions: &[i32], col: Option<&mut ColAcc<T>>) -> (f64, f64) => accumulate_body);

const ROW_BLOCK: usize = 64;

/// Row sums `(sum e, pos)` per term and row of the block, and per-term column accumulators.
type BlockOut<T> = (Vec<Vec<(f64, f64)>>, Vec<Option<ColAcc<T>>>);

fn forward_block<T: Real>(
    s: &[T],
    p: usize,
    regions: &[i32],
    terms: &[KernelTerm<T>],
    sigma: &[T],
    i0: usize,
) -> BlockOut<T> {
    let i1 = (i0 + ROW_BLOCK).min(p);
    let mut e = vec![T::ZERO; p];
    let mut cols: Vec<Option<ColAcc<T>>> = terms
        .iter()
        .map(|t| {
            t.col.as_ref().map(|_| ColAcc {
                sum: vec![T::ZERO; p],
                pos: vec![T::ZERO; p],
            })
        })
        .collect();
    let mut rows = vec![Vec::with_capacity(i1 - i0); terms.len()];
    for i in i0..i1 {
        let row = &s[i * p..(i + 1) * p];
        let ri = regions[i];
        let mut filled: Option<(f64, f64)> = None;
        for (t, term) in terms.iter().enumerate() {
            let key = (term.inv_tau.f64(), sigma[t].f64());
            if filled != Some(key) {
                exp_fill(&mut e, row, term.inv_tau, sigma[t]);
                filled = Some(key);
            }
            let col = cols[t].as_mut();
            let (mut sum, mut pos) = with_rule!(term.rule, accumulate, &e, row, ri, regions, col);
            // The diagonal is always a candidate and a positive.
            let (dc, dp) = diag_fix(term.rule, ri);
            if dc {
                sum += e[i].f64();
            }
            if dp {
                pos += row[i].f64();
            }
            if let Some(acc) = cols[t].as_mut() {
                if dc {
                    acc.sum[i] = acc.sum[i] + e[i];
                }
                if dp {
                    acc.pos[i] = acc.pos[i] + row[i];
                }
            }
            rows[t].push((sum, pos));
        }
    }
    (rows, cols)
}

/// Whether the off-diagonal rule misses the diagonal as candidate / positive (so it must be added).
fn diag_fix(rule: PairRule, ri: i32) -> (bool, bool) {
    (!rule.cand(ri, ri), !rule.pos(ri, ri))
}

/// Forward statistics of every term (rows, and columns for symmetric terms) in one pass over `s`.
pub fn forward<T: Real>(
    s: &[T],
    p: usize,
    regions: &[i32],
    terms: &[KernelTerm<T>],
    sigma: &[T],
) -> Vec<(DirStats, Option<DirStats>)> {
    let blocks: Vec<usize> = (0..p).step_by(ROW_BLOCK).collect();
    let outs: Vec<BlockOut<T>> = blocks
        .par_iter()
        .map(|&i0| forward_block(s, p, regions, terms, sigma, i0))
        .collect();
    let mut res = Vec::with_capacity(terms.len());
    for (t, term) in terms.iter().enumerate() {
        let sg = sigma[t].f64();
        let lse_of = |sum: f64, c: T| {
            if c.f64() == 0.0 {
                f64::INFINITY
            } else {
                sg + sum.ln()
            }
        };
        let mut lse = Vec::with_capacity(p);
        let mut pos_sum = Vec::with_capacity(p);
        for (rows, _) in &outs {
            for &(sum, pos) in &rows[t] {
                let i = lse.len();
                lse.push(lse_of(sum, term.c_row[i]));
                pos_sum.push(pos);
            }
        }
        let col = term.col.as_ref().map(|(cc, _)| {
            let (mut sum, mut pos) = (vec![0f64; p], vec![0f64; p]);
            for (_, cols) in &outs {
                if let Some(acc) = &cols[t] {
                    for k in 0..p {
                        sum[k] += acc.sum[k].f64();
                        pos[k] += acc.pos[k].f64();
                    }
                }
            }
            let lse = (0..p).map(|k| lse_of(sum[k], cc[k])).collect();
            DirStats { lse, pos_sum: pos }
        });
        res.push((DirStats { lse, pos_sum }, col));
    }
    res
}

/// Backward data of one term on the fast path, all weights pre-multiplied by `scale / τ`.
pub struct FastBwdTerm<T> {
    rule: PairRule,
    inv_tau: T,
    sigma: T,
    a_row: Vec<T>,
    q_row: Vec<T>,
    b_col: Vec<T>,
    q_col: Vec<T>,
}

impl<T: Real> FastBwdTerm<T> {
    /// `A_i = c_i e^{σ − lse_i}·f`, `B_k = c'_k e^{σ − lse'_k}·f`, `Q = q·f` with `f = scale/τ`.
    pub fn new(term: &KernelTerm<T>, sigma: T, lse_row: &[f64], lse_col: Option<&[f64]>, scale: f64) -> Self {
        let f = scale * term.inv_tau.f64();
        let sg = sigma.f64();
        let soft = |c: &[T], l: &[f64]| -> Vec<T> {
            c.iter()
                .zip(l)
                .map(|(c, l)| {
                    if c.f64() == 0.0 {
                        T::ZERO
                    } else {
                        T::of(c.f64() * (sg - l).exp() * f)
                    }
                })
                .collect()
        };
        let mul = |v: &[T]| v.iter().map(|x| T::of(x.f64() * f)).collect::<Vec<T>>();
        let p = term.c_row.len();
        let (b_col, q_col) = match (&term.col, lse_col) {
            (Some((cc, qc)), Some(lc)) => (soft(cc, lc), mul(qc)),
            _ => (vec![T::ZERO; p], vec![T::ZERO; p]),
        };
        FastBwdTerm {
            rule: term.rule,
            inv_tau: term.inv_tau,
            sigma,
            a_row: soft(&term.c_row, lse_row),
            q_row: mul(&term.q_row),
            b_col,
            q_col,
        }
    }
}

#[inline(always)]
fn bwd_accumulate_body<T: Real, R: Rule>(
    g: &mut [T],
    e: &[T],
    ri: i32,
    regions: &[i32],
    w: (T, T),
    b: &[T],
    qc: &[T],
) {
    let (ai, qi) = w;
    let it = g.iter_mut().zip(e).zip(regions).zip(b).zip(qc);
    for ((((gk, ek), rk), bk), qk) in it {
        let soft = if R::cand(ri, *rk) {
            *ek * (ai + *bk)
        } else {
            T::ZERO
        };
        let pw = if R::pos(ri, *rk) { qi + *qk } else { T::ZERO };
        *gk = *gk + (soft - pw);
    }
}

multiversion!(fn bwd_accumulate<T, R>(g: &mut [T], e: &[T], ri: i32, regions: &[i32], w: (T, T), b: &[T], qc: &[T]) -> () => bwd_accumulate_body);

/// Overwrites `s` with `∂L/∂s` on the fast path: one parallel pass over rows, one exp per element per
/// distinct τ (each row is copied to a scratch buffer first).
pub fn backward_in_place<T: Real>(s: &mut [T], p: usize, regions: &[i32], terms: &[FastBwdTerm<T>]) {
    s.par_chunks_mut(p).enumerate().with_min_len(4).for_each_init(
        || (vec![T::ZERO; p], vec![T::ZERO; p]),
        |(row, e), (i, gi)| {
            row.copy_from_slice(gi);
            gi.iter_mut().for_each(|v| *v = T::ZERO);
            let ri = regions[i];
            let mut filled: Option<(f64, f64)> = None;
            let mut d = T::ZERO;
            for t in terms {
                let key = (t.inv_tau.f64(), t.sigma.f64());
                if filled != Some(key) {
                    exp_fill(e, row, t.inv_tau, t.sigma);
                    filled = Some(key);
                }
                let w = (t.a_row[i], t.q_row[i]);
                with_rule!(t.rule, bwd_accumulate, gi, e, ri, regions, w, &t.b_col, &t.q_col);
                d = d + e[i] * (t.a_row[i] + t.b_col[i]) - (t.q_row[i] + t.q_col[i]);
            }
            gi[i] = d;
        },
    );
}
