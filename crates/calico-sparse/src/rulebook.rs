//! Rulebooks: for every kernel offset of a convolution, the pairs (input row, output row) it connects, built
//! with the hash map of the active sites; and the strided output sites as spconv 2.x defines them.
//!
//! The pairs are stored twice over (once for a submanifold convolution, whose transpose is its mirror image):
//! grouped by the output rows they write, for the forward, and by the input rows, for the input gradient.
//! Each grouping is split into fixed pieces of [`PIECE_ROWS`] destination rows, then by kernel offset, and
//! sorted by destination row inside. The pieces are the work units of the CPU kernels: one thread writes a
//! piece's rows, adding the offsets in their order, so the result does not depend on the thread count.

use std::sync::{Arc, Mutex};

use candle_core::Device;
use rayon::prelude::*;

use crate::Result;
use crate::geometry::MAX_KERNEL;
use crate::geometry::{ConvGeometry, ConvKind};
use crate::sites::{Sites, linear_key};

/// Destination rows per work piece of the kernels and of the rulebook builder.
pub(crate) const PIECE_ROWS: usize = 512;

/// Which way a rulebook is applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Direction {
    /// Input sites to output sites (`SubMConv3d`, `SparseConv3d`).
    Forward,
    /// Output sites back to input sites (`SparseInverseConv3d`).
    Inverse,
}

/// Pairs (source row, destination row) grouped by piece of destination rows, then by kernel offset.
#[derive(Debug)]
pub(crate) struct PairList {
    kv: usize,
    n_dst: usize,
    /// `bounds[piece · kv + k] .. bounds[piece · kv + k + 1]`: the pairs of one piece and offset.
    bounds: Vec<usize>,
    src: Vec<u32>,
    dst: Vec<u32>,
}

impl PairList {
    /// Enumerates, for every destination row and every offset `k` of `ks` (the other offsets stay empty), the
    /// source row `find(dst, k)` (if any), in parallel over pieces of destination rows.
    fn build(
        n_dst: usize,
        kv: usize,
        ks: std::ops::Range<usize>,
        find: impl Fn(usize, usize) -> Option<u32> + Sync,
    ) -> Self {
        let pieces: Vec<(Vec<usize>, Vec<u32>, Vec<u32>)> = (0..n_dst.div_ceil(PIECE_ROWS))
            .into_par_iter()
            .map(|p| {
                let rows = p * PIECE_ROWS..((p + 1) * PIECE_ROWS).min(n_dst);
                let (mut ends, mut src, mut dst) = (Vec::with_capacity(kv), Vec::new(), Vec::new());
                for k in 0..kv {
                    if ks.contains(&k) {
                        for row in rows.clone() {
                            if let Some(s) = find(row, k) {
                                src.push(s);
                                dst.push(row as u32);
                            }
                        }
                    }
                    ends.push(src.len());
                }
                (ends, src, dst)
            })
            .collect();
        Self::concat(n_dst, kv, pieces)
    }

    /// The list of pieces given as (slot ends relative to the piece, sources, destinations), in piece order.
    fn concat(n_dst: usize, kv: usize, pieces: Vec<(Vec<usize>, Vec<u32>, Vec<u32>)>) -> Self {
        let total = pieces.iter().map(|p| p.1.len()).sum();
        let mut list = PairList {
            kv,
            n_dst,
            bounds: Vec::with_capacity(pieces.len() * kv + 1),
            src: Vec::with_capacity(total),
            dst: Vec::with_capacity(total),
        };
        list.bounds.push(0);
        for (ends, src, dst) in pieces {
            let base = list.src.len();
            list.bounds.extend(ends.iter().map(|e| base + e));
            list.src.extend_from_slice(&src);
            list.dst.extend_from_slice(&dst);
        }
        list
    }

