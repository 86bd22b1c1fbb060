//! A brute-force O(n^2) DBSCAN that follows scikit-learn's code step by step, as the oracle of the tests.
//!
//! Neighbourhoods are computed with the same f64 arithmetic as the grid DBSCAN and scikit-learn's kd-tree
//! (`sum (a_k - b_k)^2 <= eps^2`), then clusters are grown by scikit-learn's `dbscan_inner`: points in index
//! order, a depth-first stack, a border point kept by the first cluster that reaches it. Use it on a few
//! thousand points at most.

use crate::Result;
use crate::dbscan::{Clustering, DbscanParams};
use crate::points::{Points, check_finite};

/// Runs the brute-force DBSCAN. The border rule of `params` is ignored: borders follow scikit-learn.
pub fn dbscan_brute_force<P: Points + ?Sized>(points: &P, params: &DbscanParams) -> Result<Clustering> {
    params.validate()?;
    check_finite(points)?;
    let n = points.len();
    let d = params.dims.count();
    let eps2 = params.eps_m * params.eps_m;
    let coords: Vec<[f32; 3]> = (0..n).map(|i| points.xyz(i)).collect();
    let within = |a: usize, b: usize| {
        let mut s = 0.0f64;
        for (x, y) in coords[a].iter().zip(&coords[b]).take(d) {
            let t = *x as f64 - *y as f64;
            s += t * t;
        }
        s <= eps2
    };
    let neighbours: Vec<Vec<usize>> = (0..n)
        .map(|i| (0..n).filter(|&j| within(i, j)).collect())
        .collect();
    let core: Vec<bool> = neighbours
        .iter()
        .map(|nb| nb.len() >= params.min_samples)
        .collect();
    let mut labels = vec![-1i32; n];
    let mut next = 0i32;
    let mut stack = Vec::new();
    for start in 0..n {
        if labels[start] != -1 || !core[start] {
            continue;
        }
        let mut i = start;
        loop {
            if labels[i] == -1 {
                labels[i] = next;
                if core[i] {
                    stack.extend(neighbours[i].iter().copied().filter(|&j| labels[j] == -1));
                }
            }
            match stack.pop() {
                Some(j) => i = j,
                None => break,
            }
        }
        next += 1;
    }
    Ok(Clustering {
        labels,
        core,
        n_clusters: next as usize,
    })
}
