//! The DBSCAN phases on a built grid: core marking, core-first ordering inside cells, cell connectivity,
//! cluster numbering, border assignment and the scatter back to input order.
//!
//! Every distance is computed in f64 from the f32 coordinates, summing the squared differences in axis order,
//! and compared with `<= eps^2`: the same arithmetic as scikit-learn's kd-tree on float64 input, so boundary
//! cases (points exactly eps apart) agree.

use super::BorderRule;
use super::grid::{
    CORE_BIT, CellCore, Pt, Workspace, rows_per_cell, run_blocks, split_by_blocks, split_points_by_blocks,
};

/// Squared distance in f64.
#[inline(always)]
pub(crate) fn dist2<const D: usize>(a: &[f32; D], b: &[f32; D]) -> f64 {
    let mut s = 0.0f64;
    for k in 0..D {
        let t = a[k] as f64 - b[k] as f64;
        s += t * t;
    }
    s
}

/// Squared distance from `p` to the box `[lo, hi]` (0 inside).
#[inline(always)]
fn box_dist2<const D: usize>(p: &[f32; D], lo: &[f32; D], hi: &[f32; D]) -> f64 {
    let mut s = 0.0f64;
    for k in 0..D {
        let t = (lo[k] as f64 - p[k] as f64)
            .max(p[k] as f64 - hi[k] as f64)
            .max(0.0);
        s += t * t;
    }
    s
}

/// Squared distance between two boxes (0 when they overlap).
#[inline(always)]
fn box_box_dist2<const D: usize>(a: &CellCore<D>, b: &CellCore<D>) -> f64 {
    let mut s = 0.0f64;
    for k in 0..D {
        let t = (a.lo[k] as f64 - b.hi[k] as f64)
            .max(b.lo[k] as f64 - a.hi[k] as f64)
            .max(0.0);
        s += t * t;
    }
    s
}

/// Adds the points of `slice` within eps of `p` to `count`, stopping once `count` reaches `min`.
#[inline(always)]
fn count_within<const D: usize>(
    slice: &[Pt<D>],
    p: &[f32; D],
    eps2: f64,
    mut count: usize,
    min: usize,
) -> usize {
    for q in slice {
        if dist2(p, &q.p) <= eps2 {
            count += 1;
            if count >= min {
                return count;
            }
        }
    }
    count
}

impl<const D: usize> CellCore<D> {
    fn empty() -> Self {
        Self {
            ncore: 0,
            min_index: u32::MAX,
            lo: [f32::INFINITY; D],
            hi: [f32::NEG_INFINITY; D],
        }
    }
}

/// Read-only grid data shared by the threads of a phase.
struct Grid<'a, const D: usize> {
    pts: &'a [Pt<D>],
    cell_start: &'a [u32],
    rows: &'a [[u32; 2]],
}

impl<const D: usize> Grid<'_, D> {
    #[inline(always)]
    fn range(&self, c: usize) -> (usize, usize) {
        (self.cell_start[c] as usize, self.cell_start[c + 1] as usize)
    }

    #[inline(always)]
    fn rows_of(&self, c: usize) -> &[[u32; 2]] {
        let r = rows_per_cell(D);
        &self.rows[c * r..(c + 1) * r]
    }

    /// Core test of the points of one sparse cell.
    fn mark_sparse_cell(&self, c: usize, out: &mut [bool], eps2: f64, min: usize) {
        let (s, e) = self.range(c);
        for (i, flag) in (s..e).zip(out.iter_mut()) {
            let p = &self.pts[i].p;
            let mut count = e - s;
            for (r, row) in self.rows_of(c).iter().enumerate() {
                let (a, b) = (
                    self.cell_start[row[0] as usize] as usize,
                    self.cell_start[row[1] as usize] as usize,
                );
                if row[0] == row[1] {
                    continue;
                }
                if r == 0 {
                    // The own row holds the own cell, already counted in full.
                    count = count_within(&self.pts[a..s], p, eps2, count, min);
                    if count < min {
                        count = count_within(&self.pts[e..b], p, eps2, count, min);
                    }
                } else {
                    count = count_within(&self.pts[a..b], p, eps2, count, min);
                }
                if count >= min {
                    break;
                }
            }
            *flag = count >= min;
        }
    }
}

