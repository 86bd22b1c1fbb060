//! LSS lift + BEV pooling fused into one CPU custom op with its own backward.
//!
//! The composed path (`bev_pool`) materialises the frustum features `depth ⊗ context`
//! (`(bn, D, fh, fw, C)`: 638 MB for the nuScenes preset, plus as much again for each gradient) and
//! then `index_add`s them into the voxels. Here the op reads `depth (bn, D, fh, fw)` and the
//! channel-last context `(bn, fh, fw, C)` and writes the pooled `(n_voxels, C)` grid directly:
//! the frustum points are bucketed by voxel once per call (a stable counting sort, so the sum order
//! is fixed), and each voxel sums its points in parallel, race-free. The backward is a gather as
//! well, parallel over feature pixels (each owns its `D` points):
//! `d_ctx[q] = Σ_d depth[q, d] · g[voxel(q, d)]`, `d_depth[q, d] = ⟨g[voxel(q, d)], ctx[q]⟩`.
//! Points whose voxel index is `n_voxels` (outside the grid) are dropped.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Voxels per parallel work item of the forward.
const VOXEL_BLOCK: usize = 256;

/// The op: `(depth: (bn, D, fh, fw), ctx: (bn, fh, fw, C))` -> `(n_voxels, C)`.
#[derive(Debug, Clone)]
pub(crate) struct LiftPool {
    /// Voxel of every frustum point, in `(bn, D, fh, fw)` order; `n_voxels` = dropped.
    pub(crate) voxel: Arc<Vec<u32>>,
    pub(crate) n_voxels: usize,
    /// Depth bins `D`.
    pub(crate) d: usize,
    /// Feature pixels per image, `fh · fw`.
    pub(crate) hw: usize,
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("lift pool: {what} must be contiguous f32"),
    }
}

/// `(bn, D, fh·fw)` and `C` of the operands, checked against the indices.
fn dims(op: &LiftPool, ld: &Layout, lc: &Layout) -> candle_core::Result<(usize, usize, usize, usize)> {
    let (bn, d, fh, fw) = ld.shape().dims4()?;
    let (bn2, fh2, fw2, c) = lc.shape().dims4()?;
    if (bn, fh, fw) != (bn2, fh2, fw2) || op.voxel.len() != bn * d * fh * fw || (d, fh * fw) != (op.d, op.hw)
    {
        candle_core::bail!(
            "lift pool: depth {:?}, context {:?} and {} indices do not match",
            ld.shape(),
            lc.shape(),
            op.voxel.len()
        );
    }
    Ok((bn, d, fh * fw, c))
}

impl LiftPool {
    /// Pixel (row of the channel-last context) of frustum point `p`.
    #[inline]
    fn pixel(p: usize, d: usize, hw: usize) -> usize {
        (p / (d * hw)) * hw + p % hw
    }

    /// Points sorted by voxel (stable): `(offsets (n_voxels + 1), points)`.
    fn buckets(&self) -> (Vec<usize>, Vec<u32>) {
        let mut offsets = vec![0usize; self.n_voxels + 1];
        for &v in self.voxel.iter() {
            if (v as usize) < self.n_voxels {
                offsets[v as usize + 1] += 1;
            }
        }
        for i in 0..self.n_voxels {
            offsets[i + 1] += offsets[i];
        }
        let mut next = offsets.clone();
        let mut points = vec![0u32; offsets[self.n_voxels]];
        for (p, &v) in self.voxel.iter().enumerate() {
            if (v as usize) < self.n_voxels {
                points[next[v as usize]] = p as u32;
                next[v as usize] += 1;
            }
        }
        (offsets, points)
    }
}

impl CustomOp2 for LiftPool {
    fn name(&self) -> &'static str {
        "calico-lift-pool"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, d, hw, c) = dims(self, l1, l2)?;
        let (depth, ctx) = (slice(s1, l1, "depth")?, slice(s2, l2, "context")?);
        let (offsets, points) = self.buckets();
        let mut out = vec![0f32; self.n_voxels * c];
        out.par_chunks_mut(VOXEL_BLOCK * c.max(1))
            .enumerate()
            .for_each(|(blk, rows)| {
                for (i, row) in rows.chunks_mut(c.max(1)).enumerate() {
                    let v = blk * VOXEL_BLOCK + i;
                    for &p in &points[offsets[v]..offsets[v + 1]] {
                        let p = p as usize;
                        let w = depth[p];
                        let q = Self::pixel(p, d, hw);
                        row.iter_mut()
                            .zip(&ctx[q * c..(q + 1) * c])
                            .for_each(|(o, &x)| *o += w * x);
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((self.n_voxels, c))))
    }

    fn bwd(
        &self,
        depth: &Tensor,
        ctx: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let g = grad.contiguous()?;
        let op = LiftPoolGrad(self.clone());
        let both = g.apply_op2_no_bwd(&Tensor::cat(&[depth.flatten_all()?, ctx.flatten_all()?], 0)?, &op)?;
        let nd = depth.elem_count();
        let dd = both.narrow(0, 0, nd)?.reshape(depth.shape())?;
        let dc = both.narrow(0, nd, ctx.elem_count())?.reshape(ctx.shape())?;
        Ok((Some(dd), Some(dc)))
    }
}

/// `(g: (n_voxels, C), [depth | ctx] flat)` -> flat `[d_depth | d_ctx]`.
struct LiftPoolGrad(LiftPool);

impl CustomOp2 for LiftPoolGrad {
    fn name(&self) -> &'static str {
        "calico-lift-pool-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (nv, c) = l1.shape().dims2()?;
        let (g, both) = (slice(s1, l1, "gradient")?, slice(s2, l2, "operands")?);
        let np = self.0.voxel.len();
        if nv != self.0.n_voxels || c == 0 {
            candle_core::bail!(
                "lift pool backward: gradient {:?} for {} voxels",
                l1.shape(),
                self.0.n_voxels
            );
        }
        let (d, hw) = (self.0.d, self.0.hw);
        let pixels = np / d.max(1);
        if both.len() != np + pixels * c || np != pixels * d || hw == 0 || !pixels.is_multiple_of(hw) {
            candle_core::bail!(
                "lift pool backward: {} operand values for {np} points of {d} bins",
                both.len()
            );
        }
        let (depth, ctx) = both.split_at(np);
        let mut out = vec![0f32; both.len()];
        let (d_depth, d_ctx) = out.split_at_mut(np);
        // Per image: point p = (img · D + d) · hw + s, pixel q = img · hw + s; each image's block of
        // the outputs is written by one work item.
        let vox = &self.0.voxel;
        d_ctx
            .par_chunks_mut(hw * c)
            .zip(d_depth.par_chunks_mut(d * hw))
            .enumerate()
            .for_each(|(img, (dc, dd))| {
                for s in 0..hw {
                    let q = img * hw + s;
                    let xq = &ctx[q * c..(q + 1) * c];
                    let dcq = &mut dc[s * c..(s + 1) * c];
                    for di in 0..d {
                        let p = (img * d + di) * hw + s;
                        let v = vox[p] as usize;
                        if v >= nv {
                            continue;
                        }
                        let gv = &g[v * c..(v + 1) * c];
                        let w = depth[p];
                        let mut dot = 0f32;
                        for ((o, &gi), &xi) in dcq.iter_mut().zip(gv).zip(xq) {
                            *o += w * gi;
                            dot += gi * xi;
                        }
                        dd[di * hw + s] = dot;
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from(both.len())))
    }
}
