//! The eps-grid: points sorted by cell (radix sort on linear cell keys), cell ranges, and for each cell the
//! contiguous "rows" of neighbouring cells that may hold points within eps.
//!
//! Cells have side `eps / sqrt(D)` (shrunk by a relative 1e-6 so that rounding can never put two points more
//! than eps apart into one cell). Cell keys are linear, `c0 + n0 * (c1 + n1 * c2)`, so the cells whose first
//! coordinate lies in `c0 - 2 ..= c0 + 2` at fixed `(c1 + d1, c2 + d2)` are consecutive in sorted key order:
//! one neighbour row is one range of cells and so one range of sorted points. Any point within eps lies at
//! most two cells away on every axis, so `5^(D-1)` rows cover every neighbour.

use rayon::prelude::*;

use crate::points::Points;
use crate::{Error, Result};

/// Relative shrink of the cell side below `eps / sqrt(D)`; see the module docs.
const SIDE_SHRINK: f64 = 1.0 - 1e-6;
/// Bit that marks a core point in [`Pt::tag`].
pub(crate) const CORE_BIT: u32 = 1 << 31;
/// Largest number of points (indices keep the top bit free for [`CORE_BIT`]).
pub(crate) const MAX_POINTS: usize = (CORE_BIT - 1) as usize;

/// A point in cell order: its coordinates and its input index, with [`CORE_BIT`] once it is known to be core.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Pt<const D: usize> {
    pub(crate) p: [f32; D],
    pub(crate) tag: u32,
}

impl<const D: usize> Pt<D> {
    #[inline]
    pub(crate) fn index(&self) -> u32 {
        self.tag & !CORE_BIT
    }
}

/// Per-cell facts about its core points, filled after core marking.
#[derive(Clone, Copy, Debug)]
pub(crate) struct CellCore<const D: usize> {
    /// Number of core points; they come first in the cell's point range.
    pub(crate) ncore: u32,
    /// Smallest input index among the core points (`u32::MAX` when none).
    pub(crate) min_index: u32,
    /// Bounding box of the core points.
    pub(crate) lo: [f32; D],
    pub(crate) hi: [f32; D],
}

/// Reusable buffers of one DBSCAN dimension.
#[derive(Debug, Default)]
pub(crate) struct Workspace<const D: usize> {
    pub(crate) raw: Vec<[f32; D]>,
    keys: Vec<u64>,
    keys_tmp: Vec<u64>,
    wide: Vec<(u64, u32)>,
    pub(crate) pts: Vec<Pt<D>>,
    /// `cell_start[c]..cell_start[c + 1]` is cell `c`'s range in `pts`.
    pub(crate) cell_start: Vec<u32>,
    cell_key: Vec<u64>,
    /// `rows[c * R + r]` = half-open range of cells of neighbour row `r` of cell `c`.
    pub(crate) rows: Vec<[u32; 2]>,
    pub(crate) core: Vec<bool>,
    pub(crate) cell_core: Vec<CellCore<D>>,
    pub(crate) cell_cluster: Vec<i32>,
    pub(crate) root_min: Vec<u32>,
    pub(crate) root_order: Vec<(u32, u32)>,
    pub(crate) sorted_labels: Vec<i32>,
    /// Half-open cell ranges handed to the threads, balanced by point count.
    pub(crate) blocks: Vec<[u32; 2]>,
    pub(crate) uf: super::union_find::UnionFind,
}

/// Number of neighbour rows of a cell in `D` dimensions.
pub(crate) const fn rows_per_cell(d: usize) -> usize {
    if d == 2 { 5 } else { 25 }
}

/// The linear key layout of the grid.
struct Layout<const D: usize> {
    n: [u64; D],
}

impl<const D: usize> Workspace<D> {
    /// Copies the points (x, y for `D = 2`), rejecting any non-finite coordinate (z too in 2-D).
    pub(crate) fn load<P: Points + ?Sized>(&mut self, points: &P) -> Result<()> {
        let n = points.len();
        if n > MAX_POINTS {
            return Err(Error::TooManyPoints { n, max: MAX_POINTS });
        }
        self.raw.clear();
        self.raw.reserve(n);
        for i in 0..n {
            let xyz = points.xyz(i);
            // All three coordinates are checked, also in 2-D, so a cloud is valid or not whatever the dims.
            if let Some(&value) = xyz.iter().find(|v| !v.is_finite()) {
                return Err(Error::NonFinitePoint { index: i, value });
            }
            let mut p = [0.0f32; D];
            p.copy_from_slice(&xyz[..D]);
            self.raw.push(p);
        }
        Ok(())
    }

