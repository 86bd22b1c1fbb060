//! The device-generic path: the same convolution from candle ops that have a kernel and a backward on every
//! device (`index_select`, `matmul`, `cat`, `index_add`), so autograd gives the transposed products.
//!
//! All pairs are gathered with one `index_select` (grouped by kernel offset), each offset's rows are
//! multiplied by its weight matrix, and the products are added into the output rows with one `index_add`
//! (whose backward is an `index_select`; candle's `scatter_add` backward fails for an output larger than its
//! source, see `docs/architecture.md`).

use candle_core::{DType, Device, Tensor};

use crate::Result;
use crate::rulebook::{Direction, ListView, Rulebook};

/// One direction's pairs as index tensors on one device, grouped by kernel offset.
#[derive(Debug)]
pub(crate) struct GenericIndex {
    /// Pairs per kernel offset.
    counts: Vec<usize>,
    /// Source rows, offset by offset (`u32`).
    src: Tensor,
    /// Destination rows, in the same order (`u32`).
    dst: Tensor,
    n_dst: usize,
}

impl GenericIndex {
    pub(crate) fn new(view: ListView<'_>, device: &Device) -> Result<Self> {
        let (mut counts, mut src, mut dst) = (Vec::with_capacity(view.kv()), Vec::new(), Vec::new());
        for k in 0..view.kv() {
            counts.push(view.count(k));
            for piece in 0..view.pieces() {
                let (s, d) = view.slot(piece, k);
                src.extend_from_slice(s);
                dst.extend_from_slice(d);
            }
        }
        let n = src.len();
        Ok(GenericIndex {
            counts,
            src: Tensor::from_vec(src, n, device)?,
            dst: Tensor::from_vec(dst, n, device)?,
            n_dst: view.n_dst(),
        })
    }
}

/// `out[dst] += x[src] · W_k` over the pairs of `rulebook` going `dir`, `+ bias`, from differentiable candle
/// ops.
///
/// # Shapes
/// `x: (n_src, c_in)`, `weight: (k0, k1, k2, c_in, c_out)`, `bias: (c_out,)` -> `(n_dst, c_out)`
pub(crate) fn conv(
    rulebook: &Rulebook,
    dir: Direction,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let idx = rulebook.generic_index(dir, x.device())?;
    let (k0, k1, k2, c_in, c_out) = weight.dims5()?;
    let w = weight.reshape((k0 * k1 * k2, c_in, c_out))?;
    let mut out = Tensor::zeros((idx.n_dst, c_out), x.dtype(), x.device())?;
    if idx.src.elem_count() > 0 {
        let gathered = x.index_select(&idx.src, 0)?;
        let mut products = Vec::new();
        let mut start = 0;
        for (k, &n) in idx.counts.iter().enumerate() {
            if n > 0 {
                products.push(gathered.narrow(0, start, n)?.matmul(&w.get(k)?)?);
            }
            start += n;
        }
        out = out.index_add(&idx.dst, &Tensor::cat(&products, 0)?, 0)?;
    }
    match bias {
        Some(b) => Ok(out.broadcast_add(b)?),
        None => Ok(out),
    }
}

/// Whether an op on `x` takes the fused CPU kernels: calico-ops's rule, for the kernels' dtypes.
pub(crate) fn use_fused(x: &Tensor) -> bool {
    calico_ops::use_fused(x) && matches!(x.dtype(), DType::F32 | DType::F64)
}
