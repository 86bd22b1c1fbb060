//! conv2d as `im2col` + one GEMM per image on the CPU, with its own backward (two GEMMs + `col2im`).
//!
//! candle 0.11's CPU conv2d copies the input to NHWC on one thread and runs one small GEMM per
//! 512-pixel tile; its input gradient goes through the direct-loop `conv_transpose2d` (about 5x the
//! forward, docs/candle-notes.md §1.3), and its backward fails for strided convs whose height and width
//! leave different remainders. Here, per image, `y = W (c_out, K) · cols (K, oh·ow)` with
//! `K = c_in·kh·kw`, written straight into the NCHW output by the `gemm` crate (AVX-512 kernels,
//! rayon threads), the bias pre-filled into the output. The backward is two custom ops:
//! `dW = Σ_b gy_b · cols_bᵀ` (the columns are recomputed, nothing is kept between forward and
//! backward; `dW` is accumulated column-major, so the GEMM packs the `c_out x t` gradient tile
//! instead of the 9·c_in x t columns, 9 % of the tiny training step before; the bias gradient is a
//! row sum of `gy`) and `dx = col2im(Wᵀ · gy_b)`. A 1x1 stride-1
//! unpadded conv skips `im2col`/`col2im` (the input *is* the column matrix). `im2col` and `col2im`
//! are parallel over input planes (race-free, deterministic). f32 and f64.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::gemm::{MatRef, Real, in_pool, matmul, matmul_strided};

/// Geometry of a conv window (dilation 1, one group).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ConvGeom {
    pub(crate) kh: usize,
    pub(crate) kw: usize,
    pub(crate) stride: usize,
    pub(crate) padding: usize,
}

/// Sizes of one convolution.
#[derive(Debug, Clone, Copy)]
pub(super) struct Dims {
    pub(super) b: usize,
    pub(super) c: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) co: usize,
    pub(super) oh: usize,
    pub(super) ow: usize,
}

impl Dims {
    fn k(&self, g: &ConvGeom) -> usize {
        self.c * g.kh * g.kw
    }

    fn n(&self) -> usize {
        self.oh * self.ow
    }
}

impl ConvGeom {
    /// Output size of an `h x w` input, or an error when the kernel does not fit.
    fn out_hw(&self, h: usize, w: usize) -> candle_core::Result<(usize, usize)> {
        if h + 2 * self.padding < self.kh || w + 2 * self.padding < self.kw || self.stride == 0 {
            candle_core::bail!(
                "conv: kernel {}x{} (stride {}, padding {}) does not fit a {h}x{w} input",
                self.kh,
                self.kw,
                self.stride,
                self.padding
            );
        }
        Ok((
            (h + 2 * self.padding - self.kh) / self.stride + 1,
            (w + 2 * self.padding - self.kw) / self.stride + 1,
        ))
    }