    /// The same pairs with source and destination swapped, offset `k` moved to `kmap(k)`, regrouped by piece
    /// of the new destination rows (`n_dst` of them) and sorted inside each slot: a counting sort, no lookup.
    fn transpose(&self, n_dst: usize, kmap: impl Fn(usize) -> usize) -> Self {
        let (kv, slots) = (self.kv, n_dst.div_ceil(PIECE_ROWS) * self.kv);
        let old_slots = self.bounds.len() - 1;
        let slot_of = |new_dst: u32, k: usize| (new_dst as usize / PIECE_ROWS) * kv + kmap(k);
        let mut bounds = vec![0usize; slots + 1];
        for i in 0..old_slots {
            for &s in &self.src[self.bounds[i]..self.bounds[i + 1]] {
                bounds[slot_of(s, i % kv) + 1] += 1;
            }
        }
        for i in 0..slots {
            bounds[i + 1] += bounds[i];
        }
        let mut cursor = bounds.clone();
        let mut pairs = vec![(0u32, 0u32); self.src.len()];
        for i in 0..old_slots {
            let (a, b) = (self.bounds[i], self.bounds[i + 1]);
            for (&s, &d) in self.src[a..b].iter().zip(&self.dst[a..b]) {
                let slot = slot_of(s, i % kv);
                pairs[cursor[slot]] = (s, d);
                cursor[slot] += 1;
            }
        }
        // Each slot holds every new destination at most once, so sorting by it gives one order.
        let mut rest = &mut pairs[..];
        let mut parts = Vec::with_capacity(slots);
        for i in 0..slots {
            let (part, tail) = rest.split_at_mut(bounds[i + 1] - bounds[i]);
            parts.push(part);
            rest = tail;
        }
        parts.into_par_iter().for_each(|part| part.sort_unstable());
        PairList {
            kv,
            n_dst,
            bounds,
            src: pairs.iter().map(|p| p.1).collect(),
            dst: pairs.iter().map(|p| p.0).collect(),
        }
    }

    /// A submanifold list from the pairs of the offsets before the centre (`lower`): the centre maps every row
    /// to itself, and each offset after it is the transpose of its mirror image `kv − 1 − k`.
    fn submanifold(lower: PairList) -> Self {
        let (n, kv) = (lower.n_dst, lower.kv);
        let centre = kv / 2;
        let upper = lower.transpose(n, |k| kv - 1 - k);
        let pieces = (0..n.div_ceil(PIECE_ROWS))
            .into_par_iter()
            .map(|p| {
                let (mut ends, mut src, mut dst) = (Vec::with_capacity(kv), Vec::new(), Vec::new());
                for k in 0..kv {
                    let from = if k < centre { &lower } else { &upper };
                    if k == centre {
                        let rows = (p * PIECE_ROWS) as u32..((p + 1) * PIECE_ROWS).min(n) as u32;
                        src.extend(rows.clone());
                        dst.extend(rows);
                    } else {
                        let i = p * kv + k;
                        let (a, b) = (from.bounds[i], from.bounds[i + 1]);
                        src.extend_from_slice(&from.src[a..b]);
                        dst.extend_from_slice(&from.dst[a..b]);
                    }
                    ends.push(src.len());
                }
                (ends, src, dst)
            })
            .collect();
        Self::concat(n, kv, pieces)
    }
}

/// A [`PairList`] read with its offsets in order or mirrored (`k -> kv − 1 − k`): the transpose of a
/// submanifold rulebook is its mirror image.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ListView<'a> {
    list: &'a PairList,
    mirror: bool,
}

impl ListView<'_> {
    /// Kernel offsets.
    pub(crate) fn kv(&self) -> usize {
        self.list.kv
    }

    /// Destination rows.
    pub(crate) fn n_dst(&self) -> usize {
        self.list.n_dst
    }

    /// Work pieces (of [`PIECE_ROWS`] destination rows).
    pub(crate) fn pieces(&self) -> usize {
        self.list.n_dst.div_ceil(PIECE_ROWS)
    }

    /// The (source, destination) rows of one piece and offset, sorted by destination.
    #[inline]
    pub(crate) fn slot(&self, piece: usize, k: usize) -> (&[u32], &[u32]) {
        let k = if self.mirror { self.list.kv - 1 - k } else { k };
        let i = piece * self.list.kv + k;
        let (a, b) = (self.list.bounds[i], self.list.bounds[i + 1]);
        (&self.list.src[a..b], &self.list.dst[a..b])
    }

    /// The number of pairs of offset `k`.
    pub(crate) fn count(&self, k: usize) -> usize {
        (0..self.pieces()).map(|p| self.slot(p, k).0.len()).sum()
    }
}

