//! The layers: [`SubMConv3d`], [`SparseConv3d`] and [`SparseInverseConv3d`], with spconv's semantics and
//! initialisation, and the weight layout `[k0, k1, k2, c_in, c_out]`.
//!
//! # Weight layout
//! A layer's `weight` is `[k0, k1, k2, c_in, c_out]`: per kernel offset one `c_in x c_out` matrix, the operand
//! of the offset's GEMM as it is (spconv 1.x's "RSCK"). It is the layout of the checkpoints BEVFusion
//! publishes (its bundled spconv 1.x and mmcv's sparse convs store `weight` as `(*kernel_size, in, out)`), so
//! their `encoders.lidar.backbone.*.weight` tensors load unchanged. spconv 2.x stores `[c_out, k0, k1, k2,
//! c_in]` ("KRSC", `ALL_WEIGHT_IS_KRSC` in 2.2+): a spconv 2.x weight `w2` is `w2.permute(1, 2, 3, 4, 0)` here,
//! and a weight here is `w.permute(4, 0, 1, 2, 3)` there (what the spconv parity test does).

use std::sync::Arc;

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use crate::cache::{IndexKey, RulebookCache};
use crate::geometry::ConvGeometry;
use crate::op::SparseConvOp;
use crate::rulebook::{Direction, Rulebook};
use crate::tensor::SparseTensor;
use crate::{Error, Result, generic};

/// Kernel, stride, padding, dilation (per spatial axis) and bias of a sparse conv layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SparseConvConfig {
    /// Kernel size per axis.
    pub kernel: [usize; 3],
    /// Stride per axis (1 for a submanifold layer).
    pub stride: [usize; 3],
    /// Padding per axis (ignored by a submanifold layer, which centres its kernel).
    pub padding: [usize; 3],
    /// Dilation per axis.
    pub dilation: [usize; 3],
    /// Whether the layer has a bias (mmdet3d's conv + BN blocks have none).
    pub bias: bool,
}

impl SparseConvConfig {
    /// A `k x k x k` kernel, stride 1, no padding, no dilation, no bias.
    pub fn cube(kernel: usize) -> Self {
        SparseConvConfig {
            kernel: [kernel; 3],
            stride: [1; 3],
            padding: [0; 3],
            dilation: [1; 3],
            bias: false,
        }
    }

    /// The same with this stride.
    pub fn with_stride(self, stride: [usize; 3]) -> Self {
        SparseConvConfig { stride, ..self }
    }

    /// The same with this padding.
    pub fn with_padding(self, padding: [usize; 3]) -> Self {
        SparseConvConfig { padding, ..self }
    }

    /// The same with this dilation.
    pub fn with_dilation(self, dilation: [usize; 3]) -> Self {
        SparseConvConfig { dilation, ..self }
    }

    /// The same with a bias.
    pub fn with_bias(self) -> Self {
        SparseConvConfig { bias: true, ..self }
    }
}

/// The variables of a layer and the dispatch between the fused and the generic path.
#[derive(Debug, Clone)]
struct Core {
    weight: Tensor,
    bias: Option<Tensor>,
    c_in: usize,
}

impl Core {
    /// `weight [k0, k1, k2, c_in, c_out]` and `bias [c_out]` under `vb`, uniform in `±1/sqrt(c_in·k0·k1·k2)`
    /// (spconv's `reset_parameters`: PyTorch's Kaiming-uniform with `a = sqrt(5)`).
    fn new(c_in: usize, c_out: usize, kernel: [usize; 3], bias: bool, vb: VarBuilder) -> Result<Self> {
        let fan_in = c_in * kernel.iter().product::<usize>();
        let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let [k0, k1, k2] = kernel;
        let weight = vb.get_with_hints((k0, k1, k2, c_in, c_out), "weight", init)?;
        let bias = match bias {
            true => Some(vb.get_with_hints(c_out, "bias", init)?),
            false => None,
        };
        Ok(Core { weight, bias, c_in })
    }

    /// A submanifold or strided layer's forward: its rulebook from `cache` under `key`, or built.
    fn forward(
        &self,
        key: Option<&IndexKey>,
        geometry: ConvGeometry,
        x: &SparseTensor,
        cache: &mut RulebookCache,
    ) -> Result<SparseTensor> {
        let book = cache.rulebook(key, x.sites(), geometry)?;
        self.run(book, Direction::Forward, x)
    }

    fn run(&self, rulebook: Arc<Rulebook>, dir: Direction, x: &SparseTensor) -> Result<SparseTensor> {
        if x.channels() != self.c_in {
            return Err(Error::Shape(format!(
                "{} input channels for a layer of {}",
                x.channels(),
                self.c_in
            )));
        }
        let sites = match dir {
            Direction::Forward => rulebook.output().clone(),
            Direction::Inverse => rulebook.input().clone(),
        };
        let f = x.features();
        let out = if generic::use_fused(f) {
            let (f, w) = (f.contiguous()?, self.weight.contiguous()?);
            let op = SparseConvOp { rulebook, dir };
            match &self.bias {
                Some(b) => f.apply_op3(&w, &b.contiguous()?, op)?,
                None => f.apply_op2(&w, op)?,
            }
        } else {
            generic::conv(&rulebook, dir, f, &self.weight, self.bias.as_ref())?
        };
        SparseTensor::new(out, sites)
    }
}