impl<const D: usize> Workspace<D> {
    fn grid(&self) -> Grid<'_, D> {
        Grid {
            pts: &self.pts,
            cell_start: &self.cell_start,
            rows: &self.rows,
        }
    }

    /// Marks core points (in cell order) into `self.core`: dense cells entirely, sparse cells point by point.
    pub(crate) fn mark_core(&mut self, eps2: f64, min: usize) {
        self.core.clear();
        self.core.resize(self.pts.len(), false);
        let grid = Grid {
            pts: &self.pts,
            cell_start: &self.cell_start,
            rows: &self.rows,
        };
        let chunks = split_points_by_blocks(&mut self.core, &self.blocks, &self.cell_start);
        let items: Vec<_> = self.blocks.iter().copied().zip(chunks).collect();
        run_blocks(items, |(block, out)| {
            let base = grid.cell_start[block[0] as usize] as usize;
            for c in block[0] as usize..block[1] as usize {
                let (s, e) = grid.range(c);
                let own = &mut out[s - base..e - base];
                if e - s >= min {
                    own.fill(true);
                } else {
                    grid.mark_sparse_cell(c, own, eps2, min);
                }
            }
        });
    }

    /// Tags core points, moves them to the front of their cell and records per-cell core facts.
    pub(crate) fn order_core_first(&mut self) {
        self.cell_core.clear();
        self.cell_core.resize(self.ncells(), CellCore::empty());
        let (core, cell_start) = (&self.core, &self.cell_start);
        let pchunks = split_points_by_blocks(&mut self.pts, &self.blocks, cell_start);
        let cchunks = split_by_blocks(&mut self.cell_core, &self.blocks, 1);
        let items: Vec<_> = self
            .blocks
            .iter()
            .copied()
            .zip(pchunks.into_iter().zip(cchunks))
            .collect();
        run_blocks(items, |(block, (pts, infos))| {
            let base = cell_start[block[0] as usize] as usize;
            for (c, info) in (block[0] as usize..block[1] as usize).zip(infos.iter_mut()) {
                let (s, e) = (cell_start[c] as usize, cell_start[c + 1] as usize);
                let cell = &mut pts[s - base..e - base];
                let mut ncore = 0u32;
                for (q, &f) in cell.iter_mut().zip(&core[s..e]) {
                    if f {
                        q.tag |= CORE_BIT;
                        ncore += 1;
                    }
                }
                if ncore > 0 && (ncore as usize) < cell.len() {
                    // Core first, each group in input-index order (the tags carry the index).
                    cell.sort_unstable_by_key(|q| (q.tag & CORE_BIT == 0, q.tag));
                }
                info.ncore = ncore;
                for q in &cell[..ncore as usize] {
                    info.min_index = info.min_index.min(q.index());
                    for k in 0..D {
                        info.lo[k] = info.lo[k].min(q.p[k]);
                        info.hi[k] = info.hi[k].max(q.p[k]);
                    }
                }
            }
        });
    }

    /// Unions neighbouring core cells that hold a pair of core points within eps.
    pub(crate) fn connect(&mut self, eps2: f64) {
        self.uf.reset(self.ncells());
        let grid = self.grid();
        let (cc, uf) = (&self.cell_core, &self.uf);
        let items: Vec<[u32; 2]> = self.blocks.clone();
        run_blocks(items, |block| {
            for a in block[0] as usize..block[1] as usize {
                if cc[a].ncore == 0 {
                    continue;
                }
                let sa = grid.cell_start[a] as usize;
                let core_a = &grid.pts[sa..sa + cc[a].ncore as usize];
                for row in grid.rows_of(a) {
                    for b in (row[0] as usize).max(a + 1)..row[1] as usize {
                        let info = &cc[b];
                        if info.ncore == 0
                            || box_box_dist2(&cc[a], info) > eps2
                            || uf.same(a as u32, b as u32)
                        {
                            continue;
                        }
                        let sb = grid.cell_start[b] as usize;
                        let core_b = &grid.pts[sb..sb + info.ncore as usize];
                        if any_pair_within(core_a, core_b, info, eps2) {
                            uf.union(a as u32, b as u32);
                        }
                    }
                }
            }
        });
    }

    /// Numbers the connected components by their smallest core-point index; returns their count.
    pub(crate) fn number_clusters(&mut self) -> usize {
        let ncells = self.ncells();
        self.root_min.clear();
        self.root_min.resize(ncells, u32::MAX);
        for c in 0..ncells {
            if self.cell_core[c].ncore > 0 {
                let r = self.uf.find(c as u32) as usize;
                self.root_min[r] = self.root_min[r].min(self.cell_core[c].min_index);
            }
        }
        self.root_order.clear();
        for (r, &m) in self.root_min.iter().enumerate() {
            if m != u32::MAX {
                self.root_order.push((m, r as u32));
            }
        }
        self.root_order.sort_unstable();
        for (id, &(_, r)) in self.root_order.iter().enumerate() {
            self.root_min[r as usize] = id as u32;
        }
        self.cell_cluster.clear();
        for c in 0..ncells {
            let id = if self.cell_core[c].ncore > 0 {
                self.root_min[self.uf.find(c as u32) as usize] as i32
            } else {
                -1
            };
            self.cell_cluster.push(id);
        }
        self.root_order.len()
    }

    /// Labels every point in cell order: core points by their cell's cluster, the rest by `rule` (or noise).
    pub(crate) fn label_points(&mut self, eps2: f64, rule: BorderRule) {
        self.sorted_labels.clear();
        self.sorted_labels.resize(self.pts.len(), -1);
        let grid = Grid {
            pts: &self.pts,
            cell_start: &self.cell_start,
            rows: &self.rows,
        };
        let (cc, clusters) = (&self.cell_core, &self.cell_cluster);
        let chunks = split_points_by_blocks(&mut self.sorted_labels, &self.blocks, &self.cell_start);
        let items: Vec<_> = self.blocks.iter().copied().zip(chunks).collect();
        run_blocks(items, |(block, out)| {
            let base = grid.cell_start[block[0] as usize] as usize;
            for c in block[0] as usize..block[1] as usize {
                let (s, e) = grid.range(c);
                let ncore = cc[c].ncore as usize;
                out[s - base..s - base + ncore].fill(clusters[c]);
                for i in s + ncore..e {
                    let p = &grid.pts[i].p;
                    out[i - base] = match rule {
                        BorderRule::NearestCore => border_nearest(&grid, cc, clusters, c, p, eps2),
                        BorderRule::SklearnOrder => border_first(&grid, cc, clusters, c, p, eps2),
                    };
                }
            }
        });
    }

    /// Writes labels and core flags back in input order.
    pub(crate) fn scatter(&self, labels: &mut [i32], core: &mut [bool]) {
        for (q, &l) in self.pts.iter().zip(&self.sorted_labels) {
            let i = q.index() as usize;
            labels[i] = l;
            core[i] = q.tag & CORE_BIT != 0;
        }
    }
}

