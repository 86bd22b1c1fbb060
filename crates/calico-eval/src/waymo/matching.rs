//! Box affinity and assignment as the official matcher does them: the guarded 3-D IoU (`metrics/iou.cc`), the
//! heading accuracy (`metrics_utils.cc`), the quantised matching weight and the Kuhn–Munkres maximum-weight
//! matching with its choice order (`hungarian.cc`, `matcher.cc: HungarianMatcher::Match`).

use std::f64::consts::PI;

use calico_geometry::{Box3d, iou_3d};

/// Boxes with a dimension at or below this (m) have IoU 0 (`kMinBoxDim`).
const MIN_BOX_DIM_M: f64 = 1e-2;
/// Boxes with a dimension at or above this (m) have IoU 0 (`kMaxBoxDim`).
const MAX_BOX_DIM_M: f64 = 1e6;
/// Matching weights are `round(iou · MAX_WEIGHT)` (`kMaxIoU`).
const MAX_WEIGHT: f32 = 1_000_000.0;

/// The official upright 3-D IoU (`ComputeIoU` with `TYPE_3D`) stored as `f32` like the matcher's cache: 0 when
/// a length, width or height is ≤ 1 cm or ≥ 10⁶ m, otherwise the exact rotated-footprint intersection times
/// the z overlap over the union volume ([`calico_geometry::iou_3d`], computed in `f64`).
pub fn waymo_iou_3d(a: &Box3d, b: &Box3d) -> f32 {
    let degenerate = |x: &Box3d| {
        x.size_wlh_m
            .iter()
            .any(|&d| f64::from(d) <= MIN_BOX_DIM_M || f64::from(d) >= MAX_BOX_DIM_M)
    };
    if degenerate(a) || degenerate(b) {
        return 0.0;
    }
    iou_3d(a, b)
}

/// `PositiveModulo`: `x mod y` in `[0, y)`, with the official operation order.
fn positive_modulo(x: f64, y: f64) -> f64 {
    let truncated = (x * (1.0 / y)).trunc();
    let modulo = x - truncated * y;
    let shifted = y + modulo;
    if modulo >= 0.0 {
        modulo
    } else if shifted >= y {
        0.0
    } else {
        shifted
    }
}

/// `NormalizeAngle`: wraps to `[-π, π)`.
fn normalize_angle(rad: f64) -> f64 {
    positive_modulo(rad + PI, 2.0 * PI) - PI
}

/// `ComputeHeadingAccuracy`: `1 − min(|Δθ|, 2π − |Δθ|) / π` after wrapping both headings to `[-π, π)`, in
/// `[0, 1]`, with the official `f32` / `f64` mix.
pub fn heading_accuracy(pred_yaw_rad: f32, gt_yaw_rad: f32) -> f32 {
    let pd = normalize_angle(f64::from(pred_yaw_rad)) as f32;
    let gt = normalize_angle(f64::from(gt_yaw_rad)) as f32;
    let mut diff = (pd - gt).abs();
    if f64::from(diff) > PI {
        diff = (2.0 * PI - f64::from(diff)) as f32;
    }
    (1.0 - f64::from(diff) / PI).clamp(0.0, 1.0) as f32
}

/// `QuantizedWeight`: `round(iou · 10⁶)` in `f32`, half away from zero.
pub fn quantized_weight(iou: f32) -> i64 {
    (iou * MAX_WEIGHT).round() as i64
}

/// Vertices `0..n` that remember their insertion order and answer membership in O(1) (`OrderedSet`).
struct OrderedSet {
    member: Vec<bool>,
    items: Vec<usize>,
}

impl OrderedSet {
    fn new(n: usize) -> Self {
        Self {
            member: vec![false; n],
            items: Vec::with_capacity(n),
        }
    }

    fn clear(&mut self) {
        for &i in &self.items {
            self.member[i] = false;
        }
        self.items.clear();
    }

    fn insert(&mut self, i: usize) -> bool {
        let new = !self.member[i];
        if new {
            self.member[i] = true;
            self.items.push(i);
        }
        new
    }
}

/// Labels, the equality-subgraph neighbourhood and the alternating tree of one Kuhn–Munkres run.
struct Solver<'a> {
    n: usize,
    w: &'a [i64],
    lx: Vec<i64>,
    ly: Vec<i64>,
    col_of_row: Vec<Option<usize>>,
    row_of_col: Vec<Option<usize>>,
}

