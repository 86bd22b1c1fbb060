//! Minimum-cost bipartite assignment (Hungarian / Kuhn–Munkres with potentials, O(n²·m)).
//!
//! Used by the TransFusion head to match proposals to ground-truth boxes (mmdet3d
//! `HungarianAssigner3D`, which calls `scipy.optimize.linear_sum_assignment`).

use crate::{Error, Result};

/// Solves the rectangular assignment problem for a row-major `rows × cols` cost matrix.
///
/// Returns, for each row, the assigned column (`None` when `rows > cols` and the row is left
/// out). Exactly `min(rows, cols)` pairs are assigned and their total cost is minimal.
/// Costs must be finite.
pub fn linear_sum_assignment(cost: &[f32], rows: usize, cols: usize) -> Result<Vec<Option<usize>>> {
    if rows.checked_mul(cols) != Some(cost.len()) {
        return Err(Error::LengthMismatch {
            what: "hungarian cost matrix",
            expected: rows.saturating_mul(cols),
            got: cost.len(),
        });
    }
    if let Some(bad) = cost.iter().find(|c| !c.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "hungarian: non-finite cost {bad}"
        )));
    }
    if rows == 0 || cols == 0 {
        return Ok(vec![None; rows]);
    }
    // Work with n ≤ m (rows ≤ cols); transpose otherwise.
    let transposed = rows > cols;
    let (n, m) = if transposed { (cols, rows) } else { (rows, cols) };
    let at = |i: usize, j: usize| -> f64 {
        if transposed {
            cost[j * cols + i] as f64
        } else {
            cost[i * cols + j] as f64
        }
    };
    // 1-based arrays as in the classic e-maxx formulation; p[j] = row matched to column j.
    let mut u = vec![0f64; n + 1];
    let mut v = vec![0f64; m + 1];
    let mut p = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    let mut minv = vec![f64::INFINITY; m + 1];
    let mut used = vec![false; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        minv.iter_mut().for_each(|x| *x = f64::INFINITY);
        used.iter_mut().for_each(|x| *x = false);
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=m {
                if !used[j] {
                    let cur = at(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; rows];
    for (j, &row) in p.iter().enumerate().skip(1) {
        if row != 0 {
            let (r, c) = if transposed {
                (j - 1, row - 1)
            } else {
                (row - 1, j - 1)
            };
            out[r] = Some(c);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Minimum total cost over all injective maps of the smaller side into the larger one.
    fn brute_force(cost: &[f32], rows: usize, cols: usize) -> f64 {
        fn rec(
            cost: &[f32],
            rows: usize,
            cols: usize,
            r: usize,
            used: &mut Vec<bool>,
            acc: f64,
            best: &mut f64,
        ) {
            if r == rows {
                *best = best.min(acc);
                return;
            }
            for c in 0..cols {
                if !used[c] {
                    used[c] = true;
                    rec(
                        cost,
                        rows,
                        cols,
                        r + 1,
                        used,
                        acc + cost[r * cols + c] as f64,
                        best,
                    );
                    used[c] = false;
                }
            }
        }
        let (t, rr, cc): (Vec<f32>, usize, usize) = if rows <= cols {
            (cost.to_vec(), rows, cols)
        } else {
            let mut t = vec![0f32; cost.len()];
            for r in 0..rows {
                for c in 0..cols {
                    t[c * rows + r] = cost[r * cols + c];
                }
            }
            (t, cols, rows)
        };
        let mut best = f64::INFINITY;
        rec(&t, rr, cc, 0, &mut vec![false; cc], 0.0, &mut best);
        best
    }

    #[test]
    fn known_example() -> Result<()> {
        // scipy: linear_sum_assignment([[4,1,3],[2,0,5],[3,2,2]]) -> cols [1,0,2], cost 5.
        let cost = [4., 1., 3., 2., 0., 5., 3., 2., 2.];
        assert_eq!(
            linear_sum_assignment(&cost, 3, 3)?,
            vec![Some(1), Some(0), Some(2)]
        );
        Ok(())
    }

    proptest! {
        #[test]
        fn matches_brute_force(rows in 1usize..6, cols in 1usize..6, seed in proptest::collection::vec(-10f32..10., 36)) {
            let cost: Vec<f32> = seed[..rows * cols].to_vec();
            let a = linear_sum_assignment(&cost, rows, cols).unwrap();
            let assigned: Vec<(usize, usize)> = a.iter().enumerate().filter_map(|(r, c)| c.map(|c| (r, c))).collect();
            prop_assert_eq!(assigned.len(), rows.min(cols));
            let mut cols_seen = assigned.iter().map(|&(_, c)| c).collect::<Vec<_>>();
            cols_seen.sort_unstable();
            cols_seen.dedup();
            prop_assert_eq!(cols_seen.len(), assigned.len());
            let total: f64 = assigned.iter().map(|&(r, c)| cost[r * cols + c] as f64).sum();
            let best = brute_force(&cost, rows, cols);
            prop_assert!((total - best).abs() < 1e-3, "total {} best {}", total, best);
        }
    }

    #[test]
    fn rejects_bad_input() {
        assert!(linear_sum_assignment(&[1.0, 2.0], 2, 2).is_err());
        assert!(linear_sum_assignment(&[f32::NAN], 1, 1).is_err());
        assert_eq!(linear_sum_assignment(&[], 0, 3).map(|v| v.len()).unwrap_or(9), 0);
    }
}