/// Whether some point of `a` lies within eps of some point of `b` (early exit; `info` bounds `b`).
#[inline]
fn any_pair_within<const D: usize>(a: &[Pt<D>], b: &[Pt<D>], info: &CellCore<D>, eps2: f64) -> bool {
    for p in a {
        if box_dist2(&p.p, &info.lo, &info.hi) > eps2 {
            continue;
        }
        for q in b {
            if dist2(&p.p, &q.p) <= eps2 {
                return true;
            }
        }
    }
    false
}

/// Lexicographic "less than" on coordinates (the tie-break of [`BorderRule::NearestCore`]).
#[inline]
fn lex_less<const D: usize>(a: &[f32; D], b: &[f32; D]) -> bool {
    for k in 0..D {
        if a[k] != b[k] {
            return a[k] < b[k];
        }
    }
    false
}

/// The cluster of the nearest core point within eps, ties to the lexicographically smallest core point.
fn border_nearest<const D: usize>(
    grid: &Grid<'_, D>,
    cc: &[CellCore<D>],
    clusters: &[i32],
    c: usize,
    p: &[f32; D],
    eps2: f64,
) -> i32 {
    let (mut best_d, mut best_q, mut best) = (f64::INFINITY, [0.0f32; D], -1);
    for row in grid.rows_of(c) {
        for b in row[0] as usize..row[1] as usize {
            let info = &cc[b];
            if info.ncore == 0 {
                continue;
            }
            let bd = box_dist2(p, &info.lo, &info.hi);
            if bd > eps2 || bd > best_d {
                continue;
            }
            let sb = grid.cell_start[b] as usize;
            for q in &grid.pts[sb..sb + info.ncore as usize] {
                let d = dist2(p, &q.p);
                if d <= eps2 && (d < best_d || (d == best_d && lex_less(&q.p, &best_q))) {
                    (best_d, best_q, best) = (d, q.p, clusters[b]);
                }
            }
        }
    }
    best
}

/// The smallest-numbered cluster with a core point within eps: scikit-learn's outcome, since its BFS expands
/// clusters in the order of their smallest core index and a border point keeps the first cluster reaching it.
fn border_first<const D: usize>(
    grid: &Grid<'_, D>,
    cc: &[CellCore<D>],
    clusters: &[i32],
    c: usize,
    p: &[f32; D],
    eps2: f64,
) -> i32 {
    let mut best = i32::MAX;
    for row in grid.rows_of(c) {
        for b in row[0] as usize..row[1] as usize {
            let info = &cc[b];
            if info.ncore == 0 || clusters[b] >= best || box_dist2(p, &info.lo, &info.hi) > eps2 {
                continue;
            }
            let sb = grid.cell_start[b] as usize;
            if grid.pts[sb..sb + info.ncore as usize]
                .iter()
                .any(|q| dist2(p, &q.p) <= eps2)
            {
                best = clusters[b];
            }
        }
    }
    if best == i32::MAX { -1 } else { best }
}
