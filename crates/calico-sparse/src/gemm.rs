//! The one `unsafe` of the crate: a bounds-checked, single-threaded call of the `gemm` crate (the GEMM candle
//! uses), and the float types the CPU kernels run on.
//!
//! The kernels parallelise over their own fixed work pieces, so every product here runs on one thread
//! (`Parallelism::None`): how a product is split never depends on the thread count.

use candle_core::WithDType;

/// A strided read-only matrix: element `(i, j)` is `data[i·rs + j·cs]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Mat<'a, T> {
    pub(crate) data: &'a [T],
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

impl<'a, T> Mat<'a, T> {
    /// A row-major `rows x cols` matrix at the start of `data`.
    pub(crate) fn row_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        Mat {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose of [`Mat::row_major`]`(data, cols, rows)`.
    pub(crate) fn transposed(data: &'a [T], rows: usize, cols: usize) -> Self {
        Mat {
            data,
            rows,
            cols,
            rs: 1,
            cs: rows,
        }
    }

    /// Whether every addressed element lies in `data`.
    fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// `c = a·b`, or `c += a·b` when `accumulate`, for a row-major `c` of `a.rows x b.cols` with row stride
/// `c_rs >= b.cols`; an error when the shapes disagree or an operand is too short.
pub(crate) fn gemm<T: Real>(
    a: Mat<'_, T>,
    b: Mat<'_, T>,
    c: &mut [T],
    c_rs: usize,
    accumulate: bool,
) -> candle_core::Result<()> {
    let (m, n, k) = (a.rows, b.cols, a.cols);
    let c_ok = m == 0 || n == 0 || (c_rs >= n && (m - 1) * c_rs + n <= c.len());
    if b.rows != k || !a.in_bounds() || !b.in_bounds() || !c_ok {
        candle_core::bail!(
            "sparse gemm: ({m}x{k}) . ({}x{n}) into {} elements (row stride {c_rs}) does not fit",
            b.rows,
            c.len()
        );
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            for row in c.chunks_mut(c_rs).take(m) {
                row[..n].fill(T::zero());
            }
        }
        return Ok(());
    }
    let one = T::from_f64(1.0);
    // SAFETY: `in_bounds` and `c_ok` checked above that every element `(i, j)` of `a` (m x k), `b` (k x n)
    // and `c` (m x n, row stride `c_rs >= n`, so distinct elements have distinct addresses) lies inside its
    // slice. The slices outlive the call, and `c` is borrowed mutably, so it aliases neither `a` nor `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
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
            gemm::Parallelism::None,
        );
    }
    Ok(())
}

/// The float types of the CPU kernels (f32, f64).
pub(crate) trait Real: WithDType + Send + Sync + 'static {
    /// Runs `f` on this thread's reusable scratch buffer of `len` elements (contents unspecified), so
    /// the kernels' inner loops do not allocate; a nested call gets a fresh buffer.
    fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
}

macro_rules! impl_real {
    ($t:ty, $buf:ident) => {
        thread_local! {
            static $buf: std::cell::RefCell<Vec<$t>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        impl Real for $t {
            fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
                $buf.with(|cell| {
                    if let Ok(mut buf) = cell.try_borrow_mut() {
                        if buf.len() < len {
                            buf.resize(len, 0.0);
                        }
                        return f(&mut buf[..len]);
                    }
                    f(&mut vec![0.0; len])
                })
            }
        }
    };
}
impl_real!(f32, SCRATCH_F32);
impl_real!(f64, SCRATCH_F64);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_match_a_naive_loop_and_bad_shapes_are_refused() {
        let (m, k, n) = (4, 3, 5);
        let a: Vec<f64> = (0..m * k).map(|v| v as f64 - 4.0).collect();
        let bt: Vec<f64> = (0..n * k).map(|v| (v % 4) as f64 * 0.5).collect(); // b^T, (n, k)
        let mut c = vec![1.0; m * (n + 2)];
        gemm(
            Mat::row_major(&a, m, k),
            Mat::transposed(&bt, k, n),
            &mut c,
            n + 2,
            true,
        )
        .unwrap();
        for i in 0..m {
            for j in 0..n {
                let want = 1.0 + (0..k).map(|l| a[i * k + l] * bt[j * k + l]).sum::<f64>();
                assert_eq!(c[i * (n + 2) + j], want);
            }
            assert_eq!(c[i * (n + 2) + n], 1.0, "the row padding is untouched");
        }
        let short = [0.0; 5];
        assert!(
            gemm(
                Mat::row_major(&short, m, k),
                Mat::transposed(&bt, k, n),
                &mut c,
                n,
                false
            )
            .is_err()
        );
        assert!(
            gemm(
                Mat::row_major(&a, m, k),
                Mat::row_major(&a, m, k),
                &mut c,
                n,
                false
            )
            .is_err()
        );
        assert!(
            gemm(
                Mat::row_major(&a, m, k),
                Mat::transposed(&bt, k, n),
                &mut c,
                n - 1,
                false
            )
            .is_err()
        );
    }
}
