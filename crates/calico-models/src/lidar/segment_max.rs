//! Max over contiguous row segments (the points of each pillar). Where [`calico_ops::use_fused`]
//! holds (f32) it is a custom candle op whose backward routes each output gradient to the row that
//! held the maximum (PyTorch's `max` convention, first maximum on ties), parallel over segments with
//! rayon. Everywhere else the generic twin runs: the original PointPillars padded-pillar max, a
//! `(p, max_points, c)` view gathered through a padded row table built on the host from the offsets
//! (padded slots masked to `-inf`), the first maximum's slot found without a gradient, and the value
//! taken from the input by `gather` (so the gradient reaches the same row as the fused op's, ties
//! included).

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::nn::first_max_index;
use crate::{Error, Result};

/// Row-wise maximum of `x: (n, c)` over the segments `offsets[s]..offsets[s + 1]` → `(s, c)`.
///
/// Every segment must be non-empty. Any device and float dtype (fused on the CPU in f32).
pub fn segment_max(x: &Tensor, offsets: &[usize]) -> Result<Tensor> {
    let (n, _) = x.dims2()?;
    let empty = n == 0 && offsets == [0];
    let valid =
        offsets.first() == Some(&0) && offsets.last() == Some(&n) && offsets.windows(2).all(|w| w[0] < w[1]);
    if !(valid || empty) {
        return Err(Error::InvalidArgument(format!(
            "segment max: offsets must rise strictly from 0 to {n} ({} offsets)",
            offsets.len()
        )));
    }
    if !(calico_ops::use_fused(x) && x.dtype() == DType::F32) {
        return segment_max_generic(x, offsets);
    }
    let op = SegmentMax {
        offsets: Arc::new(offsets.to_vec()),
        argmax: Arc::new(Mutex::new(Vec::new())),
    };
    Ok(x.contiguous()?.apply_op1_arc(Arc::new(Box::new(op)))?)
}

/// The generic twin of [`segment_max`] (offsets already checked).
fn segment_max_generic(x: &Tensor, offsets: &[usize]) -> Result<Tensor> {
    let (_, c) = x.dims2()?;
    let segs = offsets.len().saturating_sub(1);
    if segs == 0 {
        return Ok(Tensor::zeros((0, c), x.dtype(), x.device())?);
    }
    let width = offsets.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(1);
    // Host-side tables from the offsets: the row of every slot (padded slots repeat the segment's first
    // row) and a mask that is -inf on the padded slots.
    let mut rows = Vec::with_capacity(segs * width);
    let mut pad = Vec::with_capacity(segs * width);
    for w in offsets.windows(2) {
        for j in 0..width {
            let real = w[0] + j < w[1];
            rows.push(if real { (w[0] + j) as u32 } else { w[0] as u32 });
            pad.push(if real { 0f32 } else { f32::NEG_INFINITY });
        }
    }
    let dev = x.device();
    let rows = Tensor::from_vec(rows, segs * width, dev)?;
    let pad = Tensor::from_vec(pad, (segs, width, 1), dev)?.to_dtype(x.dtype())?;
    let first: Vec<u32> = offsets[..segs].iter().map(|&o| o as u32).collect();
    let first = Tensor::from_vec(first, (segs, 1), dev)?;
    // (p, width, c), no gradient: only the slot of each maximum is needed from it.
    let padded = x
        .detach()
        .index_select(&rows, 0)?
        .reshape((segs, width, c))?
        .broadcast_add(&pad)?;
    let slot = first_max_index(&padded, 1)?.squeeze(1)?; // (p, c)
    let row = slot.broadcast_add(&first)?.contiguous()?; // (p, c): the input row of each maximum
    Ok(x.contiguous()?.gather(&row, 0)?)
}

struct SegmentMax {
    offsets: Arc<Vec<usize>>,
    /// `(s, c)` row index of each maximum, filled by the forward.
    argmax: Arc<Mutex<Vec<u32>>>,
}

