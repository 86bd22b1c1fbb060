//! Differentiable building blocks that candle 0.11 lacks or ships without a backward pass.
//!
//! candle-nn's fused `layer_norm`, `softmax_last_dim`, `rms_norm` and `sdpa` train with **no
//! gradient and no error**; `max_pool2d` with kernel != stride and `upsample_bilinear2d` have no
//! backward (see `docs/candle-notes.md` §1.1). Everything here has a backward pass and a test
//! against finite differences or known values. Each fused CPU op below runs where
//! [`calico_ops::use_fused`] holds and has a generic twin from candle ops with a kernel and a backward
//! on every device (the path of a GPU and of `CALICO_OPS=generic`), tested against it in
//! `tests/ops_generic.rs`:
//!
//! * [`LayerNorm`] and [`softmax`]: last-dimension custom ops with their own backward on the CPU
//!   (one pass per row, parallel over rows); twins composed from `mean`/`max`, `exp`, `sum`, `sqrt`.
//! * [`upsample_bilinear2d`]: PyTorch's `F.interpolate(mode="bilinear", align_corners=False)`, as two
//!   matmuls with constant interpolation matrices (so it is multi-threaded through gemm).
//! * [`max_pool2d`]: padded max pooling (the ResNet stem's 3x3/2, pad 1) as a custom op whose
//!   backward routes the gradient to the first maximum, as PyTorch does; twin: the stacked shifted
//!   views, the first maximum's index (no gradient) and `gather`, so ties go to the same element.
//! * [`BatchNorm2d`]: PyTorch `BatchNorm2d` semantics; on the CPU (train and eval, NCHW planes or
//!   channel-last `(n, c)` rows) one fused custom op, optionally with the ReLU ([`Activation`]), whose
//!   backward is one more op; twin: [`BatchNorm2d::forward_generic`] (running statistics blended on the
//!   device). Used by every module of the crate.
//! * [`DropPath`]: seeded stochastic depth.
//! * [`GridResample`]: fixed bilinear resampling of a map (the map head's BEV resample) as one
//!   gather op whose backward is one scatter, parallel over planes; twin: four `index_select`s.
//! * [`Conv2d`]: candle-nn's parameters; on the CPU one custom op: tiled `im2col` + GEMM (the `gemm`
//!   crate with its AVX-512 kernels, bias fused) and a backward of two GEMMs + `col2im` (faster than
//!   candle's tiled conv and direct-loop `conv_transpose2d` gradient, and free of candle's
//!   strided-conv backward bug on mixed-parity sizes); twin: candle's `conv2d` (cuDNN with the `cudnn`
//!   feature) with the parity fix ([`Conv2d::forward_candle`]). Used by every module of the crate.
//! * [`Conv2d::forward_bn_t`]: conv (no bias) + batch norm [+ ReLU] as one CPU op with one backward
//!   (one full-size gradient accumulation less per block than the two ops); every conv + BN pair
//!   of the crate goes through it; twin: the two layers' twins in turn.
//! * [`ConvModule`]: mmcv's conv + BN + ReLU block, with mmcv's parameter names.
//! * `conv_transpose_k_eq_s` (crate-private): SECONDFPN's kernel = stride transposed conv as one GEMM
//!   and a pixel shuffle, one op with its own backward; twin: matmul + permute.
//! * [`vars_without_gradient`]: the guard every module test uses.

mod batch_norm;
mod batch_norm_op;
mod conv;
mod conv_bn_op;
mod conv_op;
mod conv_transpose;
mod drop_path;
pub(crate) mod focal;
mod gemm;
mod grad;
mod grid_resample;
mod layer_norm;
mod pool;
mod rowwise;
mod simd;
mod softmax;
mod upsample;

pub use batch_norm::{Activation, BatchNorm2d, BatchNormConfig, MomentumOverride, recalibrate_batch_norm};
pub use conv::{Conv2d, ConvModule};
pub(crate) use conv_transpose::conv_transpose_k_eq_s;
pub use drop_path::DropPath;
pub use grad::{is_running_stat, vars_without_gradient};
pub use grid_resample::GridResample;
pub use layer_norm::LayerNorm;
pub(crate) use pool::first_max_index;
pub use pool::max_pool2d;
pub use softmax::softmax;
pub use upsample::{bilinear_matrix, upsample_bilinear2d};