    /// A 1x1, stride-1, unpadded conv: the input is its own column matrix.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.padding == 0
    }

    pub(super) fn dims(&self, x: &Shape, w: &Shape) -> candle_core::Result<Dims> {
        let (b, c, h, wd) = x.dims4()?;
        let (co, ci, kh, kw) = w.dims4()?;
        if ci != c || kh != self.kh || kw != self.kw {
            candle_core::bail!(
                "conv: weight {w:?} does not fit input {x:?} and kernel {}x{}",
                self.kh,
                self.kw
            );
        }
        let (oh, ow) = self.out_hw(h, wd)?;
        Ok(Dims {
            b,
            c,
            h,
            w: wd,
            co,
            oh,
            ow,
        })
    }

    /// For output index `o` and kernel offset `k`, the input index (or `None` in the padding).
    #[inline]
    fn src(&self, o: usize, k: usize, len: usize) -> Option<usize> {
        let i = (o * self.stride + k).wrapping_sub(self.padding);
        (i < len).then_some(i)
    }

    /// The valid output range `[lo, hi)` of a stride-1 row for kernel offset `k` (`ix = ox + k - pad`).
    #[inline]
    fn stride1_span(&self, k: usize, len: usize, out: usize) -> (usize, usize) {
        let lo = self.padding.saturating_sub(k).min(out);
        let hi = (len + self.padding).saturating_sub(k).min(out);
        (lo, hi.max(lo))
    }

    /// Output rows per tile: the columns of one tile (`K x rows·ow`) fit in about 2 MB (one L2),
    /// so `im2col` writes and the GEMM packing reads stay in cache.
    fn tile_rows(&self, d: &Dims) -> usize {
        (TILE_ELEMS / (d.k(self) * d.ow).max(1)).clamp(1, d.oh.max(1))
    }

    /// Output rows `oy0..oy1` of one image `(c, h, w)` -> columns `(c·kh·kw, (oy1-oy0)·ow)`, rows
    /// ordered `(c, ky, kx)` like the kernel. Every element is written (padding as zero).
    fn im2col<T: Real>(&self, x: &[T], d: &Dims, oy0: usize, oy1: usize, col: &mut [T]) {
        let (ow, kk, t) = (d.ow, self.kh * self.kw, (oy1 - oy0) * d.ow);
        col[..d.c * kk * t]
            .par_chunks_mut(kk * t)
            .zip(x.par_chunks(d.h * d.w))
            .for_each(|(rows, plane)| {
                for ky in 0..self.kh {
                    for kx in 0..self.kw {
                        let row = &mut rows[(ky * self.kw + kx) * t..][..t];
                        for oy in oy0..oy1 {
                            let dst = &mut row[(oy - oy0) * ow..(oy - oy0 + 1) * ow];
                            let Some(iy) = self.src(oy, ky, d.h) else {
                                dst.iter_mut().for_each(|v| *v = T::zero());
                                continue;
                            };
                            let src = &plane[iy * d.w..(iy + 1) * d.w];
                            if self.stride == 1 {
                                let (lo, hi) = self.stride1_span(kx, d.w, ow);
                                dst[..lo].iter_mut().for_each(|v| *v = T::zero());
                                dst[hi..].iter_mut().for_each(|v| *v = T::zero());
                                if lo < hi {
                                    dst[lo..hi].copy_from_slice(
                                        &src[lo + kx - self.padding..hi + kx - self.padding],
                                    );
                                }
                            } else {
                                for (ox, v) in dst.iter_mut().enumerate() {
                                    *v = match self.src(ox, kx, d.w) {
                                        Some(ix) => src[ix],
                                        None => T::zero(),
                                    };
                                }
                            }
                        }
                    }
                }
            });
    }

    /// Adjoint of [`ConvGeom::im2col`]: adds the columns of output rows `oy0..oy1` into one image.
    fn col2im<T: Real>(&self, col: &[T], d: &Dims, oy0: usize, oy1: usize, x: &mut [T]) {
        let (ow, kk, t) = (d.ow, self.kh * self.kw, (oy1 - oy0) * d.ow);
        x.par_chunks_mut(d.h * d.w)
            .zip(col[..d.c * kk * t].par_chunks(kk * t))
            .for_each(|(plane, rows)| {
                for ky in 0..self.kh {
                    for kx in 0..self.kw {
                        let row = &rows[(ky * self.kw + kx) * t..][..t];
                        for oy in oy0..oy1 {
                            let Some(iy) = self.src(oy, ky, d.h) else { continue };
                            let dst = &mut plane[iy * d.w..(iy + 1) * d.w];
                            let src = &row[(oy - oy0) * ow..(oy - oy0 + 1) * ow];
                            if self.stride == 1 {
                                let (lo, hi) = self.stride1_span(kx, d.w, ow);
                                if lo < hi {
                                    let dst = &mut dst[lo + kx - self.padding..hi + kx - self.padding];
                                    T::add_assign_slice(dst, &src[lo..hi]);
                                }
                            } else {
                                for (ox, &v) in src.iter().enumerate() {
                                    if let Some(ix) = self.src(ox, kx, d.w) {
                                        dst[ix] += v;
                                    }
                                }
                            }
                        }
                    }
                }
            });
    }

    /// Output-row tiles `(oy0, oy1)` of one image.
    fn tiles(&self, d: &Dims) -> impl Iterator<Item = (usize, usize)> {
        let rows = if self.pointwise() {
            d.oh.max(1)
        } else {
            self.tile_rows(d)
        };
        let oh = d.oh;
        (0..oh.div_ceil(rows)).map(move |i| (i * rows, ((i + 1) * rows).min(oh)))
    }

    /// Scratch elements for one tile's columns (none for a pointwise conv).
    fn scratch_len(&self, d: &Dims) -> usize {
        if self.pointwise() {
            0
        } else {
            d.k(self) * self.tile_rows(d) * d.ow
        }
    }

    /// `y = conv(x, w) [+ bias]` for contiguous slices (on the rayon pool, see [`in_pool`]).
    pub(super) fn forward<T: Real>(
        &self,
        x: &[T],
        w: &[T],
        bias: Option<&[T]>,
        d: &Dims,
    ) -> candle_core::Result<Vec<T>> {
        in_pool(|| self.forward_here(x, w, bias, d))
    }

    fn forward_here<T: Real>(
        &self,
        x: &[T],
        w: &[T],
        bias: Option<&[T]>,
        d: &Dims,
    ) -> candle_core::Result<Vec<T>> {
        let (k, n, plane) = (d.k(self), d.n(), d.c * d.h * d.w);
        let mut y = vec![T::zero(); d.b * d.co * n];
        T::with_scratch(self.scratch_len(d), |col| {
            for (bi, yb) in y.chunks_mut(d.co * n).enumerate() {
                let xb = &x[bi * plane..(bi + 1) * plane];
                if let Some(bias) = bias {
                    yb.par_chunks_mut(n)
                        .zip(bias)
                        .for_each(|(row, &bv)| row.iter_mut().for_each(|v| *v = bv));
                }
                for (oy0, oy1) in self.tiles(d) {
                    let t = (oy1 - oy0) * d.ow;
                    let cols: &[T] = if self.pointwise() {
                        xb
                    } else {
                        self.im2col(xb, d, oy0, oy1, col);
                        col
                    };
                    let dst = &mut yb[oy0 * d.ow..];
                    matmul(
                        d.co,
                        t,
                        k,
                        MatRef::rows(w, k),
                        MatRef::rows(cols, t),
                        dst,
                        n,
                        bias.is_some(),
                    )?;
                }
            }
            Ok::<(), candle_core::Error>(())
        })?;
        Ok(y)
    }

    /// `dW (c_out, K)` followed by `db (c_out)` when `with_bias` (on the rayon pool).
    fn grad_weight<T: Real>(
        &self,
        x: &[T],
        gy: &[T],
        d: &Dims,
        with_bias: bool,
    ) -> candle_core::Result<Vec<T>> {
        in_pool(|| self.grad_weight_here(x, gy, d, with_bias))
    }

    fn grad_weight_here<T: Real>(
        &self,
        x: &[T],
        gy: &[T],
        d: &Dims,
        with_bias: bool,
    ) -> candle_core::Result<Vec<T>> {
        let (k, n, plane) = (d.k(self), d.n(), d.c * d.h * d.w);
        let mut out = vec![T::zero(); d.co * k + if with_bias { d.co } else { 0 }];
        let (dw, db) = out.split_at_mut(d.co * k);
        // dW is accumulated column-major (`dwt[i·c_out + o]`) so that the GEMM packs the small `gy`
        // tile rather than the column matrix (see `matmul_strided`), then transposed into `dw`.
        let mut dwt = vec![T::zero(); d.co * k];
        T::with_scratch(self.scratch_len(d), |col| {
            let mut first = true;
            for bi in 0..d.b {
                let xb = &x[bi * plane..(bi + 1) * plane];
                let gb = &gy[bi * d.co * n..(bi + 1) * d.co * n];
                for (oy0, oy1) in self.tiles(d) {
                    let t = (oy1 - oy0) * d.ow;
                    let cols: &[T] = if self.pointwise() {
                        xb
                    } else {
                        self.im2col(xb, d, oy0, oy1, col);
                        col
                    };
                    let g = MatRef {
                        data: &gb[oy0 * d.ow..],
                        rs: n,
                        cs: 1,
                    };
                    let cols_t = MatRef::transposed(cols, t);
                    matmul_strided(d.co, k, t, g, cols_t, &mut dwt, (1, d.co), !first)?;
                    first = false;
                }
                if with_bias {
                    db.par_iter_mut()
                        .zip(gb.par_chunks(n))
                        .for_each(|(acc, row)| *acc += row.iter().fold(T::zero(), |s, &v| s + v));
                }
            }
            Ok::<(), candle_core::Error>(())
        })?;
        dw.par_chunks_mut(k).enumerate().for_each(|(o, row)| {
            for (i, v) in row.iter_mut().enumerate() {
                *v = dwt[i * d.co + o];
            }
        });
        Ok(out)
    }

    /// `dx = col2im(Wᵀ · gy_b)` per image and tile (on the rayon pool).
    fn grad_input<T: Real>(&self, gy: &[T], w: &[T], d: &Dims) -> candle_core::Result<Vec<T>> {
        in_pool(|| self.grad_input_here(gy, w, d))
    }

    fn grad_input_here<T: Real>(&self, gy: &[T], w: &[T], d: &Dims) -> candle_core::Result<Vec<T>> {
        let (k, n, plane) = (d.k(self), d.n(), d.c * d.h * d.w);
        let mut dx = vec![T::zero(); d.b * plane];
        let wt = MatRef::transposed(w, k);
        T::with_scratch(self.scratch_len(d), |col| {
            for (bi, dxb) in dx.chunks_mut(plane).enumerate() {
                let gb = &gy[bi * d.co * n..(bi + 1) * d.co * n];
                if self.pointwise() {
                    matmul(k, n, d.co, wt, MatRef::rows(gb, n), dxb, n, false)?;
                    continue;
                }
                for (oy0, oy1) in self.tiles(d) {
                    let t = (oy1 - oy0) * d.ow;
                    let g = MatRef {
                        data: &gb[oy0 * d.ow..],
                        rs: n,
                        cs: 1,
                    };
                    matmul(k, t, d.co, wt, g, col, t, false)?;
                    self.col2im(col, d, oy0, oy1, dxb);
                }
            }
            Ok::<(), candle_core::Error>(())
        })?;
        Ok(dx)
    }
}

