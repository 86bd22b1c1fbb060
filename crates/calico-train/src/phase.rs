//! One optimisation phase of a run (a pre-training stage, a fine-tune), the same for every trainer: where it
//! stands on disk, the checkpoint metadata that lets it resume exactly, the restore, the step loop with its
//! `last` checkpoints and NaN stop, precise BN and the `final` checkpoint, the loss plot and the summary.
//!
//! ```text
//! <phase>/metrics.jsonl                one line per step (across resumes, never a step twice)
//! <phase>/checkpoints/last.safetensors the newest good state (weights, AdamW moments, data position)
//! <phase>/checkpoints/final.safetensors written once, after precise BN: the phase is done
//! <phase>/loss.png                     every logged step
//! <phase>/events.out.tfevents.calico.* TensorBoard: the steps, and loss.png (see calico-train's events)
//! ```

use std::ops::Range;
use std::path::PathBuf;
use std::time::Instant;

use candle_core::Device;
use candle_nn::VarMap;
use serde::Serialize;

use crate::checkpoint::{CheckpointMeta, LoadedCheckpoint, RngState, save_checkpoint};
use crate::error::{Error, Result};
use crate::events::write_output_events;
use crate::optim::AdamW;
use crate::run::RunDir;
use crate::steps::{StepOutcome, StepPlan, StepRecord, logged_losses, plot_logged_loss, run_steps};

/// What a phase's checkpoints are tagged with: `key` names the kind (`stage`, `task`), `name` the phase
/// (`prc`, `det`). A resume refuses a checkpoint of another phase.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PhaseTag {
    /// The metadata key (`stage` for pre-training, `task` for fine-tuning).
    pub key: &'static str,
    /// The phase's name (its folder name for a pre-training stage).
    pub name: String,
}

/// Where a phase stands on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PhaseState {
    /// No checkpoint: start at step 0.
    Fresh,
    /// A `last` checkpoint and no `final`: resume from it.
    Partial,
    /// A `final` checkpoint: nothing to train.
    Done,
}

/// How a phase ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum PhaseOutcome {
    /// All steps done; `final.safetensors` written.
    Finished,
    /// Found finished in the run folder (resume); nothing ran.
    AlreadyDone,
    /// Stopped early on request (`stop_at_step`); `last.safetensors` holds the state.
    Stopped,
}

/// What a phase did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseSummary {
    /// The phase's name (a pre-training stage's folder name, a fine-tune's task).
    #[serde(rename = "stage")]
    pub name: String,
    /// How it ended.
    pub outcome: PhaseOutcome,
    /// The phase folder.
    pub dir: PathBuf,
    /// The checkpoint to use (`final` when finished, else `last`).
    pub checkpoint: PathBuf,
    /// Step the phase started from (> 0 after a resume).
    pub start_step: u64,
    /// Steps completed at the end.
    pub end_step: u64,
    /// Steps of the whole phase.
    pub total_steps: u64,
    /// Wall time of this invocation's steps, seconds.
    pub wall_s: f64,
    /// Keyframes per second over this invocation (steps x batch / wall).
    pub frames_per_s: f64,
    /// First logged loss of the phase (from the metrics log, so it survives resumes).
    pub first_loss: Option<f64>,
    /// Last logged loss.
    pub last_loss: Option<f64>,
}

/// How the steps of a phase are fed and checkpointed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Feed {
    /// Data worker threads.
    pub workers: usize,
    /// Batches each worker builds ahead.
    pub prefetch_batches: usize,
    /// A `last` checkpoint after every this many completed steps (and always at the stop).
    pub checkpoint_every_steps: u64,
}

/// One phase: its folder, step counts and tag, and the data position of every step.
pub struct Phase<'a> {
    dir: RunDir,
    group: calico_dist::Group,
    tag: PhaseTag,
    per_epoch: u64,
    total: u64,
    rng_at: &'a (dyn Fn(u64, u64) -> RngState + Sync),
}

impl std::fmt::Debug for Phase<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Phase")
            .field("dir", &self.dir)
            .field("tag", &self.tag)
            .field("per_epoch", &self.per_epoch)
            .field("total", &self.total)
            .finish_non_exhaustive()
    }
}