    /// Sorts the loaded points by cell and builds the cell ranges and neighbour rows.
    pub(crate) fn build(&mut self, eps: f64, threads: usize) -> Result<()> {
        let (min, inv_side, layout) = self.layout(eps)?;
        let n = self.raw.len();
        let max_key = layout.n.iter().product::<u64>() - 1;
        let key_bits = 64 - max_key.leading_zeros();
        // With keys of at most 32 bits, key and index share one u64 (`key << 32 | index`).
        let packed = key_bits <= 32;
        let key_of = |(i, p): (usize, &[f32; D])| {
            let mut key = 0u64;
            for k in (0..D).rev() {
                let c = ((p[k] as f64 - min[k]) * inv_side).floor().max(0.0) as u64;
                key = key * layout.n[k] + c.min(layout.n[k] - 1);
            }
            if packed { (key << 32) | i as u64 } else { key }
        };
        self.keys.clear();
        if threads > 1 {
            self.keys.par_extend(self.raw.par_iter().enumerate().map(key_of));
        } else {
            self.keys.extend(self.raw.iter().enumerate().map(key_of));
        }
        self.sort_points(key_bits, n, threads);
        self.make_cells();
        self.make_blocks(threads);
        self.make_rows(&layout);
        Ok(())
    }

    /// Bounding-box minimum, inverse cell side and grid dimensions.
    fn layout(&self, eps: f64) -> Result<([f64; D], f64, Layout<D>)> {
        let mut min = [f64::INFINITY; D];
        let mut max = [f64::NEG_INFINITY; D];
        for p in &self.raw {
            for k in 0..D {
                min[k] = min[k].min(p[k] as f64);
                max[k] = max[k].max(p[k] as f64);
            }
        }
        let side = eps / (D as f64).sqrt() * SIDE_SHRINK;
        let inv_side = 1.0 / side;
        let mut n = [1u64; D];
        let mut total = 1.0f64;
        for k in 0..D {
            let cells = ((max[k] - min[k]) * inv_side).floor() + 1.0;
            total *= cells;
            n[k] = cells as u64;
        }
        if total.is_nan() || total >= (1u64 << 62) as f64 {
            let extent_m = (0..D).map(|k| max[k] - min[k]).collect();
            return Err(Error::ExtentTooLarge { extent_m, eps_m: eps });
        }
        Ok((min, inv_side, Layout { n }))
    }

    /// Fills `pts` in (cell key, input index) order and leaves the sorted keys in `keys`.
    fn sort_points(&mut self, key_bits: u32, n: usize, threads: usize) {
        self.pts.clear();
        if key_bits <= 32 {
            radix_sort(&mut self.keys, &mut self.keys_tmp, 32, key_bits);
            let raw = &self.raw;
            let gather = |&k: &u64| {
                let i = (k & 0xffff_ffff) as u32;
                Pt {
                    p: raw[i as usize],
                    tag: i,
                }
            };
            if threads > 1 {
                self.pts.par_extend(self.keys.par_iter().map(gather));
                self.keys.par_iter_mut().for_each(|k| *k >>= 32);
            } else {
                self.pts.extend(self.keys.iter().map(gather));
                for k in self.keys.iter_mut() {
                    *k >>= 32;
                }
            }
        } else {
            self.wide.clear();
            self.wide
                .extend(self.keys.iter().enumerate().map(|(i, &k)| (k, i as u32)));
            self.wide.sort_unstable();
            let raw = &self.raw;
            self.pts.extend(self.wide.iter().map(|&(_, i)| Pt {
                p: raw[i as usize],
                tag: i,
            }));
            self.keys.clear();
            self.keys.extend(self.wide.iter().map(|&(k, _)| k));
        }
        debug_assert_eq!(self.pts.len(), n);
    }

    /// Cell ranges from the sorted keys.
    fn make_cells(&mut self) {
        self.cell_start.clear();
        self.cell_key.clear();
        let mut prev = None;
        for (i, &k) in self.keys.iter().enumerate() {
            if prev != Some(k) {
                self.cell_start.push(i as u32);
                self.cell_key.push(k);
                prev = Some(k);
            }
        }
        self.cell_start.push(self.keys.len() as u32);
    }

    /// Number of cells.
    pub(crate) fn ncells(&self) -> usize {
        self.cell_key.len()
    }

