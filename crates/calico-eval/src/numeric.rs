//! The numpy routines the devkit's metrics rest on, reproduced operation for operation: `np.interp` (with its
//! rule for repeated sample points), `np.linspace(0, 1, 101)`, the NaN-aware `cummean`, `np.nanmean`.

/// Number of points of the devkit's recall / confidence grid (`DetectionMetricData.nelem`).
pub const NELEM: usize = 101;

/// `np.linspace(0, 1, 101)`: `i * 0.01` for `i < 100` and exactly `1.0` last, as numpy computes it (`arange *
/// step + start`, then the endpoint is set). This is not `i / 100` for ten of the points (`35 * 0.01 =
/// 0.35000000000000003`), which decides ties against recalls `tp / npos`.
pub fn recall_grid() -> [f64; NELEM] {
    let step = 1.0 / (NELEM - 1) as f64;
    let mut grid = [0.0; NELEM];
    for (i, g) in grid.iter_mut().enumerate() {
        *g = i as f64 * step + 0.0;
    }
    grid[NELEM - 1] = 1.0;
    grid
}

/// `np.interp(x, xp, fp, left, right)` for non-decreasing `xp`, written into `out` (same length as `x`).
///
/// For each `x`, numpy takes `j` = the **last** index with `xp[j] <= x`: below `xp[0]` gives `left` (default
/// `fp[0]`), above `xp[-1]` gives `right` (default `fp[-1]`), `j` = last index or `xp[j] == x` gives `fp[j]`,
/// otherwise it interpolates on `[xp[j], xp[j+1]]` (the last occurrence of the lower value to the first of the
/// upper), with numpy's fallback from the right end when the left-anchored formula yields NaN. A NaN `x` stays
/// NaN. `xp` and `fp` must have the same, non-zero length (an empty `xp` returns `false` and leaves `out`).
pub fn interp(
    x: &[f64],
    xp: &[f64],
    fp: &[f64],
    left: Option<f64>,
    right: Option<f64>,
    out: &mut [f64],
) -> bool {
    let n = xp.len();
    if n == 0 || fp.len() != n || out.len() != x.len() {
        return false;
    }
    let lval = left.unwrap_or(fp[0]);
    let rval = right.unwrap_or(fp[n - 1]);
    for (o, &xv) in out.iter_mut().zip(x) {
        *o = if xv.is_nan() {
            xv
        } else if n == 1 {
            if xv < xp[0] {
                lval
            } else if xv > xp[0] {
                rval
            } else {
                fp[0]
            }
        } else if xv > xp[n - 1] {
            rval
        } else if xv < xp[0] {
            lval
        } else {
            let j = xp.partition_point(|&v| v <= xv) - 1;
            if j == n - 1 || xp[j] == xv {
                fp[j]
            } else {
                let slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
                let mut r = slope * (xv - xp[j]) + fp[j];
                if r.is_nan() {
                    r = slope * (xv - xp[j + 1]) + fp[j + 1];
                    if r.is_nan() && fp[j] == fp[j + 1] {
                        r = fp[j];
                    }
                }
                r
            }
        };
    }
    true
}

/// The devkit's `cummean`: all NaN gives ones; otherwise the running mean ignoring NaNs, 0 where no finite
/// value has been seen yet (`np.divide(..., where=count != 0)` on a zero-initialised output).
pub fn cummean(x: &[f64]) -> Vec<f64> {
    if x.iter().all(|v| v.is_nan()) {
        return vec![1.0; x.len()];
    }
    let mut sum = 0.0;
    let mut count = 0usize;
    x.iter()
        .map(|&v| {
            if !v.is_nan() {
                sum += v;
                count += 1;
            }
            if count == 0 { 0.0 } else { sum / count as f64 }
        })
        .collect()
}