impl<'a> Phase<'a> {
    /// The phase in `dir` (created by rank 0 of `group`), of `total` steps in epochs of `per_epoch`;
    /// `rng_at(epoch, index)` is the generator position of batch `index` of `epoch` (what checkpoints store and
    /// resumes check). Every rank of `group` trains it; only rank 0 writes its folder.
    pub fn new(
        dir: &std::path::Path,
        tag: PhaseTag,
        per_epoch: u64,
        total: u64,
        rng_at: &'a (dyn Fn(u64, u64) -> RngState + Sync),
        group: &calico_dist::Group,
    ) -> Result<Self> {
        if per_epoch == 0 {
            return Err(Error::InvalidArgument(format!(
                "phase {}: an epoch needs at least one step",
                tag.name
            )));
        }
        Ok(Phase {
            dir: if group.is_writer() {
                RunDir::create(dir)?
            } else {
                RunDir::at(dir)
            },
            group: group.clone(),
            tag,
            per_epoch,
            total,
            rng_at,
        })
    }

    /// The phase folder.
    pub fn dir(&self) -> &RunDir {
        &self.dir
    }

    /// Steps of the whole phase.
    pub fn total_steps(&self) -> u64 {
        self.total
    }

    /// `checkpoints/last.safetensors`.
    pub fn last_path(&self) -> PathBuf {
        self.dir.checkpoint_path("last")
    }

    /// `checkpoints/final.safetensors`.
    pub fn final_path(&self) -> PathBuf {
        self.dir.checkpoint_path("final")
    }

    /// Where the phase stands on disk.
    pub fn state(&self) -> PhaseState {
        if self.final_path().exists() {
            PhaseState::Done
        } else if self.last_path().exists() {
            PhaseState::Partial
        } else {
            PhaseState::Fresh
        }
    }

    /// The metadata of a checkpoint after `step` steps at loss `loss`.
    pub fn meta(&self, step: u64, loss: f64) -> CheckpointMeta {
        let (epoch, index) = (step / self.per_epoch, step % self.per_epoch);
        CheckpointMeta {
            step,
            epoch,
            rng: (self.rng_at)(epoch, index),
            extra: serde_json::json!({self.tag.key: self.tag.name, "total_steps": self.total, "loss": loss}),
        }
    }

    /// Restores weights, optimizer and data position from `last` (refusing a checkpoint of another phase or
    /// of another data order); returns the step to continue from.
    pub fn restore(&self, varmap: &VarMap, opt: &mut AdamW, device: &Device) -> Result<u64> {
        let path = self.last_path();
        let ckpt = LoadedCheckpoint::read(&path, device)?;
        let tagged = ckpt.meta.extra.get(self.tag.key).and_then(|v| v.as_str());
        if tagged != Some(self.tag.name.as_str()) {
            return Err(Error::BadCheckpoint {
                path,
                reason: format!(
                    "checkpoint is of {} `{}`, expected `{}`",
                    self.tag.key,
                    tagged.unwrap_or_default(),
                    self.tag.name
                ),
            });
        }
        let step = ckpt.resume_step(self.total, |step| self.meta(step, 0.0).rng)?;
        ckpt.restore_model(varmap)?;
        ckpt.restore_optimizer(opt)?;
        Ok(step)
    }

    /// Runs steps `start..stop` on calico-train's step loop: `build(step)` makes a batch on the data workers,
    /// `step` trains on it, every record goes to `metrics.jsonl` and `observe`, and `last` is saved at the
    /// feed's cadence and at `stop`. A non-finite loss stops the run with an [`Error::NonFiniteLoss`] that
    /// names this phase and its last good checkpoint (no NaN state is ever saved). In a data-parallel group
    /// rank 0's weights are broadcast first, batch statistics are synchronised over the group while the steps
    /// run (`calico_dist::sync`), and only rank 0 writes the log and the checkpoints. Returns the wall time.
    #[allow(clippy::too_many_arguments)]
    pub fn train<B, T, E>(
        &self,
        steps: Range<u64>,
        feed: Feed,
        varmap: &VarMap,
        opt: &mut AdamW,
        build: impl Fn(u64) -> std::result::Result<B, E> + Sync,
        mut step: impl FnMut(&mut AdamW, u64, &B) -> std::result::Result<StepOutcome<T>, E>,
        observe: impl FnMut(&StepRecord<T>),
    ) -> std::result::Result<f64, E>
    where
        B: Send,
        T: Serialize,
        E: Send + From<Error> + NamedFault,
    {
        let writer = self.group.is_writer();
        let mut log = match writer {
            true => Some(self.dir.metrics_log(Some(steps.start))?),
            false => None,
        };
        crate::dist::broadcast_vars(&self.group, varmap)?;
        let _sync = calico_dist::sync::install(&self.group);
        let plan = StepPlan {
            start: steps.start,
            stop: steps.end,
            total: self.total,
            workers: feed.workers,
            prefetch_batches: feed.prefetch_batches,
            checkpoint_every_steps: feed.checkpoint_every_steps,
            device: varmap
                .all_vars()
                .first()
                .map_or(candle_core::DeviceLocation::Cpu, |v| v.device().location()),
        };
        let last = self.last_path();
        let t0 = Instant::now();
        run_steps(
            &plan,
            opt,
            log.as_mut(),
            build,
            |opt, s, batch| {
                let before = self.group.collective_s();
                let mut out = step(opt, s, batch).map_err(|e| self.name_fault(e, &last))?;
                out.stats.comm_s = self.group.collective_s() - before;
                Ok(out)
            },
            observe,
            |opt, done, loss| match writer {
                true => Ok(save_checkpoint(&last, varmap, Some(opt), &self.meta(done, loss))?),
                false => Ok(()),
            },
        )?;
        Ok(t0.elapsed().as_secs_f64())
    }

