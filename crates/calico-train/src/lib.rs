//! Training runs for calico: run folders, atomic checkpoints that resume exactly, AdamW, schedules, metrics
//! logs and loss plots.
//!
//! # Overview
//! - [`RunDir`]: one run's folder: the resolved `config.toml`, `metrics.jsonl`, `checkpoints/`, plots.
//! - [`AdamW`] with [`AdamWConfig`]: decoupled weight decay, global-norm gradient clipping, and moments that
//!   are named tensors, so they can be saved.
//! - [`CosineSchedule`]: linear warm-up then cosine decay.
//! - [`save_checkpoint`] / [`LoadedCheckpoint`]: weights (`model.*`), optimizer moments (`optim.*`) and the
//!   [`RngState`] of the run's `ChaCha8Rng` in one safetensors file, written atomically (calico-io).
//! - [`MetricsLog`]: an append-only JSON-lines log that drops lines past the checkpoint on resume.
//! - [`plot_series`]: loss curves as PNG.
//! - TensorBoard event files in every run folder ([`STEP_EVENTS`], rebuilt from `metrics.jsonl` whenever the
//!   log is opened and appended to with it; [`OUTPUT_EVENTS`], pictures and evaluation metrics, written with
//!   [`write_output_events`]), so that `tensorboard --logdir runs/` follows training.
//! - [`run_steps`] with [`StepPlan`]: the step loop every trainer shares (prefetching workers that deliver
//!   batches in step order, a [`StepRecord`] per step, `last` checkpoints at a cadence), [`backward_step`]
//!   (NaN guard, backward, AdamW), and the data order ([`epoch_order`], [`batch_rng`], [`derive_seed`]).
//! - [`config`]: strict TOML for any serde run config: [`config::from_toml_str`], [`config::load`],
//!   [`config::to_toml`] and dotted `key=value` overrides ([`config::with_overrides`]); the named [`Preset`]s
//!   and the [`DeviceSpec`] every run config takes.
//! - The run lifecycle every trainer shares: [`OpenRun`] (create, lock, refuse or resume, write or check
//!   `config.toml`, write `summary.json`), [`RunOptions`] / [`Existing`], the [`Observer`] of progress, and
//!   [`Phase`]: one optimisation phase (a pre-training stage, a fine-tune) with its checkpoint metadata, exact
//!   restore, step loop, NaN stop naming the phase and its last good checkpoint, precise BN before the `final`
//!   checkpoint, loss plot and [`PhaseSummary`].
//! - Data parallel: [`RunOptions::group`] (a calico-dist [`Group`]) is the group a run trains in;
//!   [`backward_step`] averages the loss and the gradients over it ([`average_gradients`]: variables by name, in
//!   buckets of [`BUCKET_FLOATS`]), [`Phase`] broadcasts rank 0's weights ([`broadcast_vars`]), synchronises
//!   BatchNorm over the group while its steps run, and lets only rank 0 write.
//! - [`Exports`]: `<run>/encoders.json`, the pre-trained parts a run exports (prefix, checkpoint, config), so
//!   that a fine-tune or an export loads them through the checkpoint format alone.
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

mod checkpoint;
pub mod config;
mod device;
mod dist;
mod error;
mod events;
mod exports;
mod lifecycle;
mod optim;
mod order;
mod phase;
mod plot;
mod run;
mod steps;

pub use calico_dist::Group;
pub use checkpoint::{CheckpointMeta, LoadedCheckpoint, RngState, save_checkpoint};
pub use config::{Preset, RunConfig};
pub use device::DeviceSpec;
pub use dist::{BUCKET_FLOATS, average_gradients, broadcast_vars};
pub use error::{Error, Result};
pub use events::{OUTPUT_EVENTS, STEP_EVENTS, json_scalars, step_event, step_tag, write_output_events};
pub use exports::{EXPORTS_FILE, ExportedPart, Exports};
pub use lifecycle::{
    Existing, Observer, OpenRun, RunKind, RunOptions, Silent, check_output_folder, read_summary, resume,
};
pub use optim::{AdamW, AdamWConfig, CosineSchedule, StepStats, named_vars};
pub use order::{batch_rng, derive_seed, epoch_order, steps_per_epoch};
pub use phase::{Feed, NamedFault, Phase, PhaseOutcome, PhaseState, PhaseSummary, PhaseTag};
pub use plot::{Series, plot_series, plot_series_with_axes};
pub use run::{MetricsLog, RunDir, lock_run_folder};
pub use steps::{
    StepOutcome, StepPlan, StepRecord, backward_step, logged_losses, plot_logged_loss, run_steps,
};
