//! A concurrent union-find over cell indices (lock-free, linking by index).
//!
//! Roots are linked with a compare-and-swap of the larger root's parent to the smaller root, and `find` halves
//! paths with compare-and-swap too, so threads can union cells concurrently while the final partition is the
//! same whatever the interleaving. Only the partition is used downstream (cluster ids are assigned afterwards
//! from each component's smallest point index), so the run is deterministic.

use std::sync::atomic::{AtomicU32, Ordering};

/// Disjoint sets over `0..n` that many threads may union at once.
#[derive(Debug, Default)]
pub(crate) struct UnionFind {
    parent: Vec<AtomicU32>,
}

impl UnionFind {
    /// Resets to `n` singletons, reusing the allocation.
    pub(crate) fn reset(&mut self, n: usize) {
        self.parent.clear();
        self.parent.extend((0..n as u32).map(AtomicU32::new));
    }

    /// The root of `x`'s set (with path halving).
    #[inline]
    pub(crate) fn find(&self, mut x: u32) -> u32 {
        loop {
            let p = self.parent[x as usize].load(Ordering::Relaxed);
            if p == x {
                return x;
            }
            let gp = self.parent[p as usize].load(Ordering::Relaxed);
            if gp != p {
                // Path halving; losing the race is harmless (someone else shortened the path).
                let _ = self.parent[x as usize].compare_exchange_weak(
                    p,
                    gp,
                    Ordering::Relaxed,
                    Ordering::Relaxed,
                );
            }
            x = gp;
        }
    }

    /// Whether `a` and `b` are already in one set.
    #[inline]
    pub(crate) fn same(&self, a: u32, b: u32) -> bool {
        self.find(a) == self.find(b)
    }

    /// Merges the sets of `a` and `b`.
    pub(crate) fn union(&self, a: u32, b: u32) {
        loop {
            let (ra, rb) = (self.find(a), self.find(b));
            if ra == rb {
                return;
            }
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            // Only a root may be relinked; if `hi` stopped being a root, retry from the new roots.
            if self.parent[hi as usize]
                .compare_exchange(hi, lo, Ordering::AcqRel, Ordering::Relaxed)
                .is_ok()
            {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    #[test]
    fn unions_form_the_expected_components() {
        let mut uf = UnionFind::default();
        uf.reset(10);
        uf.union(1, 2);
        uf.union(3, 2);
        uf.union(7, 8);
        assert!(uf.same(1, 3));
        assert!(!uf.same(1, 7));
        assert_eq!(uf.find(3), 1);
        uf.reset(3);
        assert!(!uf.same(0, 1));
    }

    #[test]
    fn concurrent_chain_is_one_component() {
        let mut uf = UnionFind::default();
        let n = 10_000u32;
        uf.reset(n as usize);
        (0..n - 1).into_par_iter().for_each(|i| uf.union(i, i + 1));
        let r = uf.find(n - 1);
        assert_eq!(r, 0);
        assert!((0..n).all(|i| uf.find(i) == r));
    }
}
