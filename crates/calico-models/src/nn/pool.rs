//! Padded 2-D max pooling with a backward pass (the ResNet stem's 3x3, stride 2, pad 1).
//!
//! candle's `max_pool2d_with_stride` has no padding argument and no backward when kernel != stride.
//! Where [`calico_ops::use_fused`] holds this is a custom op: the forward scans each window, and the
//! backward re-scans the saved input and routes each output gradient to the window's *first* maximum
//! (PyTorch's rule). Everywhere else the generic twin runs: the `kernel²` shifted, strided views of the
//! padded input stacked on a new axis, the index of each window's first maximum found without a
//! gradient (`max`, `eq`, `min` of the masked view index), and that view element picked by `gather`,
//! whose backward routes the gradient to the same element as the fused op, ties included.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::{Error, Result};

/// Window geometry shared by the forward and backward ops.
#[derive(Debug, Clone, Copy)]
struct Window {
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl Window {
    fn out_len(&self, len: usize) -> usize {
        (len + 2 * self.padding - self.kernel) / self.stride + 1
    }

    /// Input offset (within one `h x w` plane) of the first maximum of output `(oy, ox)`.
    fn argmax<T: WithDType + PartialOrd>(
        &self,
        plane: &[T],
        h: usize,
        w: usize,
        oy: usize,
        ox: usize,
    ) -> usize {
        let mut best: Option<(usize, T)> = None;
        for ky in 0..self.kernel {
            let y = (oy * self.stride + ky).wrapping_sub(self.padding);
            if y >= h {
                continue;
            }
            for kx in 0..self.kernel {
                let x = (ox * self.stride + kx).wrapping_sub(self.padding);
                if x >= w {
                    continue;
                }
                let v = plane[y * w + x];
                // Strictly greater (or NaN) replaces: the first maximum wins and NaN propagates, as in PyTorch.
                let replaces = |b: T| matches!(v.partial_cmp(&b), Some(std::cmp::Ordering::Greater) | None);
                if best.is_none_or(|(_, b)| replaces(b)) {
                    best = Some((y * w + x, v));
                }
            }
        }
        best.map_or(0, |(i, _)| i)
    }
}

fn dims4(layout: &Layout) -> candle_core::Result<(usize, usize, usize, usize)> {
    layout.shape().dims4()
}

fn contiguous_slice<'a, T: WithDType>(s: &'a [T], layout: &Layout) -> candle_core::Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&s[start..end]),
        None => candle_core::bail!("max_pool2d: input must be contiguous"),
    }
}

struct MaxPoolFwd(Window);

impl MaxPoolFwd {
    fn run<T: WithDType + PartialOrd>(
        &self,
        x: &[T],
        layout: &Layout,
    ) -> candle_core::Result<(Vec<T>, Shape)> {
        let (b, c, h, w) = dims4(layout)?;
        let x = contiguous_slice(x, layout)?;
        let (oh, ow) = (self.0.out_len(h), self.0.out_len(w));
        let mut out = vec![T::zero(); b * c * oh * ow];
        out.par_chunks_mut(oh * ow)
            .zip(x.par_chunks(h * w))
            .for_each(|(o, plane)| {
                for oy in 0..oh {
                    for ox in 0..ow {
                        o[oy * ow + ox] = plane[self.0.argmax(plane, h, w, oy, ox)];
                    }
                }
            });
        Ok((out, Shape::from((b, c, oh, ow))))
    }
}

impl CustomOp1 for MaxPoolFwd {
    fn name(&self) -> &'static str {
        "calico-max-pool2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        match storage {
            CpuStorage::F32(x) => self.run(x, layout).map(|(v, s)| (CpuStorage::F32(v), s)),
            CpuStorage::F64(x) => self.run(x, layout).map(|(v, s)| (CpuStorage::F64(v), s)),
            _ => candle_core::bail!("max_pool2d: only f32 and f64 are supported"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let grad = arg.apply_op2_no_bwd(&grad_res.contiguous()?, &MaxPoolBwd(self.0))?;
        Ok(Some(grad))
    }
}

/// `(input, grad_out) -> grad_input`.
struct MaxPoolBwd(Window);

impl MaxPoolBwd {
    fn run<T: WithDType + PartialOrd>(
        &self,
        x: &[T],
        lx: &Layout,
        g: &[T],
        lg: &Layout,
    ) -> candle_core::Result<(Vec<T>, Shape)> {
        let (b, c, h, w) = dims4(lx)?;
        let x = contiguous_slice(x, lx)?;
        let g = contiguous_slice(g, lg)?;
        let (oh, ow) = (self.0.out_len(h), self.0.out_len(w));
        if lg.shape().dims() != [b, c, oh, ow] {
            candle_core::bail!("max_pool2d backward: gradient shape {:?} mismatch", lg.shape());
        }
        let mut gx = vec![T::zero(); b * c * h * w];
        gx.par_chunks_mut(h * w)
            .zip(x.par_chunks(h * w))
            .zip(g.par_chunks(oh * ow))
            .for_each(|((gplane, plane), gout)| {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let i = self.0.argmax(plane, h, w, oy, ox);
                        gplane[i] += gout[oy * ow + ox];
                    }
                }
            });
        Ok((gx, Shape::from((b, c, h, w))))
    }
}

