//! The end-to-end CALICO pre-training pipeline: semantic-pooling region ids, Point-Region Contrast of the LiDAR
//! encoder, Region-Aware Distillation of the camera encoder, and the baselines, as resumable runs.
//!
//! # Overview
//!
//! - [`PretrainConfig`]: one strict TOML config per run (presets [`PretrainConfig::tiny`], the CPU default, and
//!   [`PretrainConfig::nuscenes`], the paper's setup; dotted `key=value` overrides with
//!   [`PretrainConfig::with_overrides`]). [`Method`] picks the stages ([`Stage`]): `calico` = PRC then RAD,
//!   `prc`, `pointcontrast`, `plrc-grid`, `prc-bevdistill`, `simipu`.
//! - [`PretrainData`] opens a nuScenes or Waymo dataset (`data.format`, [`PretrainConfig::for_dataset`]) and
//!   its [`RegionCache`] (over [`PoolCache`], the one implementation of the cache `cargo xtask pool` writes,
//!   filled on demand); [`build_batch`] makes the typed [`Batch`] of a step: two views with independent BEV
//!   augmentations (PRC) or one transformation T3 (RAD) applied to the points, the sampled points and their
//!   region ids, and for camera stages the images warped by their augmentation ([`warp_image`](calico_images::warp_image)) with the
//!   [`calico_models::camera::CameraGeometry`] that carries both the image and the BEV augmentation matrices.
//! - [`run`] / [`resume`]: the run folder (`config.toml`, one folder per stage with `metrics.jsonl`,
//!   `loss.png`, `checkpoints/{last,final}.safetensors` and TensorBoard event files, and in a camera stage
//!   started from ImageNet weights (`camera.backbone_init`) the [`INIT_RECORD`] of what was loaded, plus
//!   `losses.png`, its event file and `summary.json`), reporting progress to an [`Observer`]. The built-in world
//!   is written by `calico_sim::ensure_world` (xtask calls it).
//!
//! A key design decision: a batch is a pure function of `(seed, stage, epoch, batch index)`. The keyframe
//! order of an epoch, every augmentation and every point sample come from ChaCha8 generators keyed by those
//! numbers, so worker threads can build batches ahead of the compute in any order and any number, and a run
//! stopped after `k` steps and resumed from its checkpoint (weights, AdamW moments and step, and the data
//! generator's position, which is checked) computes exactly the weights of an uninterrupted run.
//!
//! # Example
//!
//! ```
//! use calico_pretrain::{Method, PretrainConfig, RunConfig, Stage};
//! use std::path::Path;
//!
//! let cfg = PretrainConfig::tiny().with_overrides(&["method=prc-bevdistill", "rad.epochs=3", "loss.rad_tau=0.2"])?;
//! assert_eq!(cfg.method, Method::PrcBevDistill);
//! assert_eq!(cfg.method.stages(), vec![Stage::Prc, Stage::BevDistill]);
//! assert_eq!(cfg.stage(Stage::BevDistill).epochs, 3);
//! // The resolved config round-trips through TOML, and unknown keys are refused.
//! let text = cfg.to_toml()?;
//! assert_eq!(PretrainConfig::from_toml_str(&text, Path::new("run/config.toml"))?, cfg);
//! assert!(PretrainConfig::from_toml_str(&format!("{text}\nepochz = 3\n"), Path::new("x")).is_err());
//! # Ok::<(), calico_pretrain::Error>(())
//! ```
//!
//! # Invariants
//!
//! - Same config (seed included) and thread counts: bit-identical weights, with or without a stop and resume.
//! - Checkpoints, caches, configs and the synthetic world are written atomically; nothing is written outside
//!   the run folder, the region cache and the dataset folder being created.
//! - A non-finite loss or gradient stops the run with [`calico_train::Error::NonFiniteLoss`] (in [`Error::Train`]) before any weight changes; the
//!   last good checkpoint stays.
//!
//! Sibling crates: calico-models (encoders), calico-contrast (losses, sampler, heads), calico-cluster
//! (pooling), calico-data (reader), calico-sim (the synthetic world), calico-train (run plumbing).
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod config;
mod data;
mod error;
mod ops;
mod pipeline;
mod pool_job;
mod regions;
mod stages;
mod train;

pub use calico_train::{DeviceSpec, Existing, Observer, PhaseOutcome, Preset, RunConfig, RunOptions, Silent};
pub use config::{DataConfig, HeadConfig, Method, PretrainConfig, Stage, StageConfig};
pub use data::{
    Batch, CameraImages, Keyframe, PretrainData, RegionIds, SceneItem, View, batch_rng, build_batch,
    epoch_order, steps_per_epoch,
};
pub use error::{Error, Result};
pub use pipeline::{RunSummary, resume, run};
pub use pool_job::{
    JobPlace, KeyframePooling, PoolJob, PoolManifest, Recompute, Shard, bev_picture_png, pool_keyframes,
};
pub use regions::{CACHE_FORMAT, PoolCache, PoolReport, RegionCache, default_pooling, fnv1a64, pool_stored};
pub use train::{INIT_RECORD, LossTerms, StageFields, StageSummary, StepRecord};

/// Threads candle's CPU kernels (and rayon) use: `RAYON_NUM_THREADS` when set, else every available core.
pub fn compute_threads() -> usize {
    candle_core::utils::get_num_threads()
}
