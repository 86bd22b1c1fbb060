//! A bounds-checked wrapper of the `gemm` crate (the GEMM candle itself uses) for the CPU kernels.
//!
//! `gemm::gemm` takes raw pointers and element strides; [`matmul`] checks that every element the
//! strides address lies inside the slices, then calls it. Together with the calls of the
//! run-time-detected kernel versions in `simd.rs`, this is the only `unsafe` of the crate.

use candle_core::WithDType;

/// A read-only strided matrix view: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct MatRef<'a, T> {
    pub(crate) data: &'a [T],
    /// Row stride (elements).
    pub(crate) rs: usize,
    /// Column stride (elements).
    pub(crate) cs: usize,
}

impl<'a, T> MatRef<'a, T> {
    /// A row-major `(rows, cols)` matrix.
    pub(crate) fn rows(data: &'a [T], cols: usize) -> Self {
        Self {
            data,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub(crate) fn transposed(data: &'a [T], cols: usize) -> Self {
        Self {
            data,
            rs: 1,
            cs: cols,
        }
    }

    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// Floats the kernels support (f32 and f64).
pub(crate) trait Real: WithDType + Send + Sync + 'static {
    /// Runs `f` on this thread's scratch buffer of at least `len` elements (contents unspecified).
    ///
    /// The buffer is kept between calls, so the hot loops (`im2col` columns, GEMM outputs that are
    /// scattered afterwards) do not allocate and page-fault a fresh buffer per call; a nested call
    /// gets a temporary buffer instead.
    fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;

    /// `dst += src`, element by element (the run-time dispatched kernel of `simd.rs`).
    fn add_assign_slice(dst: &mut [Self], src: &[Self]);
}

macro_rules! real {
    ($t:ty, $cell:ident, $add:path) => {
        thread_local! {
            static $cell: std::cell::RefCell<Vec<$t>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        impl Real for $t {
            fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
                $cell.with(|cell| match cell.try_borrow_mut() {
                    Ok(mut buf) => {
                        if buf.len() < len {
                            buf.resize(len, 0.0);
                        }
                        f(&mut buf[..len])
                    }
                    Err(_) => f(&mut vec![0.0; len]),
                })
            }

            fn add_assign_slice(dst: &mut [Self], src: &[Self]) {
                $add(dst, src)
            }
        }
    };
}
real!(f32, SCRATCH_F32, super::simd::add_assign_f32);
real!(f64, SCRATCH_F64, super::simd::add_assign_f64);

/// Runs `f` on a thread of the rayon pool: an op called from outside the pool (the training loop's
/// thread) hands its work over once, instead of once per parallel loop inside it (each hand-off is
/// a wake-up of a sleeping worker and a sleep of the caller: two context switches). Called on a pool
/// thread, `f` runs right there. Work split and results are the same either way.
pub(crate) fn in_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

/// Rayon parallelism for the GEMM when the pool has more than one thread and the product is
/// large enough to split.
fn parallelism(m: usize, n: usize, k: usize) -> gemm::Parallelism {
    let threads = rayon::current_num_threads();
    if threads > 1 && m * n * k >= 1 << 18 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    }
}

/// `c = a · b` (`accumulate == false`) or `c += a · b`, with `a: (m, k)`, `b: (k, n)` strided and
/// `c` row-major `(m, n)` with row stride `c_rs` (`>= n`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    c: &mut [T],
    c_rs: usize,
    accumulate: bool,
) -> candle_core::Result<()> {
    matmul_strided(m, n, k, a, b, c, (c_rs, 1), accumulate)
}

/// [`matmul`] into a `c` with strides `(rs, cs)`: row-major (`cs == 1`, `rs >= n`) or column-major
/// (`rs == 1`, `cs >= m`), so no two elements share an address. The `gemm` crate packs its left
/// operand unless it is contiguous along the rows of `c`; a column-major `c` turns the product around
/// so that the smaller operand is the one packed (the conv weight gradient, `dW = gy · colsᵀ`: `gy` is
/// `c_out x t`, the columns `c_in·9 x t`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_strided<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    c: &mut [T],
    (c_rs, c_cs): (usize, usize),
    accumulate: bool,
) -> candle_core::Result<()> {
    let layout_ok = (c_cs == 1 && c_rs >= n) || (c_rs == 1 && c_cs >= m);
    let c_fits = m == 0 || n == 0 || (layout_ok && (m - 1) * c_rs + (n - 1) * c_cs < c.len());
    if !(a.fits(m, k) && b.fits(k, n) && c_fits) {
        candle_core::bail!(
            "gemm: operands of {} / {} / {} elements do not hold ({m}x{k}) ({k}x{n}) ({m}x{n}, strides {c_rs}, {c_cs})",
            a.data.len(),
            b.data.len(),
            c.len()
        );
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    c[i * c_rs + j * c_cs] = T::zero();
                }
            }
        }
        return Ok(());
    }
    let one = T::from_f64(1.0);
    // SAFETY: `fits` / `c_fits` checked above that every element `(i, j)` the strides address
    // (i < rows, j < cols) lies inside `a.data`, `b.data` and `c`, and `layout_ok` that distinct
    // destination elements have distinct addresses (row- or column-major with a stride at least the
    // other dimension). The slices outlive the call; `c` is borrowed mutably, so it does not alias
    // `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            c_cs as isize,
            c_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            one,
            one,
            false,
            false,
            false,
            parallelism(m, n, k),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_naive_product_with_transposes() -> candle_core::Result<()> {
        let (m, n, k) = (3, 5, 4);
        let a: Vec<f64> = (0..m * k).map(|i| i as f64 * 0.5 - 2.0).collect();
        let bt: Vec<f64> = (0..n * k).map(|i| (i % 7) as f64 - 3.0).collect(); // (n, k)
        let mut c = vec![1.0; m * n];
        matmul(
            m,
            n,
            k,
            MatRef::rows(&a, k),
            MatRef::transposed(&bt, k),
            &mut c,
            n,
            true,
        )?;
        for i in 0..m {
            for j in 0..n {
                let want: f64 = 1.0 + (0..k).map(|l| a[i * k + l] * bt[j * k + l]).sum::<f64>();
                assert!((c[i * n + j] - want).abs() < 1e-12);
            }
        }
        let short = vec![0.0; 3];
        assert!(
            matmul(
                m,
                n,
                k,
                MatRef::rows(&short, k),
                MatRef::rows(&bt, n),
                &mut c,
                n,
                false
            )
            .is_err()
        );
        let (a_ref, b_ref) = (MatRef::rows(&a, k), MatRef::transposed(&bt, k));
        assert!(matmul(m, n, k, a_ref, b_ref, &mut c, n + 1, false).is_err());
        // Column-major destination, accumulated: the same product, transposed in memory.
        let mut ct = vec![0.5; m * n];
        matmul_strided(m, n, k, a_ref, b_ref, &mut ct, (1, m), true)?;
        for i in 0..m {
            for j in 0..n {
                let want: f64 = 0.5 + (0..k).map(|l| a[i * k + l] * bt[j * k + l]).sum::<f64>();
                assert!((ct[j * m + i] - want).abs() < 1e-12);
            }
        }
        // Overlapping or out-of-range destination strides are refused.
        assert!(matmul_strided(m, n, k, a_ref, b_ref, &mut ct, (1, 1), false).is_err());
        assert!(matmul_strided(m, n, k, a_ref, b_ref, &mut ct, (1, m + 1), false).is_err());
        Ok(())
    }
}
