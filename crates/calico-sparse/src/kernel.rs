//! The fused CPU kernels: gather → GEMM → scatter-add per kernel offset, and the weight gradient.
//!
//! [`apply`] writes its output in pieces of [`PIECE_ROWS`] destination rows, one rayon task per piece: the
//! piece's rows start at the bias (or zero), then for each kernel offset in order the source rows of the
//! offset's pairs are gathered, multiplied by the offset's weight matrix and added to their destination rows.
//! A pair run whose source rows are consecutive (a submanifold centre) skips the gather, one whose
//! destination rows are consecutive adds the product in the GEMM itself. The input gradient is the same
//! kernel on the transposed rulebook with the transposed weights. [`weight_grad`] runs one task per offset,
//! adding the pieces' products `xᵀ·gy` in piece order. So every sum has a fixed order and the result does
//! not depend on the thread count.

use rayon::prelude::*;

use crate::gemm::{Mat, Real, gemm};
use crate::rulebook::{ListView, PIECE_ROWS};

/// The per-offset weight matrices of a layer weight `[kv, a, b]` (row-major), used as `a x b` matrices or,
/// transposed, as `b x a` (the input gradient).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Weights<'a, T> {
    data: &'a [T],
    a: usize,
    b: usize,
    transposed: bool,
}

impl<'a, T> Weights<'a, T> {
    /// `[kv, a, b]` applied as `a x b` matrices (the forward).
    pub(crate) fn plain(data: &'a [T], a: usize, b: usize) -> Self {
        Weights {
            data,
            a,
            b,
            transposed: false,
        }
    }

    /// `[kv, a, b]` applied as `b x a` matrices (the input gradient).
    pub(crate) fn transposed(data: &'a [T], a: usize, b: usize) -> Self {
        Weights {
            data,
            a,
            b,
            transposed: true,
        }
    }

    /// Rows and columns of one offset's matrix as applied.
    fn dims(&self) -> (usize, usize) {
        if self.transposed {
            (self.b, self.a)
        } else {
            (self.a, self.b)
        }
    }

    fn mat(&self, k: usize) -> Mat<'a, T> {
        let m = &self.data[k * self.a * self.b..(k + 1) * self.a * self.b];
        if self.transposed {
            Mat::transposed(m, self.b, self.a)
        } else {
            Mat::row_major(m, self.a, self.b)
        }
    }
}

/// Whether `rows` are `rows[0], rows[0] + 1, ...`.
#[inline]
fn consecutive(rows: &[u32]) -> bool {
    rows.iter()
        .enumerate()
        .all(|(i, &r)| r as usize == rows[0] as usize + i)
}

/// Copies rows `rows` of a row-major `src` with `c` columns into the first `rows.len()` rows of `dst`.
#[inline]
fn gather<T: Copy>(src: &[T], rows: &[u32], c: usize, dst: &mut [T]) {
    for (out, &r) in dst.chunks_exact_mut(c).zip(rows) {
        out.copy_from_slice(&src[r as usize * c..(r as usize + 1) * c]);
    }
}

