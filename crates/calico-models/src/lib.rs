//! BEVFusion-style camera and LiDAR BEV encoders, fuser, decoder and task heads in candle, trainable
//! on a CPU and sized both for the paper (`nuscenes()` presets) and for two CPU cores (`tiny()`).
//!
//! # Overview
//!
//! The model follows BEVFusion (`encoders → fuser → decoder → heads`, docs/method.md §2):
//!
//! - [`lidar`]: [`lidar::LidarEncoder`] = PointPillars or VoxelNet (`lidar.backbone`), points in, BEV map out.
//!   [`lidar::PillarEncoder`] = pillarisation on the CPU ([`lidar::pillarize`], max points
//!   per pillar, max pillars, PointPillars decoration), [`lidar::PillarFeatureNet`], a differentiable
//!   scatter to the `[B, C, X, Y]` grid ([`lidar::scatter_to_bev`], `index_add`), then a SECOND
//!   backbone + SECONDFPN neck ([`lidar::BevBackbone`]); [`lidar::VoxelNetEncoder`] = hard voxels, mean VFE,
//!   sparse 3-D convolutions, SECOND + SECONDFPN. Its output is the LiDAR BEV map that PRC
//!   contrasts (384 ch on 128×128 @ 0.8 m in the nuScenes PointPillars preset).
//! - [`camera`]: [`camera::CameraEncoder`] = ResNet-18/50 or Swin-T, `GeneralizedLSSFPN`, and the
//!   LSS view transform (depth bins, frustum geometry that undoes the image augmentation and applies
//!   the BEV augmentation, BEV pooling: on the CPU one fused lift + pool custom op, its generic twin an
//!   outer product + `index_add`); its output is the student map of RAD.
//! - [`fuser::ConvFuser`] (concat → 3×3 conv → BN → ReLU) and [`decoder::BevDecoder`] (SECOND +
//!   SECONDFPN).
//! - [`heads`]: [`heads::TransFusionHead`] (heatmap-initialised queries, one transformer decoder
//!   layer, Hungarian matching via [`heads::linear_sum_assignment`]), [`heads::CenterPointHead`],
//!   [`heads::BevSegmentationHead`]; box coding ([`heads::BoxCoder`]), Gaussian targets and the
//!   Gaussian focal, sigmoid focal and L1 losses (the focal losses one fused op each on the CPU, with
//!   generic twins).
//! - [`nn`]: differentiable building blocks candle lacks (LayerNorm, softmax, bilinear upsampling,
//!   padded max-pool with backward, the map head's bilinear grid resample [`nn::GridResample`], the
//!   every-variable-gets-a-gradient guard).
//! - [`config::BevFusionConfig`] (strict serde, presets, [`config::Modality`] and
//!   [`config::DetectionHead`] enums) and [`model::BevFusion`], which composes everything under
//!   BEVFusion's checkpoint keys (`encoders.lidar.*`, `encoders.camera.*`, `fuser.*`, `decoder.*`,
//!   `heads.object.*`, `heads.map.*`); [`model::save_weights`] / [`model::load_weights`] write and
//!   read safetensors, [`model::seeded_var_builder`] makes initial weights depend on a seed only.
//!
//! Key design decision: every trainable path is built from candle ops that really have a backward
//! pass, or from custom ops that bring their own. candle 0.11 silently drops gradients in its fused
//! LayerNorm, `softmax_last_dim` and `sdpa`, has no backward for bilinear upsampling and
//! kernel ≠ stride pooling, and its `scatter_add` backward fails for pillar → grid; so the heads use a
//! hand-written LayerNorm and the generic softmax, the scatter and LSS pooling use `index_add`, and
//! every module has a test asserting that *every* variable receives a non-zero gradient. For CPU
//! speed, every conv is one custom op (`im2col` + GEMM with its own GEMM + `col2im` backward,
//! [`nn::Conv2d`]), batch norm + ReLU is one fused custom op with its own backward
//! ([`nn::BatchNorm2d`]), every conv + BN pair is one op with one backward
//! ([`nn::Conv2d::forward_bn_t`]), and kernel = stride transposed convolutions run as a GEMM.
//!
//! Second design decision: every one of those fused CPU ops has a *generic twin* composed from candle
//! ops that have a kernel and a backward on every device, and [`calico_ops::use_fused`] picks one per
//! call (the fused kernel on the CPU in the default `fused` mode; the twin on a GPU and with
//! `CALICO_OPS=generic`). So a GPU runs exactly what `CALICO_OPS=generic` runs on the CPU, and the tests
//! (`tests/ops_generic.rs`, `tests/model_generic.rs`) compare every op, and the tiny training step, in
//! both modes: loss and every gradient. Index tables (pillar slots, frustum voxels, resampling corners)
//! are computed on the host from host-side batch data and uploaded; no op reads a device tensor back.
//!
//! # Example
//!
//! ```
//! use calico_models::config::BevFusionConfig;
//! use calico_models::lidar::LidarPoints;
//! use calico_models::model::{BevFusion, BevFusionInput, seeded_var_builder};
//! use candle_core::{DType, Device};
//! use candle_nn::VarMap;
//!
//! # fn main() -> calico_models::Result<()> {
//! let mut cfg = BevFusionConfig::tiny_lidar(2);
//! if let Some(l) = cfg.lidar.as_mut() {
//!     l.voxelize.x_range_m = [-12.8, 12.8];
//!     l.voxelize.y_range_m = [-12.8, 12.8];
//! }
//! let dev = Device::Cpu;
//! let vm = VarMap::new();
//! let model = BevFusion::new(&cfg, seeded_var_builder(&vm, 0, DType::F32, &dev))?;
//! // x, y, z (m, LiDAR frame), intensity, time lag (s).
//! let points: Vec<[f32; 5]> = (0..200).map(|i| [0.1 * i as f32 - 10.0, 2.0, -1.0, 0.5, 0.0]).collect();
//! let batch = [points.as_slice()];
//! let out = model.forward_t(&BevFusionInput { points: Some(LidarPoints::as_given(&batch)), images: None, camera_geometry: None }, &dev, false)?;
//! // 96-channel LiDAR BEV on 32×32 cells of 0.8 m, in the [B, C, X, Y] layout.
//! assert_eq!(out.lidar_bev.as_ref().map(|t| t.dims().to_vec()), Some(vec![1, 96, 32, 32]));
//! assert_eq!(model.head_grid().nx, 32);
//! # Ok(())
//! # }
//! ```
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod error;

pub mod camera;
pub mod config;
pub mod decoder;
pub mod fuser;
pub mod heads;
pub mod lidar;
pub mod model;
pub mod nn;

pub use error::{Error, Result};