    /// Puts the phase's name and last good checkpoint into a non-finite-loss error.
    fn name_fault<E: NamedFault>(&self, e: E, last: &std::path::Path) -> E {
        e.with_phase(&self.tag.name, last.exists().then(|| last.to_path_buf()))
    }

    /// The steps whose batches precise BN forwards: the `batches` after the last training step (pure
    /// functions of the config and the data, like every training batch).
    pub fn precise_bn_steps(&self, batches: usize) -> Range<u64> {
        self.total..self.total + batches as u64
    }

    /// Ends a phase whose steps are all done: `recalibrate` (precise BN, or nothing; with batch statistics
    /// synchronised over the group) runs first, then rank 0 writes the `final` checkpoint and every rank waits
    /// for it (a later phase may read it). A run interrupted in between redoes both from `last` on resume.
    pub fn finish<E: From<Error>>(
        &self,
        varmap: &VarMap,
        opt: &AdamW,
        recalibrate: impl FnOnce() -> std::result::Result<(), E>,
    ) -> std::result::Result<(), E> {
        {
            let _sync = calico_dist::sync::install(&self.group);
            recalibrate()?;
        }
        if self.group.is_writer() {
            save_checkpoint(
                &self.final_path(),
                varmap,
                Some(opt),
                &self.meta(self.total, f64::NAN),
            )?;
        }
        self.group.barrier().map_err(Error::from)?;
        Ok(())
    }

    /// `loss.png`: every logged step of the phase (across resumes) as one series; and the phase's output
    /// events ([`crate::OUTPUT_EVENTS`]) with the picture, at the last logged step.
    pub fn plot_loss(&self, title: &str, series_name: &str) -> Result<()> {
        if !self.group.is_writer() {
            return Ok(());
        }
        plot_logged_loss(&self.dir, title, series_name)?;
        let step = logged_losses(&self.dir.metrics_path())?
            .last()
            .map_or(0, |p| p.0 as u64);
        write_output_events(self.dir.path(), step, &[], &["loss"])
    }

    /// The summary of an invocation that ran steps `start..end` in `wall_s` seconds with `batch` keyframes a
    /// step.
    pub fn summary(
        &self,
        outcome: PhaseOutcome,
        steps: Range<u64>,
        wall_s: f64,
        batch: usize,
    ) -> Result<PhaseSummary> {
        let losses = logged_losses(&self.dir.metrics_path())?;
        let frames = (steps.end - steps.start) as f64 * batch as f64;
        let checkpoint = match outcome {
            PhaseOutcome::Stopped => self.last_path(),
            PhaseOutcome::Finished | PhaseOutcome::AlreadyDone => self.final_path(),
        };
        Ok(PhaseSummary {
            name: self.tag.name.clone(),
            outcome,
            dir: self.dir.path().to_path_buf(),
            checkpoint,
            start_step: steps.start,
            end_step: steps.end,
            total_steps: self.total,
            wall_s,
            frames_per_s: if wall_s > 0.0 { frames / wall_s } else { 0.0 },
            first_loss: losses.first().map(|p| p.1),
            last_loss: losses.last().map(|p| p.1),
        })
    }
}

/// An error type that can carry calico-train's [`Error`], so that a non-finite loss can have its phase and
/// last good checkpoint named in it.
pub trait NamedFault: Sized {
    /// The calico-train error inside `self`, if it is one.
    fn train_error_mut(&mut self) -> Option<&mut Error>;

    /// `self` with `phase` and `checkpoint` filled in, if it is a non-finite loss; unchanged otherwise.
    fn with_phase(mut self, phase: &str, checkpoint: Option<PathBuf>) -> Self {
        if let Some(Error::NonFiniteLoss {
            phase: p,
            checkpoint: c,
            ..
        }) = self.train_error_mut()
        {
            *p = Some(phase.to_string());
            *c = checkpoint;
        }
        self
    }
}

impl NamedFault for Error {
    fn train_error_mut(&mut self) -> Option<&mut Error> {
        Some(self)
    }
}