/// numpy's `pairwise_sum` (the summation behind `np.sum` and `np.mean` of a contiguous float64 array): plain
/// below 8 values, 8 interleaved accumulators up to 128, halving above.
pub fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        a.iter().fold(0.0, |s, &v| s + v)
    } else if n <= 128 {
        let mut r = [a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]];
        let full = n - n % 8;
        let mut i = 8;
        while i < full {
            for (j, rj) in r.iter_mut().enumerate() {
                *rj += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &v in &a[full..] {
            res += v;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// `np.mean` (NaN if empty).
pub fn mean(x: &[f64]) -> f64 {
    pairwise_sum(x) / x.len() as f64
}

/// `np.nanmean`: NaNs replaced by 0 and summed, divided by the count of non-NaN values (NaN if none).
pub fn nanmean(x: &[f64]) -> f64 {
    let mut zeroed = [0.0; 16];
    let count = x.iter().filter(|v| !v.is_nan()).count();
    if x.len() > zeroed.len() {
        let v: Vec<f64> = x.iter().map(|&v| if v.is_nan() { 0.0 } else { v }).collect();
        return pairwise_sum(&v) / count as f64;
    }
    for (z, &v) in zeroed.iter_mut().zip(x) {
        *z = if v.is_nan() { 0.0 } else { v };
    }
    pairwise_sum(&zeroed[..x.len()]) / count as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn np_interp(x: &[f64], xp: &[f64], fp: &[f64], right: Option<f64>) -> Vec<f64> {
        let mut out = vec![0.0; x.len()];
        assert!(interp(x, xp, fp, None, right, &mut out));
        out
    }

    #[test]
    fn grid_matches_numpy_linspace() {
        let g = recall_grid();
        assert_eq!(g[0], 0.0);
        assert_eq!(g[35], 0.35000000000000003);
        assert_eq!(g[3], 0.03);
        assert_eq!(g[10], 0.1);
        assert_eq!(g[100], 1.0);
        assert_eq!(g[99], 0.99);
    }

    #[test]
    fn repeated_sample_points_follow_numpy() {
        // Hand-checked with numpy 1.26: np.interp([0, .25, .5, .75, 1, 1.5], [.5, .5, 1, 1], [1, .5, .6, .2],
        // right=0) == [1, 1, .5, .55, .2, 0]: below the first point the first value, at a repeated point the
        // last occurrence, between values from the last occurrence of the lower to the first of the upper.
        let out = np_interp(
            &[0.0, 0.25, 0.5, 0.75, 1.0, 1.5],
            &[0.5, 0.5, 1.0, 1.0],
            &[1.0, 0.5, 0.6, 0.2],
            Some(0.0),
        );
        let want = [1.0, 1.0, 0.5, 0.55, 0.2, 0.0];
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-15, "{out:?}");
        }
        assert_eq!(np_interp(&[1.0, 2.0, 3.0], &[2.0], &[7.0], None), [7.0, 7.0, 7.0]);
        assert_eq!(
            np_interp(&[1.0, 2.0, 3.0], &[2.0], &[7.0], Some(0.0)),
            [7.0, 7.0, 0.0]
        );
        assert!(np_interp(&[f64::NAN], &[0.0, 1.0], &[0.0, 1.0], None)[0].is_nan());
    }

    #[test]
    fn cummean_is_nan_aware() {
        assert_eq!(cummean(&[f64::NAN, f64::NAN]), [1.0, 1.0]);
        assert_eq!(cummean(&[f64::NAN, 2.0, f64::NAN, 4.0]), [0.0, 2.0, 2.0, 3.0]);
        assert!(nanmean(&[f64::NAN]).is_nan());
        assert_eq!(nanmean(&[1.0, f64::NAN, 3.0]), 2.0);
    }

    #[test]
    fn pairwise_sum_orders_like_numpy() {
        // 0.1 * 10 summed left to right is 0.9999999999999999; numpy's 8-accumulator order gives 1.0 for
        // np.sum([0.1] * 10) (checked with numpy 1.26).
        let v = [0.1; 10];
        assert_eq!(v.iter().fold(0.0, |s, &x| s + x), 0.9999999999999999);
        assert_eq!(pairwise_sum(&v), 1.0);
        let long: Vec<f64> = (0..300).map(|i| i as f64).collect();
        assert_eq!(pairwise_sum(&long), 44850.0);
    }

    proptest::proptest! {
        #[test]
        fn interp_on_distinct_points_is_linear_and_bounded(
            mut xs in proptest::collection::vec(-100.0f64..100.0, 2..20),
            fs in proptest::collection::vec(-10.0f64..10.0, 20),
            q in -150.0f64..150.0,
        ) {
            xs.sort_by(f64::total_cmp);
            xs.dedup();
            proptest::prop_assume!(xs.len() >= 2);
            let fp = &fs[..xs.len()];
            let mut out = [0.0];
            interp(&[q], &xs, fp, None, None, &mut out);
            let (lo, hi) = fp.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            proptest::prop_assert!(out[0] >= lo - 1e-9 && out[0] <= hi + 1e-9);
            if q > xs[0] && q < xs[xs.len() - 1] {
                let j = xs.iter().rposition(|&x| x <= q).unwrap();
                let want = fp[j] + (fp[j + 1] - fp[j]) * (q - xs[j]) / (xs[j + 1] - xs[j]);
                proptest::prop_assert!((out[0] - want).abs() < 1e-9);
            }
        }
    }
}
