//! conv2d as `im2col` + GEMM on the CPU, with a `col2im` backward.
//!
//! candle's CPU conv2d transposes the input to NHWC on one thread, builds small im2col tiles and
//! runs one small GEMM per 512-pixel tile; its input gradient goes through a direct-loop
//! `conv_transpose2d`, and its backward fails for strided convs whose height and width leave
//! different remainders. Here a conv is `W (c_out, c_in*kh*kw) @ im2col(x) (b, c_in*kh*kw, oh*ow)`:
//! one large multi-threaded GEMM per image, output directly in NCHW. [`Im2Col`] is a custom op whose
//! backward is `col2im` (a scatter-add, parallel over input planes, so race-free); the GEMM's
//! backward is candle's matmul backward. Every other gradient comes out of candle's autograd.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

/// Geometry of a conv window.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Im2Col {
    pub(crate) kh: usize,
    pub(crate) kw: usize,
    pub(crate) stride: usize,
    pub(crate) padding: usize,
}

impl Im2Col {
    pub(crate) fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.padding - self.kh) / self.stride + 1,
            (w + 2 * self.padding - self.kw) / self.stride + 1,
        )
    }

    /// For output column `o` and kernel offset `k`, the input index (or `None` in the padding).
    #[inline]
    fn src(&self, o: usize, k: usize, len: usize) -> Option<usize> {
        let i = (o * self.stride + k).wrapping_sub(self.padding);
        (i < len).then_some(i)
    }

    /// `(b, c, h, w)` -> `(b, c*kh*kw, oh*ow)`; rows ordered `(c, ky, kx)` like the kernel.
    fn im2col<T: WithDType>(&self, x: &[T], b: usize, c: usize, h: usize, w: usize) -> Vec<T> {
        let (oh, ow) = self.out_hw(h, w);
        let kk = self.kh * self.kw;
        let mut col = vec![T::zero(); b * c * kk * oh * ow];
        col.par_chunks_mut(kk * oh * ow)
            .zip(x.par_chunks(h * w))
            .for_each(|(rows, plane)| {
                for ky in 0..self.kh {
                    for kx in 0..self.kw {
                        let row = &mut rows[(ky * self.kw + kx) * oh * ow..][..oh * ow];
                        for oy in 0..oh {
                            let Some(iy) = self.src(oy, ky, h) else { continue };
                            let src = &plane[iy * w..(iy + 1) * w];
                            let dst = &mut row[oy * ow..(oy + 1) * ow];
                            for (ox, d) in dst.iter_mut().enumerate() {
                                if let Some(ix) = self.src(ox, kx, w) {
                                    *d = src[ix];
                                }
                            }
                        }
                    }
                }
            });
        col
    }

    /// Adjoint of [`Im2Col::im2col`]: `(b, c*kh*kw, oh*ow)` -> `(b, c, h, w)`, summing overlaps.
    fn col2im<T: WithDType>(&self, col: &[T], b: usize, c: usize, h: usize, w: usize) -> Vec<T> {
        let (oh, ow) = self.out_hw(h, w);
        let kk = self.kh * self.kw;
        let mut x = vec![T::zero(); b * c * h * w];
        x.par_chunks_mut(h * w)
            .zip(col.par_chunks(kk * oh * ow))
            .for_each(|(plane, rows)| {
                for ky in 0..self.kh {
                    for kx in 0..self.kw {
                        let row = &rows[(ky * self.kw + kx) * oh * ow..][..oh * ow];
                        for oy in 0..oh {
                            let Some(iy) = self.src(oy, ky, h) else { continue };
                            let dst = &mut plane[iy * w..(iy + 1) * w];
                            for (ox, &v) in row[oy * ow..(oy + 1) * ow].iter().enumerate() {
                                if let Some(ix) = self.src(ox, kx, w) {
                                    dst[ix] += v;
                                }
                            }
                        }
                    }
                }
            });
        x
    }
}

fn contiguous<'a, T>(s: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => candle_core::bail!("im2col: input must be contiguous"),
    }
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "calico-im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = l.shape().dims4()?;
        if h + 2 * self.padding < self.kh || w + 2 * self.padding < self.kw || self.stride == 0 {
            candle_core::bail!(
                "im2col: kernel {}x{} does not fit a {h}x{w} input",
                self.kh,
                self.kw
            );
        }
        let (oh, ow) = self.out_hw(h, w);
        let shape = Shape::from((b, c * self.kh * self.kw, oh * ow));
        match s {
            CpuStorage::F32(x) => Ok((CpuStorage::F32(self.im2col(contiguous(x, l)?, b, c, h, w)), shape)),
            CpuStorage::F64(x) => Ok((CpuStorage::F64(self.im2col(contiguous(x, l)?, b, c, h, w)), shape)),
            _ => candle_core::bail!("im2col: only f32 and f64 are supported"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (b, c, h, w) = arg.dims4()?;
        let op = Col2Im {
            geo: *self,
            dims: (b, c, h, w),
        };
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&op)?))
    }
}

/// The adjoint of [`Im2Col`] for an input of `dims`.
struct Col2Im {
    geo: Im2Col,
    dims: (usize, usize, usize, usize),
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "calico-col2im"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = self.dims;
        let (oh, ow) = self.geo.out_hw(h, w);
        if l.shape().dims() != [b, c * self.geo.kh * self.geo.kw, oh * ow] {
            candle_core::bail!(
                "col2im: gradient shape {:?} does not match input {:?}",
                l.shape(),
                self.dims
            );
        }
        let shape = Shape::from((b, c, h, w));
        match s {
            CpuStorage::F32(g) => Ok((
                CpuStorage::F32(self.geo.col2im(contiguous(g, l)?, b, c, h, w)),
                shape,
            )),
            CpuStorage::F64(g) => Ok((
                CpuStorage::F64(self.geo.col2im(contiguous(g, l)?, b, c, h, w)),
                shape,
            )),
            _ => candle_core::bail!("col2im: only f32 and f64 are supported"),
        }
    }
}

/// `conv2d(x, weight)` (no bias, dilation 1, one group) as `weight @ im2col(x)`.
///
/// # Shapes
/// `x: (b, c_in, h, w)`, `weight: (c_out, c_in, kh, kw)` -> `(b, c_out, oh, ow)`
pub(crate) fn conv2d_im2col(
    x: &Tensor,
    weight: &Tensor,
    stride: usize,
    padding: usize,
) -> candle_core::Result<Tensor> {
    let (b, _, h, w) = x.dims4()?;
    let (c_out, c_in, kh, kw) = weight.dims4()?;
    let geo = Im2Col {
        kh,
        kw,
        stride,
        padding,
    };
    let (oh, ow) = geo.out_hw(h, w);
    let col = x.contiguous()?.apply_op1(geo)?; // (b, c_in*kh*kw, oh*ow)
    let wmat = weight.reshape((c_out, c_in * kh * kw))?.broadcast_left(b)?; // (b, c_out, K)
    wmat.matmul(&col)?.reshape((b, c_out, oh, ow))
}