impl Solver<'_> {
    fn tight(&self, i: usize, j: usize) -> bool {
        self.lx[i] + self.ly[j] == self.w[i * self.n + j]
    }

    /// `AddNeighbours`: appends the columns tight with row `i` (tree position `pos`) to `nb`.
    fn add_neighbours(&self, i: usize, pos: usize, nb: &mut OrderedSet, parent_nb: &mut Vec<usize>) {
        for j in 0..self.n {
            if self.tight(i, j) && nb.insert(j) {
                parent_nb.push(pos);
            }
        }
    }

    /// `ImproveFeasibleLabeling`: lowers the tree rows and raises the tree columns by the least slack.
    fn improve_labels(&mut self, s: &[usize], t: &OrderedSet) {
        let mut a = i64::MAX;
        for &i in s {
            for j in (0..self.n).filter(|&j| !t.member[j]) {
                a = a.min(self.lx[i] + self.ly[j] - self.w[i * self.n + j]);
            }
        }
        for &i in s {
            self.lx[i] -= a;
        }
        for &j in &t.items {
            self.ly[j] += a;
        }
    }

    /// `AugmentMatching`: flips the alternating path from the last tree column back to the root.
    fn augment(&mut self, s: &[usize], t: &OrderedSet, parent_t: &[usize]) {
        let Some(&leaf) = t.items.last() else {
            return;
        };
        let mut j = Some(leaf);
        for k in (0..t.items.len()).rev() {
            if Some(t.items[k]) != j {
                continue;
            }
            let pos = parent_t[k];
            let i = s[pos];
            let previous = self.col_of_row[i];
            self.col_of_row[i] = Some(t.items[k]);
            self.row_of_col[t.items[k]] = Some(i);
            j = previous;
            if pos == 0 {
                return;
            }
        }
    }

    /// Grows an alternating tree from the free row `root` until the matching can be augmented.
    fn grow_and_augment(&mut self, root: usize, nb: &mut OrderedSet, parent_nb: &mut Vec<usize>) {
        let mut s = vec![root];
        let mut t = OrderedSet::new(self.n);
        let mut parent_t = Vec::new();
        nb.clear();
        parent_nb.clear();
        self.add_neighbours(root, 0, nb, parent_nb);
        loop {
            if nb.items.len() == t.items.len() {
                self.improve_labels(&s, &t);
                nb.clear();
                parent_nb.clear();
                for (pos, &i) in s.iter().enumerate() {
                    self.add_neighbours(i, pos, nb, parent_nb);
                }
            }
            let Some(jj) = nb.items.iter().position(|&j| !t.member[j]) else {
                return; // unreachable for a complete bipartite graph
            };
            let j = nb.items[jj];
            t.insert(j);
            parent_t.push(parent_nb[jj]);
            match self.row_of_col[j] {
                None => {
                    self.augment(&s, &t, &parent_t);
                    return;
                }
                Some(z) => {
                    s.push(z);
                    self.add_neighbours(z, s.len() - 1, nb, parent_nb);
                }
            }
        }
    }
}

/// A maximum-weight perfect matching of the complete bipartite graph with non-negative integer weights
/// `weights[i * n + j]` (`Hungarian`): `result[i]` is the column of row `i`.
///
/// The rows are rooted in index order, neighbourhoods are scanned in column order and the first unvisited
/// neighbour is taken, as in the official implementation, so among matchings of equal total weight the same one
/// is returned. `weights.len()` must be `n * n` (otherwise the identity is returned).
pub fn max_weight_matching(n: usize, weights: &[i64]) -> Vec<usize> {
    if weights.len() != n * n {
        return (0..n).collect();
    }
    let mut solver = Solver {
        n,
        w: weights,
        lx: (0..n)
            .map(|i| weights[i * n..(i + 1) * n].iter().copied().fold(0, i64::max))
            .collect(),
        ly: vec![0; n],
        col_of_row: vec![None; n],
        row_of_col: vec![None; n],
    };
    let mut nb = OrderedSet::new(n);
    let mut parent_nb = Vec::with_capacity(n);
    while let Some(root) = solver.col_of_row.iter().position(Option::is_none) {
        let before = solver.col_of_row.iter().filter(|c| c.is_some()).count();
        solver.grow_and_augment(root, &mut nb, &mut parent_nb);
        if solver.col_of_row.iter().filter(|c| c.is_some()).count() == before {
            break; // no progress: cannot happen with finite weights
        }
    }
    solver
        .col_of_row
        .iter()
        .enumerate()
        .map(|(i, c)| c.unwrap_or(i))
        .collect()
}

