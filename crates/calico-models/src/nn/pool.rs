//! Padded 2-D max pooling with a backward pass (the ResNet stem's 3x3, stride 2, pad 1).
//!
//! candle's `max_pool2d_with_stride` has no padding argument and no backward when kernel != stride.
//! On the CPU this is a custom op: the forward scans each window, and the backward re-scans the
//! saved input and routes each output gradient to the window's *first* maximum (PyTorch's rule).
//! On other devices it falls back to a max over the `kernel²` shifted, strided views of the padded
//! input (slower, and ties share the gradient).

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
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        return Ok(x.contiguous()?.apply_op1(MaxPoolFwd(window))?);
    }
    max_pool2d_composed(x, window)
}

/// Device-agnostic fallback: max over the shifted, strided views of the padded input.
fn max_pool2d_composed(x: &Tensor, win: Window) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = (win.out_len(h), win.out_len(w));
    // Pad so that every shifted view `[k + s*i]` for i < out_len fits, using a large negative value.
    let (hp, wp) = (
        (oh + 1) * win.stride + win.kernel,
        (ow + 1) * win.stride + win.kernel,
    );
    let neg = (x.ones_like()? * -1e30)?;
    let neg_full = neg
        .narrow(2, 0, 1)?
        .narrow(3, 0, 1)?
        .broadcast_as((b, c, hp, wp))?
        .contiguous()?;
    let padded = neg_full.slice_assign(
        &[
            0..b,
            0..c,
            win.padding..win.padding + h,
            win.padding..win.padding + w,
        ],
        x,
    )?;
    let mut out: Option<Tensor> = None;
    for ky in 0..win.kernel {
        for kx in 0..win.kernel {
            let rows = padded
                .narrow(2, ky, oh * win.stride)?
                .reshape((b, c, oh, win.stride, wp))?;
            let rows = rows.narrow(3, 0, 1)?.squeeze(3)?;
            let view = rows
                .narrow(3, kx, ow * win.stride)?
                .reshape((b, c, oh, ow, win.stride))?;
            let view = view.narrow(4, 0, 1)?.squeeze(4)?;
            out = Some(match out {
                None => view,
                Some(m) => m.maximum(&view)?,
            });
        }
    }
    out.ok_or_else(|| Error::InvalidArgument("max_pool2d: empty kernel".into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn composed_and_custom_agree() {
        let x = Tensor::randn(0f32, 1.0, (2, 3, 9, 7), &Device::Cpu).unwrap();
        let a = max_pool2d(&x, 3, 2, 1).unwrap();
        let b = max_pool2d_composed(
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