/// The pairs of one convolution on one set of input sites, and its output sites.
///
/// Output sites: a submanifold convolution's are its input sites (the same `Arc`); a strided convolution's are
/// every site `o` with an active input at `o·stride − padding + r·dilation` for some kernel offset `r`
/// (spconv 2.x's `SparseConv3d`), sorted by `(batch, d0, d1, d2)`, whatever the input order.
#[derive(Debug)]
pub struct Rulebook {
    geometry: ConvGeometry,
    input: Arc<Sites>,
    output: Arc<Sites>,
    to_output: PairList,
    /// `None` for a submanifold convolution: the mirror image of `to_output`.
    to_input: Option<PairList>,
    generic: Mutex<Vec<(Device, Direction, Arc<crate::generic::GenericIndex>)>>,
}

impl Rulebook {
    /// Builds the rulebook of `geometry` on `input` (in parallel, deterministic).
    pub fn new(input: &Arc<Sites>, geometry: ConvGeometry) -> Result<Self> {
        let out_shape = geometry.output_shape(input.spatial_shape())?;
        let kv = geometry.kernel_volume();
        if geometry.kind() == ConvKind::Strided {
            let (output, to_output) = strided(input, &geometry, out_shape)?;
            let to_input = to_output.transpose(input.len(), |k| k);
            return Ok(Rulebook {
                geometry,
                input: input.clone(),
                output: Arc::new(output),
                to_output,
                to_input: Some(to_input),
                generic: Mutex::new(Vec::new()),
            });
        }
        let output = input.clone();
        let (in_shape, in_map) = (input.spatial_shape(), input.map());
        let (p, d) = (geometry.padding(), geometry.dilation());
        let offsets: Vec<[i64; 3]> = (0..kv)
            .map(|k| {
                let r = geometry.offset(k);
                [0, 1, 2].map(|a| (r[a] * d[a]) as i64 - p[a] as i64)
            })
            .collect();
        let out_coords = output.coords();
        // Output o, offset r reads input o − p + r·d.
        let find = |o: usize, k: usize| {
            let (c, off) = (out_coords[o], offsets[k]);
            let mut at = [c[0]; 4];
            for a in 0..3 {
                let i = c[a + 1] as i64 + off[a];
                if i < 0 || i >= in_shape[a] as i64 {
                    return None;
                }
                at[a + 1] = i as i32;
            }
            in_map.get(&linear_key(in_shape, at)).copied()
        };
        // Offset k pairs (i, o) exactly when its mirror kv − 1 − k pairs (o, i): look up half the offsets.
        let to_output = PairList::submanifold(PairList::build(output.len(), kv, 0..kv / 2, find));
        let to_input = None;
        Ok(Rulebook {
            geometry,
            input: input.clone(),
            output,
            to_output,
            to_input,
            generic: Mutex::new(Vec::new()),
        })
    }

    /// The convolution geometry.
    pub fn geometry(&self) -> &ConvGeometry {
        &self.geometry
    }

    /// The input sites.
    pub fn input(&self) -> &Arc<Sites> {
        &self.input
    }

    /// The output sites (the input's own `Arc` for a submanifold convolution).
    pub fn output(&self) -> &Arc<Sites> {
        &self.output
    }

    /// The (input row, output row) pairs of kernel offset `k`, sorted by output row; empty past the kernel.
    pub fn pairs(&self, k: usize) -> Vec<(usize, usize)> {
        let view = self.view(Direction::Forward);
        if k >= view.kv() {
            return Vec::new();
        }
        (0..view.pieces())
            .flat_map(|p| {
                let (s, d) = view.slot(p, k);
                s.iter().zip(d).map(|(&s, &d)| (s as usize, d as usize))
            })
            .collect()
    }

    /// The number of pairs over all offsets.
    pub fn num_pairs(&self) -> usize {
        self.to_output.src.len()
    }

