//! Transposed convolution whose kernel equals its stride (SECONDFPN's upsampling), as one CPU
//! custom op with its own backward where [`calico_ops::use_fused`] holds, and its generic twin
//! (matmul + pixel shuffle, `conv_transpose_k_eq_s_composed`) everywhere else.
//!
//! candle's CPU `conv_transpose2d` is a direct loop (docs/candle-notes.md §1.3); with kernel = stride every
//! output pixel receives exactly one input pixel, so the op is one GEMM `Y = Wᵀ·X` per image followed
//! by a pixel shuffle. Composed from candle ops (matmul, reshape, permute, `contiguous`) the shuffle is
//! a strided copy forward and, in backward, a strided permute plus two gradient accumulations of the
//! full output; here the GEMM writes to a thread-local scratch and the shuffle writes the output
//! directly, and the backward gathers the gradient into GEMM layout once and runs the two GEMMs
//! `dX = W·G`, `dW = Σ_b X·Gᵀ` (images in order, so the result does not depend on the thread count).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::gemm::{MatRef, Real, matmul};
use crate::Result;

/// `out[.., i·s + di, j·s + dj] = (Wᵀ·X)[(co·s + di)·s + dj, i·w + j]`.
///
/// # Shapes
/// - `x`: `(b, c_in, h, w)`, `weight`: `(c_in, c_out, s, s)` (PyTorch layout)
/// - output: `(b, c_out, h·s, w·s)`
pub(crate) fn conv_transpose_k_eq_s(x: &Tensor, weight: &Tensor, s: usize) -> Result<Tensor> {
    let fused = s > 1 && calico_ops::use_fused(x) && x.dtype() == DType::F32 && weight.dtype() == DType::F32;
    if !fused {
        return conv_transpose_k_eq_s_composed(x, weight, s);
    }
    let (_, c_in, _, _) = x.dims4()?;
    let (wc_in, _, ks, ks2) = weight.dims4()?;
    if (wc_in, ks, ks2) != (c_in, s, s) {
        return Err(crate::Error::shape(
            "transposed conv weight",
            (c_in, "c_out", s, s),
            weight.dims(),
        ));
    }
    Ok(x.contiguous()?.apply_op2(&weight.contiguous()?, DeconvOp { s })?)
}

/// [`conv_transpose_k_eq_s`] composed from candle ops (matmul + pixel shuffle by permute), the
/// generic twin: the path for stride 1, in the generic mode and off the CPU.
pub(crate) fn conv_transpose_k_eq_s_composed(x: &Tensor, weight: &Tensor, s: usize) -> Result<Tensor> {
    let (b, c_in, h, w) = x.dims4()?;
    let c_out = weight.dim(1)?;
    if s == 1 {
        // (c_out, c_in) @ (b, c_in, h·w): a 1×1 conv.
        let wt = weight.reshape((c_in, c_out))?.t()?;
        let y = wt.broadcast_matmul(&x.reshape((b, c_in, h * w))?)?;
        return Ok(y.reshape((b, c_out, h, w))?);
    }
    // (c_out·s·s, c_in) @ (b, c_in, h·w) → (b, c_out, s, s, h, w)
    let wt = weight.reshape((c_in, c_out * s * s))?.t()?;
    let y = wt.broadcast_matmul(&x.reshape((b, c_in, h * w))?)?;
    let y = y.reshape((b, c_out, s, s, h, w))?;
    // → (b, c_out, h, s, w, s): out[.., i·s + di, j·s + dj] = y[.., di, dj, i, j]
    let y = y.permute((0, 1, 4, 2, 5, 3))?;
    Ok(y.contiguous()?.reshape((b, c_out, h * s, w * s))?)
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("transposed conv: {what} must be contiguous f32"),
    }
}

/// `(b, c_in, c_out, h, w)` of the operands.
fn dims(lx: &Layout, lw: &Layout, s: usize) -> candle_core::Result<(usize, usize, usize, usize, usize)> {
    let (b, c_in, h, w) = lx.shape().dims4()?;
    let (wc_in, c_out, k1, k2) = lw.shape().dims4()?;
    if (wc_in, k1, k2) != (c_in, s, s) {
        candle_core::bail!("transposed conv: input {:?}, weight {:?}", lx.shape(), lw.shape());
    }
    Ok((b, c_in, c_out, h, w))
}