impl CustomOp1 for SegmentMax {
    fn name(&self) -> &'static str {
        "segment-max"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("segment-max: non-contiguous input")
        };
        let x = &s.as_slice::<f32>()?[a..b];
        let (_, c) = l.shape().dims2()?;
        let segs = self.offsets.len() - 1;
        let mut out = vec![0f32; segs * c];
        let mut arg = vec![0u32; segs * c];
        out.par_chunks_mut(c.max(1))
            .zip(arg.par_chunks_mut(c.max(1)))
            .enumerate()
            .for_each(|(sgi, (o, am))| {
                let (lo, hi) = (self.offsets[sgi], self.offsets[sgi + 1]);
                o.copy_from_slice(&x[lo * c..(lo + 1) * c]);
                am.iter_mut().for_each(|v| *v = lo as u32);
                for r in lo + 1..hi {
                    for (ci, (ov, av)) in o.iter_mut().zip(am.iter_mut()).enumerate() {
                        let v = x[r * c + ci];
                        if v > *ov {
                            *ov = v;
                            *av = r as u32;
                        }
                    }
                }
            });
        if let Ok(mut g) = self.argmax.lock() {
            *g = arg;
        }
        Ok((CpuStorage::F32(out), Shape::from((segs, c))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (n, c) = x.dims2()?;
        let arg = self
            .argmax
            .lock()
            .map_err(|_| candle_core::Error::Msg("segment-max: poisoned".into()))?
            .clone();
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut dx = vec![0f32; n * c];
        // Each segment owns its rows, so the rows can be written in parallel, one chunk per segment.
        let mut rest: &mut [f32] = &mut dx;
        let mut chunks = Vec::with_capacity(self.offsets.len());
        for w in self.offsets.windows(2) {
            let (head, tail) = rest.split_at_mut((w[1] - w[0]) * c);
            chunks.push(head);
            rest = tail;
        }
        chunks.into_par_iter().enumerate().for_each(|(sgi, rows)| {
            let lo = self.offsets[sgi];
            for ci in 0..c {
                let r = arg[sgi * c + ci] as usize - lo;
                rows[r * c + ci] += g[sgi * c + ci];
            }
        });
        Ok(Some(Tensor::from_vec(dx, (n, c), x.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_masked_max_and_its_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let offsets = [0usize, 3, 4, 9];
        let vals: Vec<f32> = (0..9 * 2).map(|i| ((i * 7919) % 23) as f32 - 11.0).collect();
        let x = Var::from_tensor(&Tensor::from_vec(vals.clone(), (9, 2), &dev)?)?;
        let y = segment_max(x.as_tensor(), &offsets)?;
        let mut expect = Vec::new();
        for w in offsets.windows(2) {
            for c in 0..2 {
                expect.push((w[0]..w[1]).map(|r| vals[r * 2 + c]).fold(f32::MIN, f32::max));
            }
        }
        assert_eq!(y.flatten_all()?.to_vec1::<f32>()?, expect);
        let w = Tensor::new(&[[1f32, 2.0], [3.0, 4.0], [5.0, 6.0]], &dev)?;
        let g = (y * w)?.sum_all()?.backward()?;
        let gx = g
            .get(x.as_tensor())
            .ok_or(Error::InvalidArgument("no grad".into()))?
            .to_vec2::<f32>()?;
        // Each output gradient lands on exactly one row of its segment, at the maximum.
        for (s, win) in offsets.windows(2).enumerate() {
            for c in 0..2 {
                let hits: Vec<usize> = (win[0]..win[1]).filter(|&r| gx[r][c] != 0.0).collect();
                assert_eq!(hits.len(), 1);
                assert_eq!(vals[hits[0] * 2 + c], expect[s * 2 + c]);
                assert_eq!(gx[hits[0]][c], (s * 2 + c + 1) as f32);
            }
        }
        assert!(segment_max(x.as_tensor(), &[0, 3, 3, 9]).is_err());
        Ok(())
    }
}