    /// The pairs read by the op going `dir`, grouped by the rows that op writes.
    pub(crate) fn view(&self, dir: Direction) -> ListView<'_> {
        match (dir, &self.to_input) {
            (Direction::Forward, _) => ListView {
                list: &self.to_output,
                mirror: false,
            },
            (Direction::Inverse, Some(list)) => ListView { list, mirror: false },
            (Direction::Inverse, None) => ListView {
                list: &self.to_output,
                mirror: true,
            },
        }
    }

    /// The device-generic index tensors of direction `dir` on `device`, made once per device.
    pub(crate) fn generic_index(
        &self,
        dir: Direction,
        device: &Device,
    ) -> Result<Arc<crate::generic::GenericIndex>> {
        // Entries are only ever pushed whole, so a cache poisoned by a panicking thread is still valid.
        let mut cache = self.generic.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, _, idx)) = cache.iter().find(|(d, r, _)| *r == dir && d.same_device(device)) {
            return Ok(idx.clone());
        }
        let idx = Arc::new(crate::generic::GenericIndex::new(self.view(dir), device)?);
        cache.push((device.clone(), dir, idx.clone()));
        Ok(idx)
    }
}

/// The sorted output sites of a strided convolution and its pairs grouped by output piece, from one
/// enumeration of every (input, offset) and the output site it reaches, sorted: no hash lookup.
fn strided(input: &Sites, g: &ConvGeometry, out_shape: [usize; 3]) -> Result<(Sites, PairList)> {
    let (k, s, p, d) = (g.kernel(), g.stride(), g.padding(), g.dilation());
    let [_, k1, k2] = k;
    let coords = input.coords();
    // (output key, offset, input row): unique, since an output and an offset determine the input.
    let mut hits: Vec<(u64, u32, u32)> = coords
        .par_chunks(PIECE_ROWS)
        .enumerate()
        .flat_map_iter(|(piece, rows)| {
            let mut hits = Vec::new();
            for (j, c) in rows.iter().enumerate() {
                // Per axis, the (offset, output coordinate) pairs this input reaches (kernels are at most
                // `MAX_KERNEL` wide).
                let mut axis = [[(0usize, 0i32); MAX_KERNEL]; 3];
                let mut n = [0usize; 3];
                for a in 0..3 {
                    for r in 0..k[a] {
                        let num = c[a + 1] as i64 + p[a] as i64 - (r * d[a]) as i64;
                        if num >= 0 && num % s[a] as i64 == 0 && num / (s[a] as i64) < out_shape[a] as i64 {
                            axis[a][n[a]] = (r, (num / s[a] as i64) as i32);
                            n[a] += 1;
                        }
                    }
                }
                let row = (piece * PIECE_ROWS + j) as u32;
                for &(r0, o0) in &axis[0][..n[0]] {
                    for &(r1, o1) in &axis[1][..n[1]] {
                        for &(r2, o2) in &axis[2][..n[2]] {
                            let key = linear_key(out_shape, [c[0], o0, o1, o2]);
                            hits.push((key, ((r0 * k1 + r1) * k2 + r2) as u32, row));
                        }
                    }
                }
            }
            hits
        })
        .collect();
    hits.par_sort_unstable();
    let mut keys: Vec<u64> = Vec::new();
    let kv = g.kernel_volume();
    let slot_count = |n_out: usize| n_out.div_ceil(PIECE_ROWS) * kv;
    let mut out_rows = Vec::with_capacity(hits.len());
    for h in &hits {
        if keys.last() != Some(&h.0) {
            keys.push(h.0);
        }
        out_rows.push((keys.len() - 1) as u32);
    }
    // A stable counting sort by (output piece, offset): hits are in output order, so each slot stays sorted.
    let slots = slot_count(keys.len());
    let slot = |o: u32, k: u32| (o as usize / PIECE_ROWS) * kv + k as usize;
    let mut bounds = vec![0usize; slots + 1];
    for (h, &o) in hits.iter().zip(&out_rows) {
        bounds[slot(o, h.1) + 1] += 1;
    }
    for i in 0..slots {
        bounds[i + 1] += bounds[i];
    }
    let mut cursor = bounds.clone();
    let (mut src, mut dst) = (vec![0u32; hits.len()], vec![0u32; hits.len()]);
    for (h, &o) in hits.iter().zip(&out_rows) {
        let at = &mut cursor[slot(o, h.1)];
        src[*at] = h.2;
        dst[*at] = o;
        *at += 1;
    }
    let list = PairList {
        kv,
        n_dst: keys.len(),
        bounds,
        src,
        dst,
    };
    Ok((
        Sites::from_sorted_keys(&keys, out_shape, input.batch_size())?,
        list,
    ))
}
