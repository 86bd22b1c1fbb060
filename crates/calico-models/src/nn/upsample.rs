//! Bilinear upsampling with a backward pass, matching PyTorch's `align_corners=False`.
//!
//! candle's `upsample_bilinear2d` has no backward. Bilinear resampling is separable and linear, so
//! `out = A_h · x · A_wᵀ` with two constant `(out, in)` interpolation matrices; both products are
//! gemm calls (multi-threaded) and differentiate for free.

use candle_core::{DType, Device, Tensor};

use crate::{Error, Result};

/// The `(out_len, in_len)` matrix that resamples a length-`in_len` signal to `out_len` samples
/// (PyTorch `align_corners=False`, size given: `src = max((dst + 0.5) * in/out - 0.5, 0)`).
pub fn bilinear_matrix(in_len: usize, out_len: usize, dtype: DType, device: &Device) -> Result<Tensor> {
    if in_len == 0 || out_len == 0 {
        return Err(Error::InvalidArgument(format!(
            "bilinear_matrix: lengths must be positive, got in {in_len} out {out_len}"
        )));
    }
    let scale = in_len as f64 / out_len as f64;
    let mut m = vec![0f64; out_len * in_len];
    for dst in 0..out_len {
        let src = ((dst as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(in_len - 1);
        let i1 = (i0 + 1).min(in_len - 1);
        let w1 = src - i0 as f64;
        m[dst * in_len + i0] += 1.0 - w1;
        m[dst * in_len + i1] += w1;
    }
    Ok(Tensor::from_vec(m, (out_len, in_len), device)?.to_dtype(dtype)?)
}

/// Resizes `x` to `(out_h, out_w)` with bilinear interpolation (PyTorch
/// `F.interpolate(x, size=(out_h, out_w), mode="bilinear", align_corners=False)`).
///
/// # Shapes
/// `x: (b, c, h, w)` -> `(b, c, out_h, out_w)`
pub fn upsample_bilinear2d(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if (h, w) == (out_h, out_w) {
        return Ok(x.clone());
    }
    let a_w_t = bilinear_matrix(w, out_w, x.dtype(), x.device())?.t()?; // (w, out_w)
    let a_h = bilinear_matrix(h, out_h, x.dtype(), x.device())?; // (out_h, h)
    let rows = x.reshape((b * c * h, w))?.matmul(&a_w_t)?; // (b*c*h, out_w)
    let rows = rows.reshape((b * c, h, out_w))?;
    let out = a_h.broadcast_left(b * c)?.matmul(&rows)?; // (b*c, out_h, out_w)
    Ok(out.reshape((b, c, out_h, out_w))?)
}
