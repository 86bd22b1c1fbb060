//! The fused CPU path as candle custom ops: the convolution `(features, weight[, bias]) -> features`, and its
//! backward as two more ops (input gradient, weight [+ bias] gradient).

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};

use crate::gemm::Real;
use crate::kernel::{Weights, apply, weight_grad};
use crate::rulebook::{Direction, Rulebook};

/// The sparse convolution `(features, weight)` or `(features, weight, bias)` of one rulebook and direction.
#[derive(Debug, Clone)]
pub(crate) struct SparseConvOp {
    pub(crate) rulebook: Arc<Rulebook>,
    pub(crate) dir: Direction,
}

/// Sizes of one call, checked against the rulebook.
#[derive(Debug, Clone, Copy)]
struct Dims {
    n_dst: usize,
    c_in: usize,
    c_out: usize,
}

impl SparseConvOp {
    fn flipped(&self) -> Direction {
        match self.dir {
            Direction::Forward => Direction::Inverse,
            Direction::Inverse => Direction::Forward,
        }
    }

    /// Source and destination rows of this direction.
    fn rows(&self) -> (usize, usize) {
        let (i, o) = (self.rulebook.input().len(), self.rulebook.output().len());
        match self.dir {
            Direction::Forward => (i, o),
            Direction::Inverse => (o, i),
        }
    }

    /// Checks features `(n_src, c_in)` and weight `(k0, k1, k2, c_in, c_out)`.
    fn dims(&self, x: &Shape, w: &Shape) -> candle_core::Result<Dims> {
        let (n_src, n_dst) = self.rows();
        let (n, c_in) = x.dims2()?;
        let (k0, k1, k2, wc_in, c_out) = w.dims5()?;
        let kernel = self.rulebook.geometry().kernel();
        if n != n_src || wc_in != c_in || [k0, k1, k2] != kernel {
            candle_core::bail!(
                "sparse conv: features {x:?} and weight {w:?} do not fit {n_src} source sites and kernel {kernel:?}"
            );
        }
        Ok(Dims { n_dst, c_in, c_out })
    }
}

/// The contiguous slice of a tensor's storage.
fn slice<'a, T: Real>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => candle_core::bail!("sparse conv: operands must be contiguous"),
    }
}

/// Runs `$body` with `$t` bound to the element type of `$s` (f32 or f64) and wraps the result.
macro_rules! by_dtype {
    ($s:expr, $t:ident => $body:expr) => {
        match $s {
            CpuStorage::F32(_) => {
                type $t = f32;
                CpuStorage::F32($body)
            }
            CpuStorage::F64(_) => {
                type $t = f64;
                CpuStorage::F64($body)
            }
            _ => candle_core::bail!("sparse conv: the fused kernels take f32 and f64"),
        }
    };
}

fn forward<T: Real>(
    op: &SparseConvOp,
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
    d: Dims,
) -> candle_core::Result<Vec<T>> {
    apply(
        op.rulebook.view(op.dir),
        x,
        Weights::plain(w, d.c_in, d.c_out),
        bias,
    )
}

impl CustomOp2 for SparseConvOp {
    fn name(&self) -> &'static str {
        "calico-sparse-conv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.dims(l1.shape(), l2.shape())?;
        let y = by_dtype!(s1, T => forward::<T>(self, slice(s1, l1)?, slice(s2, l2)?, None, d)?);
        Ok((y, Shape::from((d.n_dst, d.c_out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = self.grads(x, w, gy, false)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for SparseConvOp {
    fn name(&self) -> &'static str {
        "calico-sparse-conv-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.dims(l1.shape(), l2.shape())?;
        if l3.shape().dims() != [d.c_out] {
            candle_core::bail!(
                "sparse conv: bias {:?} for {} output channels",
                l3.shape(),
                d.c_out
            );
        }
        let y =
            by_dtype!(s1, T => forward::<T>(self, slice(s1, l1)?, slice(s2, l2)?, Some(slice(s3, l3)?), d)?);
        Ok((y, Shape::from((d.n_dst, d.c_out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = self.grads(x, w, gy, true)?;
        Ok((Some(dx), Some(dw), db))
    }
}

impl SparseConvOp {
    /// `(dx, dW, db)` for the output gradient `gy` (`db` when `with_bias`).
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        gy: &Tensor,
        with_bias: bool,
    ) -> candle_core::Result<(Tensor, Tensor, Option<Tensor>)> {
        let gy = gy.contiguous()?;
        let dx = gy.apply_op2_no_bwd(w, &GradInput(self.clone()))?;
        let g = x.apply_op2_no_bwd(&gy, &GradWeight(self.clone(), with_bias))?;
        let nw = w.elem_count();
        let dw = g.narrow(0, 0, nw)?.reshape(w.shape())?;
        let db = match with_bias {
            true => Some(g.narrow(0, nw, g.elem_count() - nw)?),
            false => None,
        };
        Ok((dx, dw, db))
    }
}

/// `(gy, w) -> dx`: the forward kernel on the transposed rulebook with the transposed weights.
struct GradInput(SparseConvOp);

impl CustomOp2 for GradInput {
    fn name(&self) -> &'static str {
        "calico-sparse-conv-grad-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = &self.0;
        let (n_src, n_dst) = op.rows();
        let (k0, k1, k2, c_in, c_out) = l2.shape().dims5()?;
        if l1.shape().dims() != [n_dst, c_out] || [k0, k1, k2] != op.rulebook.geometry().kernel() {
            candle_core::bail!(
                "sparse conv backward: gradient {:?} does not fit weight {:?}",
                l1.shape(),
                l2.shape()
            );
        }
        let view = op.rulebook.view(op.flipped());
        let dx = by_dtype!(s1, T => apply::<T>(view, slice(s1, l1)?, Weights::transposed(slice(s2, l2)?, c_in, c_out), None)?);
        Ok((dx, Shape::from((n_src, c_in))))
    }
}

/// `(x, gy) -> [dW, db?]` (flat).
struct GradWeight(SparseConvOp, bool);

impl CustomOp2 for GradWeight {
    fn name(&self) -> &'static str {
        "calico-sparse-conv-grad-weight"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (op, with_bias) = (&self.0, self.1);
        let (n_src, n_dst) = op.rows();
        let (n, c_in) = l1.shape().dims2()?;
        let (m, c_out) = l2.shape().dims2()?;
        if n != n_src || m != n_dst {
            candle_core::bail!(
                "sparse conv backward: features {:?} / gradient {:?} do not fit the rulebook",
                l1.shape(),
                l2.shape()
            );
        }
        let view = op.rulebook.view(op.dir);
        let len = view.kv() * c_in * c_out + if with_bias { c_out } else { 0 };
        let g = by_dtype!(s1, T => weight_grad::<T>(view, slice(s1, l1)?, c_in, slice(s2, l2)?, c_out, with_bias)?);
        Ok((g, Shape::from(len)))
    }
}