impl CustomOp2 for MaxPoolBwd {
    fn name(&self) -> &'static str {
        "calico-max-pool2d-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(g)) => {
                self.run(x, l1, g, l2).map(|(v, s)| (CpuStorage::F32(v), s))
            }
            (CpuStorage::F64(x), CpuStorage::F64(g)) => {
                self.run(x, l1, g, l2).map(|(v, s)| (CpuStorage::F64(v), s))
            }
            _ => candle_core::bail!("max_pool2d backward: only f32 and f64 are supported"),
        }
    }
}

/// Max pooling over `kernel x kernel` windows with `stride` and implicit `-inf` `padding`
/// (PyTorch `nn.MaxPool2d(kernel, stride, padding)`, `ceil_mode=False`).
///
/// # Shapes
/// `x: (b, c, h, w)` -> `(b, c, (h + 2p - k)/s + 1, (w + 2p - k)/s + 1)`
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if kernel == 0
        || stride == 0
        || padding * 2 > kernel
        || h + 2 * padding < kernel
        || w + 2 * padding < kernel
    {
        return Err(Error::InvalidArgument(format!(
            "max_pool2d: kernel {kernel} stride {stride} padding {padding} invalid for a {h}x{w} input"
        )));
    }
    let window = Window {
        kernel,
        stride,
        padding,
    };
    if calico_ops::use_fused(x) && matches!(x.dtype(), DType::F32 | DType::F64) {
        return Ok(x.contiguous()?.apply_op1(MaxPoolFwd(window))?);
    }
    max_pool2d_generic(x, window)
}

/// The generic twin: the max of the `kernel²` shifted, strided views of the padded input, the gradient
/// routed to the first maximum of each window (the fused op's rule) through `gather`.
fn max_pool2d_generic(x: &Tensor, win: Window) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = (win.out_len(h), win.out_len(w));
    // Pad so that every shifted view `[k + s*i]` for i < out_len fits; the padding holds a large negative
    // value (added as a constant, so the padded tensor stays differentiable through `pad_with_zeros`).
    let (hp, wp) = (
        (oh + 1) * win.stride + win.kernel,
        (ow + 1) * win.stride + win.kernel,
    );
    let padded = x
        .pad_with_zeros(2, win.padding, hp - h - win.padding)?
        .pad_with_zeros(3, win.padding, wp - w - win.padding)?;
    let mut outside = vec![-1e30f32; hp * wp];
    for y in win.padding..win.padding + h {
        outside[y * wp + win.padding..y * wp + win.padding + w].fill(0.0);
    }
    let outside = Tensor::from_vec(outside, (1, 1, hp, wp), x.device())?.to_dtype(x.dtype())?;
    let padded = padded.broadcast_add(&outside)?;
    let mut views = Vec::with_capacity(win.kernel * win.kernel);
    for ky in 0..win.kernel {
        for kx in 0..win.kernel {
            let rows = padded
                .narrow(2, ky, oh * win.stride)?
                .reshape((b, c, oh, win.stride, wp))?;
            let rows = rows.narrow(3, 0, 1)?.squeeze(3)?;
            let view = rows
                .narrow(3, kx, ow * win.stride)?
                .reshape((b, c, oh, ow, win.stride))?;
            views.push(view.narrow(4, 0, 1)?.squeeze(4)?);
        }
    }
    // `gather` needs contiguous operands (a `stack` of strided views is not).
    let stacked = Tensor::stack(&views, 2)?.contiguous()?; // (b, c, k², oh, ow)
    let first = first_max_index(&stacked, 2)?.contiguous()?; // (b, c, 1, oh, ow)
    Ok(stacked.gather(&first, 2)?.squeeze(2)?)
}

/// The index along `dim` of the first maximum of every slice of `x` (u32, `dim` kept with size 1),
/// computed without a gradient from device ops only: `min` over the slice of `index + n·[x != max]`.
pub(crate) fn first_max_index(x: &Tensor, dim: usize) -> Result<Tensor> {
    let x = x.detach();
    let n = x.dim(dim)?;
    let max = x.max_keepdim(dim)?;
    let miss = x.broadcast_ne(&max)?.to_dtype(DType::F32)?; // 1 where not a maximum
    let mut shape = vec![1usize; x.rank()];
    shape[dim] = n;
    let index = Tensor::arange(0u32, n as u32, x.device())?
        .to_dtype(DType::F32)?
        .reshape(shape.as_slice())?;
    let key = (miss * n as f64)?.broadcast_add(&index)?;
    Ok(key.min_keepdim(dim)?.to_dtype(DType::U32)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn generic_and_custom_agree() {
        let x = Tensor::randn(0f32, 1.0, (2, 3, 9, 7), &Device::Cpu).unwrap();
        let a = max_pool2d(&x, 3, 2, 1).unwrap();
        let b = max_pool2d_generic(
            &x,
            Window {
                kernel: 3,
                stride: 2,
                padding: 1,
            },
        )
        .unwrap();
        assert_eq!(a.dims(), &[2, 3, 5, 4]);
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
    }
}