/// Output plane of channel `co` from the GEMM rows `(co·s + di)·s + dj` (`y`: `(c_out·s·s, h·w)`).
fn shuffle_plane(plane: &mut [f32], y: &[f32], co: usize, s: usize, h: usize, w: usize) {
    let hw = h * w;
    for i in 0..h {
        for di in 0..s {
            let row = &mut plane[(i * s + di) * w * s..(i * s + di + 1) * w * s];
            for dj in 0..s {
                let src = &y[((co * s + di) * s + dj) * hw + i * w..][..w];
                for (j, &v) in src.iter().enumerate() {
                    row[j * s + dj] = v;
                }
            }
        }
    }
}

/// The inverse of [`shuffle_plane`]: GEMM rows of channel `co` from the output-gradient plane.
fn unshuffle_plane(rows: &mut [f32], plane: &[f32], s: usize, h: usize, w: usize) {
    let hw = h * w;
    for i in 0..h {
        for di in 0..s {
            let row = &plane[(i * s + di) * w * s..(i * s + di + 1) * w * s];
            for dj in 0..s {
                let dst = &mut rows[(di * s + dj) * hw + i * w..][..w];
                for (j, d) in dst.iter_mut().enumerate() {
                    *d = row[j * s + dj];
                }
            }
        }
    }
}

/// `(x: (b, c_in, h, w), weight: (c_in, c_out, s, s))` -> `(b, c_out, h·s, w·s)`.
#[derive(Debug, Clone, Copy)]
struct DeconvOp {
    s: usize,
}

impl CustomOp2 for DeconvOp {
    fn name(&self) -> &'static str {
        "calico-conv-transpose-k-eq-s"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let s = self.s;
        let (b, c_in, c_out, h, w) = dims(l1, l2, s)?;
        let (x, wt) = (slice(s1, l1, "input")?, slice(s2, l2, "weight")?);
        let (m, hw, plane) = (c_out * s * s, h * w, h * s * w * s);
        let mut out = vec![0f32; b * c_out * plane];
        for (bi, out_img) in out.chunks_mut((c_out * plane).max(1)).enumerate() {
            let xb = &x[bi * c_in * hw..(bi + 1) * c_in * hw];
            f32::with_scratch(m * hw, |y| -> candle_core::Result<()> {
                // (c_out·s·s, c_in) = weight (c_in, c_out·s·s) transposed.
                let a = MatRef::transposed(wt, m);
                matmul(m, hw, c_in, a, MatRef::rows(xb, hw), y, hw, false)?;
                let y = &*y;
                out_img
                    .par_chunks_mut(plane.max(1))
                    .enumerate()
                    .for_each(|(co, p)| shuffle_plane(p, y, co, s, h, w));
                Ok(())
            })?;
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c_out, h * s, w * s))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let both = grad
            .contiguous()?
            .apply_op3_no_bwd(x, weight, &DeconvGrad { s: self.s })?;
        let n = x.elem_count();
        let dx = both.narrow(0, 0, n)?.reshape(x.shape())?;
        let dw = both.narrow(0, n, weight.elem_count())?.reshape(weight.shape())?;
        Ok((Some(dx), Some(dw)))
    }
}

/// `(g, x, weight)` -> flat `[dx | dweight]`.
struct DeconvGrad {
    s: usize,
}

