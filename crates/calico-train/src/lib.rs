//! Training runs for calico: run folders, atomic checkpoints that resume exactly, AdamW, schedules, metrics
//! logs and loss plots.
//!
//! # Overview
//! - [`RunDir`]: one run's folder: the resolved `config.toml`, `metrics.jsonl`, `checkpoints/`, plots.
//! - [`AdamW`] with [`AdamWConfig`]: decoupled weight decay, global-norm gradient clipping, and moments that
//!   are named tensors, so they can be saved.
//! - [`CosineSchedule`]: linear warm-up then cosine decay.
//! - [`save_checkpoint`] / [`LoadedCheckpoint`]: weights (`model.*`), optimizer moments (`optim.*`) and the
//!   [`RngState`] of the run's `ChaCha8Rng` in one safetensors file, written with [`write_atomic`].
//! - [`MetricsLog`]: an append-only JSON-lines log that drops lines past the checkpoint on resume.
//! - [`plot_series`]: loss curves as PNG.
//! - [`run_steps`] with [`StepPlan`]: the step loop every trainer shares (prefetching workers that deliver
//!   batches in step order, a [`StepRecord`] per step, `last` checkpoints at a cadence), [`backward_step`]
//!   (NaN guard, backward, AdamW), and the data order ([`epoch_order`], [`batch_rng`], [`derive_seed`]).
//! - [`config`]: strict TOML for any serde run config: [`config::from_toml_str`], [`config::load`],
//!   [`config::to_toml`] and dotted `key=value` overrides ([`config::with_overrides`]).
//!
//! A key design decision: resuming is exact, not approximate. Everything a step depends on (weights, both
//! AdamW moments, the step count that drives bias correction and the schedule, and the RNG's word position)
//! is in the checkpoint, and the optimizer visits variables in name order, so `k` steps, a stop, and `k` more
//! give the same weights as `2k` steps in one go (see `tests/resume.rs`).
//!
//! # Example
//! ```
//! use calico_train::CosineSchedule;
//! let schedule = CosineSchedule { warmup_steps: 10, warmup_ratio: 1.0 / 3.0, min_ratio: 1e-3 };
//! assert!((schedule.factor(0, 100) - 1.0 / 3.0).abs() < 1e-12);
//! assert!((schedule.factor(10, 100) - 1.0).abs() < 1e-12);
//! assert!((schedule.factor(100, 100) - 1e-3).abs() < 1e-12);
//! ```
//!
//! # Invariants
//! - Every file this crate writes is written atomically (temporary file, then rename).
//! - A non-finite gradient norm is an error ([`Error::NonFiniteLoss`]) before any weight changes.
//!
//! Sibling crates: calico-models builds the networks whose `VarMap`s this crate saves; calico-contrast
//! provides the losses; `cargo xtask pretrain` drives the loop.
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod atomic;
mod checkpoint;
pub mod config;
mod error;
mod optim;
mod order;
mod plot;
mod run;
mod steps;

pub use atomic::write_atomic;
pub use checkpoint::{CheckpointMeta, LoadedCheckpoint, RngState, save_checkpoint};
pub use error::{Error, Result};
pub use optim::{AdamW, AdamWConfig, CosineSchedule, StepStats, named_vars};
pub use order::{batch_rng, derive_seed, epoch_order, steps_per_epoch};
pub use plot::{Series, plot_series, plot_series_with_axes};
pub use run::{MetricsLog, RunDir, lock_run_folder};
pub use steps::{
    StepOutcome, StepPlan, StepRecord, backward_step, logged_losses, plot_logged_loss, run_steps,
};