    /// Splits the cells into about `8 * threads` blocks of similar point counts (one block for one thread).
    fn make_blocks(&mut self, threads: usize) {
        self.blocks.clear();
        let ncells = self.ncells();
        if ncells == 0 {
            return;
        }
        let nblocks = if threads <= 1 {
            1
        } else {
            (8 * threads).min(ncells)
        };
        let target = self.pts.len().div_ceil(nblocks).max(1);
        let mut begin = 0usize;
        for c in 0..ncells {
            let end_pt = self.cell_start[c + 1] as usize;
            if end_pt - self.cell_start[begin] as usize >= target || c + 1 == ncells {
                self.blocks.push([begin as u32, c as u32 + 1]);
                begin = c + 1;
            }
        }
    }

    /// For every cell and every neighbour row, the range of cells in that row within two cells along axis 0.
    fn make_rows(&mut self, layout: &Layout<D>) {
        let r_per = rows_per_cell(D);
        let offsets = row_offsets(D);
        self.rows.clear();
        self.rows.resize(self.ncells() * r_per, [0, 0]);
        let keys = &self.cell_key;
        let chunks = split_by_blocks(&mut self.rows, &self.blocks, r_per);
        let items: Vec<_> = self.blocks.iter().copied().zip(chunks).collect();
        run_blocks(items, |(block, out)| {
            fill_rows::<D>(keys, layout, &offsets[..r_per], block, out)
        });
    }
}

/// Offsets `(d1, d2)` of the neighbour rows, nearest first (so early exits come sooner).
fn row_offsets(d: usize) -> [[i64; 2]; 25] {
    let mut out = [[0i64; 2]; 25];
    let mut n = 0;
    let range2: &[i64] = if d == 2 { &[0] } else { &[-2, -1, 0, 1, 2] };
    for &d2 in range2 {
        for d1 in -2..=2 {
            out[n] = [d1, d2];
            n += 1;
        }
    }
    out[..n].sort_by_key(|o| o[0].abs() + o[1].abs());
    out
}

fn fill_rows<const D: usize>(
    keys: &[u64],
    layout: &Layout<D>,
    offsets: &[[i64; 2]],
    block: [u32; 2],
    out: &mut [[u32; 2]],
) {
    let r_per = offsets.len();
    let n0 = layout.n[0] as i64;
    let n1 = if D > 1 { layout.n[1] as i64 } else { 1 };
    let n2 = if D > 2 { layout.n[2] as i64 } else { 1 };
    let first = keys[block[0] as usize] as i64;
    let (f1, f2) = ((first / n0) % n1, first / (n0 * n1));
    // One monotone cursor per row, started by binary search at the block's first cell.
    let mut cursor = [0usize; 25];
    for (r, o) in offsets.iter().enumerate() {
        // A lower bound of the row start of every cell of the block for which the row exists: the row's
        // (y, z), clamped lexicographically into the grid, with the axis-0 term left out.
        let (mut y, mut z) = (f1 + o[0], f2 + o[1]);
        if z < 0 {
            (y, z) = (0, 0);
        } else if z > n2 - 1 {
            (y, z) = (n1 - 1, n2 - 1);
        } else {
            y = y.clamp(0, n1 - 1);
        }
        let lo = n0 * (y + n1 * z);
        cursor[r] = keys.partition_point(|&k| (k as i64) < lo);
    }
    for c in block[0] as usize..block[1] as usize {
        let key = keys[c] as i64;
        let (c0, c1, c2) = (key % n0, (key / n0) % n1, key / (n0 * n1));
        let cell_rows = &mut out[(c - block[0] as usize) * r_per..][..r_per];
        for (r, o) in offsets.iter().enumerate() {
            let (y, z) = (c1 + o[0], c2 + o[1]);
            if y < 0 || y >= n1 || z < 0 || z >= n2 {
                cell_rows[r] = [0, 0];
                continue;
            }
            let base = n0 * (y + n1 * z);
            let (lo, hi) = (base + (c0 - 2).max(0), base + (c0 + 2).min(n0 - 1));
            let mut j = cursor[r];
            while j < keys.len() && (keys[j] as i64) < lo {
                j += 1;
            }
            cursor[r] = j;
            let mut e = j;
            while e < keys.len() && (keys[e] as i64) <= hi {
                e += 1;
            }
            cell_rows[r] = [j as u32, e as u32];
        }
    }
}