/// `out[dst] += src[src] · W_k` over every pair of `view`, each output row starting at `bias` (or zero).
///
/// # Shapes
/// `src: (n_src, c_in)`, weights `c_in x c_out` per offset, `bias: (c_out,)` -> `(view.n_dst(), c_out)`
pub(crate) fn apply<T: Real>(
    view: ListView<'_>,
    src: &[T],
    w: Weights<'_, T>,
    bias: Option<&[T]>,
) -> candle_core::Result<Vec<T>> {
    let (c_in, c_out) = w.dims();
    let mut out = vec![T::zero(); view.n_dst() * c_out];
    if c_out == 0 {
        return Ok(out);
    }
    in_pool(|| {
        out.par_chunks_mut(PIECE_ROWS * c_out)
            .enumerate()
            .try_for_each(|(piece, block)| {
                if let Some(bias) = bias {
                    block
                        .chunks_exact_mut(c_out)
                        .for_each(|row| row.copy_from_slice(bias));
                }
                let base = piece * PIECE_ROWS;
                T::with_scratch(PIECE_ROWS * (c_in + c_out), |scratch| {
                    let (gathered, product) = scratch.split_at_mut(PIECE_ROWS * c_in);
                    for k in 0..view.kv() {
                        let (s, d) = view.slot(piece, k);
                        let n = s.len();
                        if n == 0 {
                            continue;
                        }
                        let a = if consecutive(s) {
                            Mat::row_major(&src[s[0] as usize * c_in..], n, c_in)
                        } else {
                            gather(src, s, c_in, gathered);
                            Mat::row_major(gathered, n, c_in)
                        };
                        if d[n - 1] - d[0] == n as u32 - 1 {
                            let at = (d[0] as usize - base) * c_out;
                            gemm(a, w.mat(k), &mut block[at..], c_out, true)?;
                            continue;
                        }
                        gemm(a, w.mat(k), product, c_out, false)?;
                        for (p, &row) in product.chunks_exact(c_out).zip(d) {
                            let at = (row as usize - base) * c_out;
                            block[at..at + c_out]
                                .iter_mut()
                                .zip(p)
                                .for_each(|(o, &v)| *o += v);
                        }
                    }
                    Ok::<(), candle_core::Error>(())
                })
            })
    })?;
    Ok(out)
}

/// `dW_k = Σ x[src]ᵀ · gy[dst]` over the pairs of `view` (the forward's), `[kv, c_in, c_out]`, followed by
/// the bias gradient `Σ_rows gy` (`c_out`) when `with_bias`.
pub(crate) fn weight_grad<T: Real>(
    view: ListView<'_>,
    x: &[T],
    c_in: usize,
    gy: &[T],
    c_out: usize,
    with_bias: bool,
) -> candle_core::Result<Vec<T>> {
    let (kv, per) = (view.kv(), c_in * c_out);
    let mut out = vec![T::zero(); kv * per + if with_bias { c_out } else { 0 }];
    if per == 0 {
        return Ok(out);
    }
    let (dw, db) = out.split_at_mut(kv * per);
    in_pool(|| {
        dw.par_chunks_mut(per).enumerate().try_for_each(|(k, dwk)| {
            T::with_scratch(PIECE_ROWS * (c_in + c_out), |scratch| {
                let (xs, gs) = scratch.split_at_mut(PIECE_ROWS * c_in);
                let mut first = true;
                for piece in 0..view.pieces() {
                    let (s, d) = view.slot(piece, k);
                    let n = s.len();
                    if n == 0 {
                        continue;
                    }
                    let xt = if consecutive(s) {
                        Mat::transposed(&x[s[0] as usize * c_in..], c_in, n)
                    } else {
                        gather(x, s, c_in, xs);
                        Mat::transposed(xs, c_in, n)
                    };
                    let g = if d[n - 1] - d[0] == n as u32 - 1 {
                        Mat::row_major(&gy[d[0] as usize * c_out..], n, c_out)
                    } else {
                        gather(gy, d, c_out, gs);
                        Mat::row_major(gs, n, c_out)
                    };
                    gemm(xt, g, dwk, c_out, !first)?;
                    first = false;
                }
                Ok::<(), candle_core::Error>(())
            })
        })
    })?;
    if with_bias {
        let partial: Vec<Vec<T>> = gy
            .par_chunks(PIECE_ROWS * c_out)
            .map(|block| {
                let mut sum = vec![T::zero(); c_out];
                for row in block.chunks_exact(c_out) {
                    sum.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
                }
                sum
            })
            .collect();
        for sum in partial {
            db.iter_mut().zip(&sum).for_each(|(d, &v)| *d += v);
        }
    }
    Ok(out)
}

/// Runs `f` on a rayon pool thread: an op called from outside the pool hands its work over once, rather than
/// once per parallel loop. The work split, hence the result, is the same either way.
fn in_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match rayon::current_thread_index() {
        Some(_) => f(),
        None => rayon::scope(|_| f()),
    }
}
