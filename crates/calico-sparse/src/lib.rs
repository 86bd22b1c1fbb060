//! Sparse 3-D convolution for candle: sparse tensors, rulebooks, and spconv's submanifold, strided and
//! inverse convolutions, with their own backward, multi-threaded and deterministic.
//!
//! # Overview
//! - [`Sites`] and [`SparseTensor`]: features `[N, C]` on active `(batch, d0, d1, d2)` sites of a
//!   `[d0, d1, d2]` grid (mmdet3d orders the axes `(z, y, x)`, BEVFusion `(x, y, z)`: the crate does not
//!   care), and [`SparseTensor::dense`] (`[B, C, d0, d1, d2]`).
//! - [`ConvGeometry`] and [`Rulebook`]: for every kernel offset the (input row, output row) pairs, built
//!   with a hash map of the active sites; a strided convolution's output sites as spconv 2.x defines them,
//!   sorted by `(batch, d0, d1, d2)` whatever the input order or thread count.
//! - [`SubMConv3d`], [`SparseConv3d`], [`SparseInverseConv3d`]: layers with spconv's initialisation and
//!   the weight layout `[k0, k1, k2, c_in, c_out]` of BEVFusion's checkpoints (the mapping to spconv 2.x's
//!   `[c_out, k0, k1, k2, c_in]` is in [`conv`]); [`IndexKey`] and [`RulebookCache`]: layers with one key
//!   share one rulebook within a forward pass (the cache is passed explicitly; there is no global state).
//!
//! A key design decision: a convolution is gather → GEMM → scatter-add per kernel offset, and the
//! rulebook stores its pairs in fixed pieces of destination rows, so each CPU thread owns the output rows
//! it writes and adds the offsets in their order: the fused CPU kernels (candle custom ops, with the
//! transposed products as their own backward) give the same bits on any number of threads. Everywhere
//! else (`CALICO_OPS=generic`, or a GPU: calico-ops's `use_fused` rule) the same convolution runs as
//! `index_select` → `matmul` → `index_add`, candle ops with a kernel and a backward on every device. Both
//! paths are tested against each other and against a dense 3-D convolution, and the layers against
//! spconv 2.3.8 (opt-in `tests/spconv_parity.rs`). Speed: `docs/results/speed-sparse-conv.md`.
//!
//! # Example
//! ```
//! use calico_sparse::{IndexKey, RulebookCache, SparseConv3d, SparseConvConfig, SparseTensor, SubMConv3d};
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//!
//! # fn main() -> calico_sparse::Result<()> {
//! let dev = Device::Cpu;
//! // Three active sites of one 4 x 4 x 4 grid, two channels each.
//! let coords = vec![[0, 1, 1, 1], [0, 1, 1, 2], [0, 3, 3, 3]];
//! let x = SparseTensor::from_coords(Tensor::ones((3, 2), DType::F32, &dev)?, coords, [4; 3], 1)?;
//! let vm = VarMap::new();
//! let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
//! let subm = SubMConv3d::new(2, 4, SparseConvConfig::cube(3), Some(IndexKey::from("subm1")), vb.pp("a"))?;
//! let down = SparseConv3d::new(4, 8, SparseConvConfig::cube(3).with_stride([2; 3]), None, vb.pp("b"))?;
//! let mut cache = RulebookCache::new();
//! let y = subm.forward(&x, &mut cache)?;
//! assert_eq!(y.features().dims(), &[3, 4]);
//! assert!(std::sync::Arc::ptr_eq(y.sites(), x.sites())); // submanifold: the same sites
//! let z = down.forward(&y, &mut cache)?;
//! assert_eq!(z.sites().spatial_shape(), [1; 3]); // (4 - 3) / 2 + 1
//! assert_eq!(z.sites().coords(), &[[0, 0, 0, 0]]); // only (1, 1, 1) and (1, 1, 2) reach it
//! assert_eq!(z.dense()?.dims(), &[1, 8, 1, 1, 1]);
//! assert_eq!(cache.len(), 1); // "subm1"
//! # Ok(())
//! # }
//! ```
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod cache;
pub mod conv;
mod error;
mod gemm;
mod generic;
mod geometry;
mod kernel;
mod op;
mod rulebook;
mod sites;
mod tensor;

pub use cache::{IndexKey, RulebookCache};
pub use conv::{SparseConv3d, SparseConvConfig, SparseInverseConv3d, SubMConv3d};
pub use error::{Error, Result};
pub use geometry::{ConvGeometry, ConvKind, MAX_KERNEL};
pub use rulebook::Rulebook;
pub use sites::Sites;
pub use tensor::SparseTensor;
