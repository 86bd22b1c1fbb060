//! conv2d (no bias) + batch norm [+ ReLU] as one CPU custom op, with one backward.
//!
//! candle's autograd adds every gradient into the store as `zeros_like + add` (a fresh full-size
//! tensor each time), and `Tensor::op()` is crate-private, so a library can only save those passes
//! by fusing ops. Here the conv output `z` never becomes a graph node: the forward runs the conv
//! (`conv_op.rs`, the same GEMM path as [`super::Conv2d`]) and the batch norm (`batch_norm_op.rs`,
//! the same kernels as [`super::BatchNorm2d`]) back to back and keeps `z` inside the op for the
//! backward, which runs the batch-norm backward and hands its input gradient straight to the two
//! conv backward GEMMs. One full-size gradient accumulation (and the tensor it allocates) per
//! conv + BN block is gone; the arithmetic is the unfused ops' own, so outputs, gradients and
//! running statistics are bit-identical to `bn(conv(x))` (tested in `tests/nn_conv_bn.rs`).
//! `γ` and `β` travel as one `(2c,)` tensor (`cat([γ, β])`). f32 on the CPU only.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, Device, Layout, Shape, Tensor};

use super::batch_norm_op::BatchNormOp;
use super::conv_op::{ConvGeom, conv_grads, slice};

/// `(x: (b, c_in, h, w), weight: (c_out, c_in, kh, kw), γβ: (2·c_out,)) -> (b, c_out, oh, ow)`.
#[derive(Debug, Clone)]
pub(crate) struct ConvBnOp {
    geo: ConvGeom,
    bn: BatchNormOp,
    /// The conv output of the last forward (the batch norm's input), for the backward.
    conv_out: Arc<Mutex<Option<Tensor>>>,
}

impl ConvBnOp {
    pub(crate) fn new(geo: ConvGeom, bn: BatchNormOp) -> Self {
        Self {
            geo,
            bn,
            conv_out: Arc::new(Mutex::new(None)),
        }
    }
}

fn poisoned<T>(_: T) -> candle_core::Error {
    candle_core::Error::Msg("conv + batch norm op: state lock poisoned".into())
}

impl CustomOp3 for ConvBnOp {
    fn name(&self) -> &'static str {
        "calico-conv2d-batch-norm"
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
        let d = self.geo.dims(l1.shape(), l2.shape())?;
        let (x, w) = (slice::<f32>(s1, l1, "input")?, slice::<f32>(s2, l2, "weight")?);
        let gb = slice::<f32>(s3, l3, "batch-norm parameters")?;
        if gb.len() != 2 * d.co {
            candle_core::bail!(
                "conv + batch norm op: {} batch-norm parameters for {} channels",
                gb.len(),
                d.co
            );
        }
        let shape = Shape::from((d.b, d.co, d.oh, d.ow));
        let z = self.geo.forward::<f32>(x, w, None, &d)?;
        let y = self.bn.forward_f32(&z, &shape, &gb[..d.co], &gb[d.co..])?;
        let z = Tensor::from_vec(z, shape.clone(), &Device::Cpu)?;
        *self.conv_out.lock().map_err(poisoned)? = Some(z);
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        gb: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let z = self
            .conv_out
            .lock()
            .map_err(poisoned)?
            .clone()
            .ok_or_else(|| candle_core::Error::Msg("conv + batch norm backward before forward".into()))?;
        let n = z.elem_count();
        let g = self.bn.backward_flat(&z, res, grad)?;
        let gz = g.narrow(0, 0, n)?.reshape(z.shape())?;
        let dgb = g.narrow(0, n, gb.elem_count())?;
        let (dx, dw) = conv_grads(self.geo, x, w, &gz)?;
        Ok((Some(dx), Some(dw), Some(dgb)))
    }
}