/// LSD radix sort of `v` on bits `shift .. shift + bits` (stable, 11-bit digits).
fn radix_sort(v: &mut Vec<u64>, tmp: &mut Vec<u64>, shift: u32, bits: u32) {
    const DIGIT: u32 = 11;
    tmp.clear();
    tmp.resize(v.len(), 0);
    let mut s = shift;
    while s < shift + bits {
        let mut count = [0usize; 1 << DIGIT];
        let mask = (1u64 << DIGIT) - 1;
        for &x in v.iter() {
            count[((x >> s) & mask) as usize] += 1;
        }
        let mut sum = 0;
        for c in count.iter_mut() {
            let here = *c;
            *c = sum;
            sum += here;
        }
        for &x in v.iter() {
            let d = ((x >> s) & mask) as usize;
            tmp[count[d]] = x;
            count[d] += 1;
        }
        std::mem::swap(v, tmp);
        s += DIGIT;
    }
}

/// Splits `data` into one mutable chunk per block, `per_cell` elements per cell.
pub(crate) fn split_by_blocks<'a, T>(
    mut data: &'a mut [T],
    blocks: &[[u32; 2]],
    per_cell: usize,
) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(blocks.len());
    for b in blocks {
        let (head, tail) = data.split_at_mut((b[1] - b[0]) as usize * per_cell);
        out.push(head);
        data = tail;
    }
    out
}

/// Splits per-point `data` (in cell order) into one chunk per block.
pub(crate) fn split_points_by_blocks<'a, T>(
    mut data: &'a mut [T],
    blocks: &[[u32; 2]],
    cell_start: &[u32],
) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(blocks.len());
    for b in blocks {
        let len = (cell_start[b[1] as usize] - cell_start[b[0] as usize]) as usize;
        let (head, tail) = data.split_at_mut(len);
        out.push(head);
        data = tail;
    }
    out
}

/// Runs `job` on every item, in parallel when there is more than one.
pub(crate) fn run_blocks<T: Send, F: Fn(T) + Sync + Send>(items: Vec<T>, job: F) {
    use rayon::iter::{IntoParallelIterator, ParallelIterator};
    if items.len() <= 1 {
        items.into_iter().for_each(job);
    } else {
        items.into_par_iter().for_each(job);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radix_sort_sorts_on_the_key_bits() {
        let mut v: Vec<u64> = [5u64, 3, 9, 3, 0, 1 << 20]
            .iter()
            .enumerate()
            .map(|(i, k)| (k << 32) | i as u64)
            .collect();
        let mut tmp = Vec::new();
        radix_sort(&mut v, &mut tmp, 32, 21);
        let keys: Vec<u64> = v.iter().map(|x| x >> 32).collect();
        assert_eq!(keys, vec![0, 3, 3, 5, 9, 1 << 20]);
        // Stable: equal keys keep index order.
        assert_eq!(v[1] & 0xffff_ffff, 1);
        assert_eq!(v[2] & 0xffff_ffff, 3);
    }

    #[test]
    fn rows_cover_all_cells_within_two() {
        let mut ws = Workspace::<2>::default();
        let pts: Vec<[f32; 3]> = (0..100)
            .map(|i| [(i % 10) as f32 * 0.5, (i / 10) as f32 * 0.5, 0.0])
            .collect();
        ws.load(&pts).unwrap();
        ws.build(0.75, 1).unwrap();
        assert_eq!(ws.cell_start.last().copied(), Some(100));
        let total: u32 = (0..ws.ncells())
            .map(|c| ws.cell_start[c + 1] - ws.cell_start[c])
            .sum();
        assert_eq!(total, 100);
        for r in &ws.rows {
            assert!(r[0] <= r[1]);
        }
    }
}

#[cfg(test)]
mod block_tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn rows_do_not_depend_on_blocks() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let pts: Vec<[f32; 3]> = (0..20_000)
            .map(|_| {
                [
                    rng.random_range(-30.0..30.0),
                    rng.random_range(-30.0..30.0),
                    rng.random_range(-2.0..2.0),
                ]
            })
            .collect();
        let mut one = Workspace::<3>::default();
        one.load(&pts).unwrap();
        one.build(0.5, 1).unwrap();
        let mut many = Workspace::<3>::default();
        many.load(&pts).unwrap();
        many.build(0.5, 4).unwrap();
        assert!(many.blocks.len() > 1);
        let norm = |r: [u32; 2]| if r[0] == r[1] { [0, 0] } else { r };
        let bad = (0..one.rows.len()).find(|&i| norm(one.rows[i]) != norm(many.rows[i]));
        assert_eq!(
            bad,
            None,
            "{:?}",
            bad.map(|i| (i / 25, i % 25, one.rows[i], many.rows[i]))
        );
    }
}