/// `HungarianMatcher::Match` on a prediction subset: `matchable[p * g + j]` / `weights[p * g + j]` for
/// prediction `p` (an index into the frame's predictions) and ground truth `j < g`. Returns, per subset entry,
/// the matched ground truth, and per ground truth the matched subset position.
pub(crate) fn match_subset(
    subset: &[usize],
    g: usize,
    matchable: &[bool],
    weights: &[i64],
) -> (Vec<Option<usize>>, Vec<Option<usize>>) {
    let mut pd = vec![None; subset.len()];
    let mut gt = vec![None; g];
    if subset.is_empty()
        || g == 0
        || !subset
            .iter()
            .any(|&p| matchable[p * g..(p + 1) * g].contains(&true))
    {
        return (pd, gt);
    }
    let n = subset.len().max(g);
    let mut edges = vec![0i64; n * n];
    for (i, &p) in subset.iter().enumerate() {
        for j in 0..g {
            if matchable[p * g + j] {
                edges[i * n + j] = weights[p * g + j];
            }
        }
    }
    let perm = max_weight_matching(n, &edges);
    for (i, &p) in subset.iter().enumerate() {
        let j = perm[i];
        if j < g {
            let ok = matchable[p * g + j];
            pd[i] = ok.then_some(j);
            gt[j] = ok.then_some(i);
        }
    }
    (pd, gt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn brute_force_best(n: usize, w: &[i64]) -> i64 {
        fn rec(i: usize, n: usize, w: &[i64], used: &mut Vec<bool>) -> i64 {
            if i == n {
                return 0;
            }
            let mut best = i64::MIN;
            for j in 0..n {
                if !used[j] {
                    used[j] = true;
                    best = best.max(w[i * n + j] + rec(i + 1, n, w, used));
                    used[j] = false;
                }
            }
            best
        }
        rec(0, n, w, &mut vec![false; n])
    }

    #[test]
    fn matching_is_optimal_on_small_matrices() {
        let mut state = 12345u64;
        for n in 1..=6 {
            for _ in 0..40 {
                let w: Vec<i64> = (0..n * n)
                    .map(|_| {
                        state = state
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        let v = (state >> 33) % 5;
                        if v < 2 { 0 } else { (v * 250_000) as i64 }
                    })
                    .collect();
                let perm = max_weight_matching(n, &w);
                let mut seen = vec![false; n];
                for &j in &perm {
                    assert!(!seen[j], "not a permutation: {perm:?}");
                    seen[j] = true;
                }
                let total: i64 = perm.iter().enumerate().map(|(i, &j)| w[i * n + j]).sum();
                assert_eq!(total, brute_force_best(n, &w), "{w:?}");
            }
        }
    }

    #[test]
    fn matching_prefers_the_larger_total_over_the_greedy_choice() {
        // Row 0 likes column 0 most, but 0→1 and 1→0 give 0.8 + 0.9 > 0.95 + 0.
        let w = [950_000, 800_000, 900_000, 0];
        assert_eq!(max_weight_matching(2, &w), vec![1, 0]);
    }

    #[test]
    fn heading_accuracy_wraps_and_clamps() {
        assert_eq!(heading_accuracy(0.3, 0.3), 1.0);
        assert!(heading_accuracy(0.0, std::f32::consts::PI).abs() < 1e-6);
        let near_wrap = heading_accuracy(3.1, -3.1);
        assert!((near_wrap - (1.0 - (2.0 * std::f32::consts::PI - 6.2) / std::f32::consts::PI)).abs() < 1e-5);
        assert!((heading_accuracy(0.5 + 4.0 * std::f32::consts::PI, 0.5) - 1.0).abs() < 1e-5);
        assert!((heading_accuracy(std::f32::consts::FRAC_PI_2, 0.0) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn iou_guards_degenerate_boxes() {
        let a = Box3d::new(Point3::new(0.0, 0.0, 0.0), [2.0, 4.0, 1.5], 0.0);
        assert!((waymo_iou_3d(&a, &a) - 1.0).abs() < 1e-6);
        let thin = Box3d::new(Point3::new(0.0, 0.0, 0.0), [2.0, 4.0, 0.01], 0.0);
        assert_eq!(waymo_iou_3d(&thin, &thin), 0.0);
        let huge = Box3d::new(Point3::new(0.0, 0.0, 0.0), [2.0, 1e6, 1.0], 0.0);
        assert_eq!(waymo_iou_3d(&huge, &huge), 0.0);
    }

    #[test]
    fn quantised_weight_rounds_half_away() {
        assert_eq!(quantized_weight(0.7), 700_000);
        assert_eq!(quantized_weight(1.0), 1_000_000);
        assert_eq!(quantized_weight(0.0), 0);
    }
}
