//! Contrastive and distillation losses of CALICO (PRC = PLRC + RAPC, RAD) and its baselines, with fused,
//! multi-threaded CPU kernels that carry their own backward, and a generic twin of each that runs on any
//! device.
//!
//! # Overview
//!
//! * [`sample_points`] draws N semantic-rich and M semantic-less points per scene (seeded,
//!   docs/method.md §4.2);
//!   [`random_grid_regions`] gives the PLRC-grid baseline its regions.
//! * [`sample_bev`] bilinearly samples BEV maps `[B, C, X, Y]` at metric points (cell-centre convention,
//!   zero outside), differentiable w.r.t. the map; [`ProjectionHead`] maps `[N, C]` to unit-norm `[N, 128]`.
//! * [`losses`]: [`plrc`], [`rapc`], [`prc`], [`rad`], [`point_contrast`], [`plrc_grid`], [`simipu`] take
//!   `[P, D]` features of the same points in two views plus region ids (−1 = semantic-less);
//!   [`bevdistill_dense`] takes two BEV maps and [`foreground_weights`] from boxes. Everything is
//!   configured by the strict, typed [`LossConfig`].
//! * Each point loss is an [`NceSpec`] (pair rule, temperature, per-point anchor weights per term), run by
//!   [`masked_nce`]: the fused CPU op where [`calico_ops::use_fused`] holds, else its generic twin
//!   [`composed_nce`]. [`sample_bev`] and [`bevdistill_dense`] dispatch the same way.
//!
//! Key design decision: all point losses share one fused op on the feature matrices instead of being
//! composed from candle tensor ops. candle's elementwise and reduction kernels are single-threaded, and a
//! symmetric InfoNCE at P = 4096 spends almost all its time in about ten passes over the P x P logits.
//! The fused op computes `s = a·bᵀ` with the multi-threaded `gemm` crate, then, in one row-blocked rayon
//! pass with a vectorised (AVX2 when available) exp, the masked log-sum-exps of rows and, for symmetric
//! terms, of columns: a shift `σ = max‖a‖·max‖b‖/τ` shared by both directions lets one exp per element
//! serve both. It caches them, and the backward overwrites `s` with `∂L/∂s` in a single pass (softmax minus
//! positive weights, one exp per element) followed by two GEMMs. Masks are never stored: the pair rules
//! (same region, region-aware, instance) are evaluated from the region ids on the fly. The only `unsafe`
//! is the `gemm` call (lengths checked first) and the call of AVX2 copies after runtime detection.
//!
//! A GPU runs exactly what `CALICO_OPS=generic` runs on the CPU (calico-ops): every fused op here has a generic
//! twin composed from candle ops with a kernel and a backward on every device (`matmul`, `log_sum_exp`,
//! `index_select`, broadcast arithmetic), whose masks and indices are computed on the device or from
//! host-side inputs (region ids, point coordinates), never read back from a device tensor. The tests compare
//! every loss and gradient both ways.
//!
//! # Example
//!
//! ```
//! use calico_contrast::{LossConfig, prc};
//! use candle_core::{Device, Tensor};
//!
//! // Four points, two regions and one semantic-less point; identical features in both views.
//! let z = Tensor::new(&[[1f32, 0.0], [0.8, 0.6], [0.0, 1.0], [-1.0, 0.0]], &Device::Cpu)?;
//! let loss = prc(&z, &z, &[0, 0, 1, -1], &LossConfig::calico())?;
//! let v = loss.to_scalar::<f32>()?;
//! assert!(v.is_finite() && v > 0.0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # Invariants
//!
//! Losses are per scene; the same point index means the same physical point in both views; fused and
//! generic (composed) paths agree to rounding (tested in f64, and in f32 through [`calico_ops::OpsMode`]).
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod bev_sample;
mod bevdistill;
mod composed;
mod config;
mod error;
mod fast;
mod fused;
mod head;
pub mod kernel;
pub mod losses;
mod sampler;

pub use bev_sample::{BevFrame, sample_bev, sample_bev_on_grid};
pub use bevdistill::{
    BevBox, bevdistill_dense, bevdistill_dense_composed, foreground_weights, gaussian_radius,
};
pub use composed::composed_nce;
pub use config::{BevDistillConfig, LossConfig, PlrcGridConfig, SimIpuConfig};
pub use error::{Error, Result};
pub use fused::{NceSpec, NceTerm, masked_nce};
pub use head::{ProjectionHead, ProjectionHeadConfig, l2_normalize};
pub use kernel::PairRule;
pub use losses::{plrc, plrc_grid, point_contrast, prc, rad, rapc, simipu};
pub use sampler::{SampledPoints, SamplerConfig, Shortfall, random_grid_regions, sample_points};