/// A submanifold sparse convolution (spconv's `SubMConv3d`): output on the input's sites, odd kernel centred.
#[derive(Debug, Clone)]
pub struct SubMConv3d {
    core: Core,
    geometry: ConvGeometry,
    key: Option<IndexKey>,
}

impl SubMConv3d {
    /// A layer `c_in -> c_out` (`weight`, and `bias` if configured, under `vb`); `key` shares the rulebook
    /// with the other layers of that key. Stride and padding must be left at 1 and 0.
    pub fn new(
        c_in: usize,
        c_out: usize,
        cfg: SparseConvConfig,
        key: Option<IndexKey>,
        vb: VarBuilder,
    ) -> Result<Self> {
        if cfg.stride != [1; 3] || cfg.padding != [0; 3] {
            return Err(Error::Geometry(format!(
                "a submanifold layer takes no stride or padding, got {:?} / {:?}",
                cfg.stride, cfg.padding
            )));
        }
        Ok(SubMConv3d {
            core: Core::new(c_in, c_out, cfg.kernel, cfg.bias, vb)?,
            geometry: ConvGeometry::submanifold(cfg.kernel, cfg.dilation)?,
            key,
        })
    }

    /// The convolution on `x`'s sites (its rulebook from `cache` under the layer's key, or built).
    pub fn forward(&self, x: &SparseTensor, cache: &mut RulebookCache) -> Result<SparseTensor> {
        self.core.forward(self.key.as_ref(), self.geometry, x, cache)
    }
}

/// A regular sparse convolution (spconv's `SparseConv3d`): output on every site the kernel reaches from an
/// active input, sorted by `(batch, d0, d1, d2)`.
#[derive(Debug, Clone)]
pub struct SparseConv3d {
    core: Core,
    geometry: ConvGeometry,
    key: Option<IndexKey>,
}

impl SparseConv3d {
    /// A layer `c_in -> c_out`; with a `key`, it stores its rulebook for a [`SparseInverseConv3d`].
    pub fn new(
        c_in: usize,
        c_out: usize,
        cfg: SparseConvConfig,
        key: Option<IndexKey>,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(SparseConv3d {
            core: Core::new(c_in, c_out, cfg.kernel, cfg.bias, vb)?,
            geometry: ConvGeometry::strided(cfg.kernel, cfg.stride, cfg.padding, cfg.dilation)?,
            key,
        })
    }

    /// The convolution of `x` (its output grid from [`ConvGeometry::output_shape`]).
    pub fn forward(&self, x: &SparseTensor, cache: &mut RulebookCache) -> Result<SparseTensor> {
        self.core.forward(self.key.as_ref(), self.geometry, x, cache)
    }
}

/// The inverse of a [`SparseConv3d`] (spconv's `SparseInverseConv3d`, the FPN-style decoders' upsampling):
/// from that layer's output sites back to its input sites, through its rulebook with the roles swapped.
#[derive(Debug, Clone)]
pub struct SparseInverseConv3d {
    core: Core,
    kernel: [usize; 3],
    key: IndexKey,
}

impl SparseInverseConv3d {
    /// A layer `c_in -> c_out` inverting the strided layer of `key` (same kernel size). Only the kernel and
    /// the bias of `cfg` are used.
    pub fn new(
        c_in: usize,
        c_out: usize,
        cfg: SparseConvConfig,
        key: IndexKey,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(SparseInverseConv3d {
            core: Core::new(c_in, c_out, cfg.kernel, cfg.bias, vb)?,
            kernel: cfg.kernel,
            key,
        })
    }

    /// `x` (on the output sites of the strided layer of the key) mapped back to that layer's input sites.
    pub fn forward(&self, x: &SparseTensor, cache: &mut RulebookCache) -> Result<SparseTensor> {
        let book = cache.inverse(&self.key, x.sites(), self.kernel)?;
        self.core.run(book, Direction::Inverse, x)
    }
}

/// The variables' accessors of each layer.
macro_rules! variables {
    ($($layer:ty),*) => {$(
        impl $layer {
            /// The weight `[k0, k1, k2, c_in, c_out]`.
            pub fn weight(&self) -> &Tensor {
                &self.core.weight
            }

            /// The bias, if any.
            pub fn bias(&self) -> Option<&Tensor> {
                self.core.bias.as_ref()
            }
        }
    )*};
}
variables!(SubMConv3d, SparseConv3d, SparseInverseConv3d);
