//! 2-D convolution as explicit im2col + GEMM, as a custom candle op with its own backward (CPU,
//! f32, groups 1, dilation 1).
//!
//! candle 0.11's CPU `conv2d` gathers its im2col tiles element by element from an NHWC copy and
//! scatters the output back, and its backward computes the input gradient with the direct-loop
//! `conv_transpose2d` (about 5× the forward; candle notes §1.3). Here the forward copies shifted
//! rows of the NCHW input into a `(b, c·k·k, h_out·w_out)` column matrix (parallel over channel
//! planes) and multiplies it with the `(c_out, c·k·k)` weight through candle's GEMM; the backward
//! recomputes the columns (no extra memory is kept between forward and backward) and needs two
//! GEMMs and a col2im scatter-add, again parallel over planes. Other devices, dtypes, groups or
//! dilations fall back to candle's `conv2d`.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use rayon::prelude::*;

use crate::Result;

/// Convolution geometry (square kernel, equal stride and padding on both axes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Geom {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    oh: usize,
    ow: usize,
}

impl Geom {
    fn new(x: &Shape, k: usize, stride: usize, pad: usize) -> candle_core::Result<Self> {
        let (b, c, h, w) = x.dims4()?;
        if h + 2 * pad < k || w + 2 * pad < k || stride == 0 {
            candle_core::bail!("conv-gemm: input {h}x{w} too small for kernel {k} with padding {pad}")
        }
        let oh = (h + 2 * pad - k) / stride + 1;
        let ow = (w + 2 * pad - k) / stride + 1;
        Ok(Self {
            b,
            c,
            h,
            w,
            k,
            stride,
            pad,
            oh,
            ow,
        })
    }

    /// Rows of the column matrix per sample.
    fn rows(&self) -> usize {
        self.c * self.k * self.k
    }
}

/// `(b, c·k·k, oh·ow)` columns of a contiguous NCHW input.
fn im2col(x: &[f32], g: &Geom) -> Vec<f32> {
    let (kk, n_out) = (g.k * g.k, g.oh * g.ow);
    let mut cols = vec![0f32; g.b * g.rows() * n_out];
    // One parallel item per (b, c) plane: its k·k rows.
    cols.par_chunks_mut(kk * n_out)
        .enumerate()
        .for_each(|(plane, out)| {
            let src = &x[plane * g.h * g.w..(plane + 1) * g.h * g.w];
            for kh in 0..g.k {
                for kw in 0..g.k {
                    let row = &mut out[(kh * g.k + kw) * n_out..(kh * g.k + kw + 1) * n_out];
                    for oy in 0..g.oh {
                        let iy = (oy * g.stride + kh) as isize - g.pad as isize;
                        if iy < 0 || iy >= g.h as isize {
                            continue;
                        }
                        let src_row = &src[iy as usize * g.w..(iy as usize + 1) * g.w];
                        let dst = &mut row[oy * g.ow..(oy + 1) * g.ow];
                        if g.stride == 1 {
                            // ix = ox + kw - pad: one contiguous copy of the valid span.
                            let lo = g.pad.saturating_sub(kw);
                            let hi = (g.w + g.pad - kw).min(g.ow);
                            if lo < hi {
                                dst[lo..hi].copy_from_slice(&src_row[lo + kw - g.pad..hi + kw - g.pad]);
                            }
                        } else {
                            for (ox, d) in dst.iter_mut().enumerate() {
                                let ix = (ox * g.stride + kw) as isize - g.pad as isize;
                                if ix >= 0 && (ix as usize) < g.w {
                                    *d = src_row[ix as usize];
                                }
                            }
                        }
                    }
                }
            }
        });
    cols
}

/// Adjoint of [`im2col`]: scatter-adds `(b, c·k·k, oh·ow)` columns back into an NCHW gradient.
fn col2im(cols: &[f32], g: &Geom) -> Vec<f32> {
    let (kk, n_out) = (g.k * g.k, g.oh * g.ow);
    let mut x = vec![0f32; g.b * g.c * g.h * g.w];
    x.par_chunks_mut(g.h * g.w).enumerate().for_each(|(plane, dst)| {
        let src = &cols[plane * kk * n_out..(plane + 1) * kk * n_out];
        for kh in 0..g.k {
            for kw in 0..g.k {
                let row = &src[(kh * g.k + kw) * n_out..(kh * g.k + kw + 1) * n_out];
                for oy in 0..g.oh {
                    let iy = (oy * g.stride + kh) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    let drow = &mut dst[iy as usize * g.w..(iy as usize + 1) * g.w];
                    let srow = &row[oy * g.ow..(oy + 1) * g.ow];
                    for (ox, &v) in srow.iter().enumerate() {
                        let ix = (ox * g.stride + kw) as isize - g.pad as isize;
                        if ix >= 0 && (ix as usize) < g.w {
                            drow[ix as usize] += v;
                        }
                    }
                }
            }
        }
    });
    x
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<f32>()?[a..b]),
        None => candle_core::bail!("conv-gemm: non-contiguous operand"),
    }
}

/// The custom op: `y = conv2d(x, w)` without bias.
struct ConvGemmOp {
    stride: usize,
    pad: usize,
}