impl CustomOp3 for DeconvGrad {
    fn name(&self) -> &'static str {
        "calico-conv-transpose-k-eq-s-grad"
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
        let s = self.s;
        let (b, c_in, c_out, h, w) = dims(l2, l3, s)?;
        let (g, x, wt) = (
            slice(s1, l1, "gradient")?,
            slice(s2, l2, "input")?,
            slice(s3, l3, "weight")?,
        );
        let (m, hw, plane) = (c_out * s * s, h * w, h * s * w * s);
        if g.len() != b * c_out * plane {
            candle_core::bail!("transposed conv backward: gradient {:?}", l1.shape());
        }
        let mut out = vec![0f32; x.len() + wt.len()];
        let (dx, dw) = out.split_at_mut(x.len());
        for bi in 0..b {
            let g_img = &g[bi * c_out * plane..(bi + 1) * c_out * plane];
            let xb = &x[bi * c_in * hw..(bi + 1) * c_in * hw];
            let dxb = &mut dx[bi * c_in * hw..(bi + 1) * c_in * hw];
            f32::with_scratch(m * hw, |gm| -> candle_core::Result<()> {
                gm.par_chunks_mut((s * s * hw).max(1))
                    .zip(g_img.par_chunks(plane.max(1)))
                    .for_each(|(rows, p)| unshuffle_plane(rows, p, s, h, w));
                let gm = &*gm;
                // dX (c_in, hw) = W (c_in, m) · G (m, hw)
                matmul(
                    c_in,
                    hw,
                    m,
                    MatRef::rows(wt, m),
                    MatRef::rows(gm, hw),
                    dxb,
                    hw,
                    false,
                )?;
                // dW (c_in, m) += X (c_in, hw) · Gᵀ (hw, m)
                matmul(
                    c_in,
                    m,
                    hw,
                    MatRef::rows(xb, hw),
                    MatRef::transposed(gm, hw),
                    dw,
                    m,
                    bi > 0,
                )
            })?;
        }
        Ok((CpuStorage::F32(out), Shape::from(x.len() + wt.len())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn seeded(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| {
                let h = (i as u64 + 1)
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(seed.wrapping_mul(1442695040888963407));
                (2.0 * ((h >> 11) as f64 / (1u64 << 53) as f64) - 1.0) as f32
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn flat(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn max_rel(a: &[f32], b: &[f32]) -> f32 {
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    /// Output and both gradients of `f` for the upstream gradient `gy`.
    fn run(
        f: impl Fn(&Tensor, &Tensor) -> Tensor,
        x: &Var,
        w: &Var,
        gy: &Tensor,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let y = f(x.as_tensor(), w.as_tensor());
        let g = (&y * gy).unwrap().sum_all().unwrap().backward().unwrap();
        (flat(&y), flat(g.get(x).unwrap()), flat(g.get(w).unwrap()))
    }

    #[test]
    fn fused_matches_composed_and_candle() {
        for (s, (b, c_in, c_out, h, w)) in [(2, (2, 5, 3, 4, 7)), (4, (1, 8, 6, 3, 5))] {
            let x = Var::from_tensor(&seeded(&[b, c_in, h, w], 1)).unwrap();
            let wt = Var::from_tensor(&seeded(&[c_in, c_out, s, s], 2)).unwrap();
            let gy = seeded(&[b, c_out, h * s, w * s], 3);
            let fused = run(|x, w| conv_transpose_k_eq_s(x, w, s).unwrap(), &x, &wt, &gy);
            let composed = run(
                |x, w| conv_transpose_k_eq_s_composed(x, w, s).unwrap(),
                &x,
                &wt,
                &gy,
            );
            let candle = flat(
                &x.as_tensor()
                    .conv_transpose2d(wt.as_tensor(), 0, 0, s, 1)
                    .unwrap(),
            );
            assert!(max_rel(&fused.0, &candle) < 1e-5, "s={s}: forward vs candle");
            assert!(max_rel(&fused.0, &composed.0) < 1e-5, "s={s}: forward");
            assert!(max_rel(&fused.1, &composed.1) < 1e-5, "s={s}: dx");
            assert!(max_rel(&fused.2, &composed.2) < 1e-5, "s={s}: dw");
            assert!(fused.1.iter().all(|v| v.is_finite()) && fused.2.iter().any(|v| *v != 0.0));
        }
    }

    #[test]
    fn the_generic_mode_takes_the_twin_and_trains_the_same() {
        use calico_ops::testing::compare_modes;
        for s in [2, 4] {
            let x = Var::from_tensor(&seeded(&[2, 6, 3, 5], 7)).unwrap();
            let wt = Var::from_tensor(&seeded(&[6, 4, s, s], 8)).unwrap();
            let gy = seeded(&[2, 4, 3 * s, 5 * s], 9);
            let vars = vec![("x".to_string(), x.clone()), ("w".to_string(), wt.clone())];
            let cmp = compare_modes(&vars, || {
                (conv_transpose_k_eq_s(x.as_tensor(), wt.as_tensor(), s).unwrap() * &gy)?.sum_all()
            })
            .unwrap();
            cmp.check(1e-4).unwrap();
            assert!(cmp.without_gradient().is_empty());
        }
    }

    #[test]
    fn fused_is_the_same_for_one_and_two_threads() {
        let x = Var::from_tensor(&seeded(&[2, 32, 16, 16], 4)).unwrap();
        let wt = Var::from_tensor(&seeded(&[32, 16, 2, 2], 5)).unwrap();
        let gy = seeded(&[2, 16, 32, 32], 6);
        let at = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| run(|x, w| conv_transpose_k_eq_s(x, w, 2).unwrap(), &x, &wt, &gy))
        };
        assert_eq!(at(1), at(2));
    }
}