/// Target size of one tile's column matrix, in elements (2 MB of f32).
const TILE_ELEMS: usize = 1 << 19;

pub(super) fn slice<'a, T: Real>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => candle_core::bail!("conv: {what} must be contiguous"),
    }
}

/// Dispatches `$body` on the f32/f64 storage of `$s`, binding `$t` to the element type.
macro_rules! by_dtype {
    ($s:expr, $t:ident => $body:expr) => {
        match $s {
            CpuStorage::F32(_) => {
                type $t = f32;
                let v = $body;
                CpuStorage::F32(v)
            }
            CpuStorage::F64(_) => {
                type $t = f64;
                let v = $body;
                CpuStorage::F64(v)
            }
            _ => candle_core::bail!("conv: only f32 and f64 are supported"),
        }
    };
}

/// The forward op: `(x, w)` or `(x, w, bias)` -> `y`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Conv2dOp(pub(crate) ConvGeom);

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "calico-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.0.dims(l1.shape(), l2.shape())?;
        let y = by_dtype!(s1, T => self.0.forward::<T>(slice(s1, l1, "input")?, slice(s2, l2, "weight")?, None, &d)?);
        Ok((y, Shape::from((d.b, d.co, d.oh, d.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = conv_grads(self.0, x, w, gy)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for Conv2dOp {
    fn name(&self) -> &'static str {
        "calico-conv2d-bias"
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
        let d = self.0.dims(l1.shape(), l2.shape())?;
        if l3.shape().elem_count() != d.co {
            candle_core::bail!("conv: bias {:?} for {} output channels", l3.shape(), d.co);
        }
        let y = by_dtype!(s1, T => self.0.forward::<T>(
            slice(s1, l1, "input")?,
            slice(s2, l2, "weight")?,
            Some(slice(s3, l3, "bias")?),
            &d
        )?);
        Ok((y, Shape::from((d.b, d.co, d.oh, d.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gy = gy.contiguous()?;
        let dx = gy.apply_op2_no_bwd(
            w,
            &GradInput {
                geo: self.0,
                x: x.shape().clone(),
            },
        )?;
        let g = x.apply_op2_no_bwd(
            &gy,
            &GradWeight {
                geo: self.0,
                w: w.shape().clone(),
                bias: true,
            },
        )?;
        let nw = w.elem_count();
        let dw = g.narrow(0, 0, nw)?.reshape(w.shape())?;
        let db = g.narrow(0, nw, g.elem_count() - nw)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `(dx, dW)` of a conv without bias for the output gradient `gy`: the two backward ops.
pub(super) fn conv_grads(
    geo: ConvGeom,
    x: &Tensor,
    w: &Tensor,
    gy: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let gy = gy.contiguous()?;
    let dx = gy.apply_op2_no_bwd(
        w,
        &GradInput {
            geo,
            x: x.shape().clone(),
        },
    )?;
    let dw = x.apply_op2_no_bwd(
        &gy,
        &GradWeight {
            geo,
            w: w.shape().clone(),
            bias: false,
        },
    )?;
    Ok((dx, dw.reshape(w.shape())?))
}

/// `(x, gy)` -> flat `[dW, db?]`.
struct GradWeight {
    geo: ConvGeom,
    w: Shape,
    bias: bool,
}

impl CustomOp2 for GradWeight {
    fn name(&self) -> &'static str {
        "calico-conv2d-grad-weight"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.geo.dims(l1.shape(), &self.w)?;
        if l2.shape().dims() != [d.b, d.co, d.oh, d.ow] {
            candle_core::bail!(
                "conv backward: gradient {:?} does not match output of {:?}",
                l2.shape(),
                l1.shape()
            );
        }
        let g = by_dtype!(s1, T => self.geo.grad_weight::<T>(slice(s1, l1, "input")?, slice(s2, l2, "gradient")?, &d, self.bias)?);
        let len = self.w.elem_count() + if self.bias { d.co } else { 0 };
        Ok((g, Shape::from(len)))
    }
}

/// `(gy, w)` -> `dx`.
struct GradInput {
    geo: ConvGeom,
    x: Shape,
}

impl CustomOp2 for GradInput {
    fn name(&self) -> &'static str {
        "calico-conv2d-grad-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.geo.dims(&self.x, l2.shape())?;
        if l1.shape().dims() != [d.b, d.co, d.oh, d.ow] {
            candle_core::bail!(
                "conv backward: gradient {:?} does not match input {:?}",
                l1.shape(),
                self.x
            );
        }
        let dx = by_dtype!(s1, T => self.geo.grad_input::<T>(slice(s1, l1, "gradient")?, slice(s2, l2, "weight")?, &d)?);
        Ok((dx, self.x.clone()))
    }
}

/// `conv2d(x, weight) [+ bias]` (dilation 1, one group, CPU f32/f64) through [`Conv2dOp`].
///
/// # Shapes
/// `x: (b, c_in, h, w)`, `weight: (c_out, c_in, kh, kw)`, `bias: (c_out,)` -> `(b, c_out, oh, ow)`
pub(crate) fn conv2d_gemm(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> candle_core::Result<Tensor> {
    let (_, _, kh, kw) = weight.dims4()?;
    let op = Conv2dOp(ConvGeom {
        kh,
        kw,
        stride,
        padding,
    });
    let (x, weight) = (x.contiguous()?, weight.contiguous()?);
    match bias {
        Some(b) => x.apply_op3(&weight, &b.contiguous()?, op),
        None => x.apply_op2(&weight, op),
    }
}