impl CustomOp2 for ConvGemmOp {
    fn name(&self) -> &'static str {
        "conv2d-gemm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1)?;
        let w = contiguous_f32(s2, l2)?;
        let (c_out, c_in, k, k2) = l2.shape().dims4()?;
        let g = Geom::new(l1.shape(), k, self.stride, self.pad)?;
        if k != k2 || c_in != g.c {
            candle_core::bail!(
                "conv-gemm: kernel {:?} does not fit input {:?}",
                l2.shape(),
                l1.shape()
            )
        }
        let cols = Tensor::from_vec(
            im2col(x, &g),
            (g.b, g.rows(), g.oh * g.ow),
            &candle_core::Device::Cpu,
        )?;
        let wm = Tensor::from_slice(w, (c_out, g.rows()), &candle_core::Device::Cpu)?;
        let y = wm.broadcast_matmul(&cols)?; // (b, c_out, oh·ow)
        let y = y.flatten_all()?.to_vec1::<f32>()?;
        Ok((CpuStorage::F32(y), Shape::from((g.b, c_out, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (c_out, _, k, _) = w.dims4()?;
        let g = Geom::new(x.shape(), k, self.stride, self.pad)?;
        let xv = x.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let dev = x.device();
        let cols = Tensor::from_vec(im2col(&xv, &g), (g.b, g.rows(), g.oh * g.ow), dev)?;
        let gy = grad.contiguous()?.reshape((g.b, c_out, g.oh * g.ow))?;
        // dW = Σ_b gy_b · cols_bᵀ: one GEMM over the concatenated batch.
        let dw = if g.b == 1 {
            gy.squeeze(0)?.matmul(&cols.squeeze(0)?.t()?)?
        } else {
            gy.matmul(&cols.transpose(1, 2)?)?.sum(0)?
        };
        let dw = dw.reshape(w.shape())?;
        // dcols = Wᵀ · gy, then col2im.
        let wm = w.contiguous()?.reshape((c_out, g.rows()))?;
        let dcols = wm.t()?.broadcast_matmul(&gy)?.flatten_all()?.to_vec1::<f32>()?;
        let dx = Tensor::from_vec(col2im(&dcols, &g), x.shape(), dev)?;
        Ok((Some(dx), Some(dw)))
    }
}

/// `Conv2d` with candle-nn's parameter names and initialisation (`weight` `(c_out, c_in, k, k)`,
/// optional `bias`) whose CPU f32 forward and backward run as im2col + GEMM.
#[derive(Debug, Clone)]
pub struct Conv2dGemm {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: Conv2dConfig,
}

impl Conv2dGemm {
    /// A convolution without bias, initialised as `candle_nn::conv2d_no_bias`.
    pub fn new_no_bias(
        c_in: usize,
        c_out: usize,
        k: usize,
        cfg: Conv2dConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (c_out, c_in / cfg.groups.max(1), k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        Ok(Self {
            weight,
            bias: None,
            cfg,
        })
    }

    /// A convolution with a bias initialised to `bias_init`, or as `candle_nn::conv2d` when `None`.
    pub fn new_with_bias(
        c_in: usize,
        c_out: usize,
        k: usize,
        cfg: Conv2dConfig,
        bias_init: Option<f64>,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut conv = Self::new_no_bias(c_in, c_out, k, cfg, vb.clone())?;
        let init = match bias_init {
            Some(v) => candle_nn::Init::Const(v),
            None => {
                let bound = 1.0 / ((c_in * k * k) as f64).sqrt();
                candle_nn::Init::Uniform {
                    lo: -bound,
                    up: bound,
                }
            }
        };
        conv.bias = Some(vb.get_with_hints(c_out, "bias", init)?);
        Ok(conv)
    }

    /// # Shapes
    /// - `x`: `(b, c_in, h, w)`; output `(b, c_out, h_out, w_out)`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let c = &self.cfg;
        let fast = x.device().is_cpu() && x.dtype() == DType::F32 && c.groups == 1 && c.dilation == 1;
        let y = if fast {
            x.contiguous()?.apply_op2(
                &self.weight,
                ConvGemmOp {
                    stride: c.stride,
                    pad: c.padding,
                },
            )?
        } else {
            x.conv2d(&self.weight, c.padding, c.stride, c.dilation, c.groups)?
        };
        Ok(match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
            None => y,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn seq(n: usize, m: usize) -> Vec<f32> {
        (0..n).map(|i| ((i * m % 97) as f32 / 48.0) - 1.0).collect()
    }

    #[test]
    fn matches_candle_conv2d_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        for &(b, c, h, w, co, k, s, p) in &[
            (2, 3, 7, 9, 4, 3, 1, 1),
            (1, 4, 8, 8, 5, 3, 2, 1),
            (2, 2, 6, 5, 3, 1, 1, 0),
            (1, 3, 9, 7, 2, 2, 2, 0),
        ] {
            let x = Var::from_tensor(&Tensor::from_vec(seq(b * c * h * w, 31), (b, c, h, w), &dev)?)?;
            let wt = Var::from_tensor(&Tensor::from_vec(seq(co * c * k * k, 17), (co, c, k, k), &dev)?)?;
            let ours = x
                .as_tensor()
                .apply_op2(wt.as_tensor(), ConvGemmOp { stride: s, pad: p })?;
            let theirs = x.as_tensor().conv2d(wt.as_tensor(), p, s, 1, 1)?;
            assert_eq!(ours.dims(), theirs.dims());
            let d = |a: &Tensor, b: &Tensor| -> Result<f32> {
                Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
            };
            assert!(d(&ours, &theirs)? < 1e-4);
            let r = Tensor::from_vec(seq(ours.elem_count(), 7), ours.shape(), &dev)?;
            let ga = (ours * &r)?.sum_all()?.backward()?;
            let gb = (theirs * &r)?.sum_all()?.backward()?;
            for v in [&x, &wt] {
                let (Some(ours), Some(theirs)) = (ga.get(v.as_tensor()), gb.get(v.as_tensor())) else {
                    panic!("missing gradient")
                };
                assert!(
                    d(ours, theirs)? < 1e-3,
                    "grad mismatch for config {:?}",
                    (b, c, h, w, co, k, s, p)
                );
            }
        }
        Ok(())
    }
}
