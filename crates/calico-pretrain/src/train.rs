//! The stage loop: resume, prefetching data workers, the optimizer step, metrics, checkpoints, the NaN guard.

use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_train::{
    AdamW, CheckpointMeta, LoadedCheckpoint, RngState, RunDir, StepOutcome, StepPlan, save_checkpoint,
};
use candle_core::Device;
use serde::Serialize;

use crate::config::{PretrainConfig, Stage};
use crate::data::{Batch, PretrainData, batch_rng, build_batch, steps_per_epoch};
use crate::error::{Error, Result};
use crate::stages::StageModel;

/// What the caller wants besides the config.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Continue the run found in the folder (its checkpoints) instead of refusing an existing folder.
    pub resume: bool,
    /// Stop (with a checkpoint) as soon as a stage has completed this many steps in total; the schedule still
    /// spans the whole stage, so a later resume continues exactly.
    pub stop_at_step: Option<u64>,
    /// Testing aid for the NaN guard: the loss of this 0-based step of every stage is replaced by NaN.
    pub inject_nan_at_step: Option<u64>,
}

/// The separate terms of a composite loss (logged, not trained on separately).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct LossTerms {
    /// PLRC of the PRC stage (docs/method.md §4.3).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plrc: Option<f64>,
    /// RAPC of the PRC stage (docs/method.md §4.4).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rapc: Option<f64>,
}

/// The pre-training fields of a `metrics.jsonl` line (besides the common ones of [`calico_train::StepRecord`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StageFields {
    /// Stage folder name.
    pub stage: &'static str,
    /// Terms of the loss, where it has several.
    #[serde(flatten)]
    pub terms: LossTerms,
}

/// One line of a stage's `metrics.jsonl`.
pub type StepRecord = calico_train::StepRecord<StageFields>;

/// How a stage ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum StageOutcome {
    /// All steps done; `final.safetensors` written.
    Finished,
    /// Found finished in the run folder (resume); nothing ran.
    AlreadyDone,
    /// Stopped early on request (`stop_at_step`); `last.safetensors` holds the state.
    Stopped,
}

/// What a stage did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageSummary {
    /// Stage folder name.
    pub stage: &'static str,
    /// How it ended.
    pub outcome: StageOutcome,
    /// The stage folder.
    pub dir: PathBuf,
    /// The checkpoint to use (`final` when finished, else `last`).
    pub checkpoint: PathBuf,
    /// Step the stage started from (> 0 after a resume).
    pub start_step: u64,
    /// Steps completed at the end.
    pub end_step: u64,
    /// Steps of the whole stage.
    pub total_steps: u64,
    /// Wall time of this invocation of the stage, seconds.
    pub wall_s: f64,
    /// Keyframes per second over this invocation (steps x batch / wall).
    pub frames_per_s: f64,
    /// First logged loss of the stage (from the metrics log, so it survives resumes).
    pub first_loss: Option<f64>,
    /// Last logged loss.
    pub last_loss: Option<f64>,
}

/// Progress reports from the library; `cargo xtask pretrain` draws progress bars from them.
pub trait Observer {
    /// A stage starts (or resumes) at `start_step` of `total_steps`.
    fn stage_started(&mut self, _stage: Stage, _start_step: u64, _total_steps: u64) {}
    /// One optimizer step finished.
    fn step(&mut self, _record: &StepRecord) {}
    /// A stage ended.
    fn stage_finished(&mut self, _summary: &StageSummary) {}
    /// A line of information (pooling, world generation, ...).
    fn message(&mut self, _text: &str) {}
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct Silent;

impl Observer for Silent {}

struct Ctx<'a> {
    cfg: &'a PretrainConfig,
    stage: Stage,
    data: &'a PretrainData,
    dir: RunDir,
    per_epoch: u64,
    total: u64,
}

impl Ctx<'_> {
    fn meta(&self, step: u64, loss: f64) -> CheckpointMeta {
        let rng = batch_rng(
            self.cfg.seed,
            self.stage,
            step / self.per_epoch,
            step % self.per_epoch,
        );
        CheckpointMeta {
            step,
            epoch: step / self.per_epoch,
            rng: RngState::of(&rng),
            extra: serde_json::json!({"stage": self.stage.name(), "total_steps": self.total, "loss": loss}),
        }
    }
}

/// What [`run_stage`] needs to know.
pub(crate) struct StageArgs<'a> {
    pub(crate) cfg: &'a PretrainConfig,
    pub(crate) stage: Stage,
    pub(crate) data: &'a PretrainData,
    pub(crate) run_root: &'a Path,
    pub(crate) device: &'a Device,
    /// The LiDAR stage's checkpoint (distillation stages).
    pub(crate) teacher: Option<&'a Path>,
    pub(crate) options: &'a RunOptions,
}

/// Runs (or resumes, or skips when finished) one stage.
pub(crate) fn run_stage(args: StageArgs, observer: &mut dyn Observer) -> Result<StageSummary> {
    let StageArgs {
        cfg,
        stage,
        data,
        run_root,
        device,
        teacher,
        options,
    } = args;
    let dir = RunDir::create(&run_root.join(stage.name()))?;
    let scfg = cfg.stage(stage);
    let per_epoch = steps_per_epoch(data.len(), scfg.batch_size)?;
    let full = per_epoch * scfg.epochs as u64;
    let total = scfg.max_steps.map_or(full, |m| m.min(full));
    let ctx = Ctx {
        cfg,
        stage,
        data,
        dir,
        per_epoch,
        total,
    };
    let (last, fin) = (ctx.dir.checkpoint_path("last"), ctx.dir.checkpoint_path("final"));
    if fin.exists() {
        return summary(&ctx, StageOutcome::AlreadyDone, fin, total, total, 0.0);
    }
    let model = StageModel::new(cfg, stage, device, teacher)?;
    let mut opt = AdamW::new(model.varmap(), scfg.optim.clone())?;
    let start = if last.exists() {
        restore(&ctx, &last, &model, &mut opt)?
    } else {
        0
    };
    let mut log = ctx.dir.metrics_log(Some(start))?;
    observer.stage_started(stage, start, total);
    let stop = options.stop_at_step.map_or(total, |s| s.clamp(start, total));
    let plan = StepPlan {
        start,
        stop,
        total,
        workers: cfg.data.workers,
        prefetch_batches: cfg.data.prefetch_batches,
        checkpoint_every_steps: scfg.checkpoint_every_steps,
    };
    let t0 = Instant::now();
    calico_train::run_steps(
        &plan,
        &mut opt,
        &mut log,
        |step| build_batch(ctx.data, ctx.cfg, ctx.stage, step),
        |opt, step, batch| train_step(&ctx, &model, opt, batch, step, options, &last),
        |rec| observer.step(rec),
        |opt, done, loss| {
            Ok(save_checkpoint(
                &last,
                model.varmap(),
                Some(opt),
                &ctx.meta(done, loss),
            )?)
        },
    )?;
    let wall_s = t0.elapsed().as_secs_f64();
    plot_stage(&ctx)?;
    let outcome = if stop == total {
        if scfg.precise_bn_batches > 0 {
            observer.message(&format!(
                "{}: precise BN on {} batches",
                stage.name(),
                scfg.precise_bn_batches
            ));
            recalibrate_bn(&ctx, &model)?;
        }
        let meta = ctx.meta(total, f64::NAN);
        save_checkpoint(&fin, model.varmap(), Some(&opt), &meta)?;
        StageOutcome::Finished
    } else {
        StageOutcome::Stopped
    };
    let ckpt = if outcome == StageOutcome::Finished {
        fin
    } else {
        last
    };
    let s = summary(&ctx, outcome, ckpt, start, stop, wall_s)?;
    observer.stage_finished(&s);
    Ok(s)
}

/// Precise BN at the end of a stage: the batches of steps `total..total + precise_bn_batches` (pure functions
/// of the config and the data) through the stage's training-mode forward, under
/// [`calico_models::nn::recalibrate_batch_norm`]; the frozen teacher runs in evaluation mode and is untouched.
/// A run interrupted here redoes it from `last` on resume.
fn recalibrate_bn(ctx: &Ctx, model: &StageModel) -> Result<()> {
    let n = ctx.cfg.stage(ctx.stage).precise_bn_batches;
    calico_models::nn::recalibrate_batch_norm(n, |k| -> Result<()> {
        let batch = build_batch(ctx.data, ctx.cfg, ctx.stage, ctx.total + k as u64)?;
        model.loss(&batch)?;
        Ok(())
    })
}

/// Restores weights, optimizer and position from `last`; returns the step to continue from.
fn restore(ctx: &Ctx, last: &Path, model: &StageModel, opt: &mut AdamW) -> Result<u64> {
    let device = model
        .varmap()
        .all_vars()
        .first()
        .map(|v| v.device().clone())
        .unwrap_or(Device::Cpu);
    let ckpt = LoadedCheckpoint::read(last, &device)?;
    let bad = |reason: String| Error::Run {
        path: last.to_path_buf(),
        reason,
    };
    let stage = ckpt
        .meta
        .extra
        .get("stage")
        .and_then(|v| v.as_str())
        .unwrap_or_default();
    if stage != ctx.stage.name() {
        return Err(bad(format!(
            "checkpoint is of stage `{stage}`, expected `{}`",
            ctx.stage.name()
        )));
    }
    let step = ckpt.resume_step(ctx.total, |step| ctx.meta(step, 0.0).rng)?;
    ckpt.restore_model(model.varmap())?;
    ckpt.restore_optimizer(opt)?;
    Ok(step)
}

fn train_step(
    ctx: &Ctx,
    model: &StageModel,
    opt: &mut AdamW,
    batch: &Batch,
    step: u64,
    options: &RunOptions,
    last: &Path,
) -> Result<StepOutcome<StageFields>> {
    let (mut loss, terms) = model.loss(batch)?;
    if options.inject_nan_at_step == Some(step) {
        loss = (loss * f64::NAN)?;
    }
    let scfg = ctx.cfg.stage(ctx.stage);
    let lr = scfg.optim.lr * scfg.schedule.factor(step, ctx.total);
    let (value, stats) = calico_train::backward_step(opt, &loss, lr, step).map_err(|e| match e {
        calico_train::Error::NonFiniteLoss { step, value } => Error::NonFiniteLoss {
            stage: ctx.stage.name().to_string(),
            step,
            value,
            checkpoint: last.exists().then(|| last.to_path_buf()),
        },
        other => other.into(),
    })?;
    Ok(StepOutcome {
        epoch: batch.epoch,
        loss: value,
        stats,
        keyframes: batch.scenes.len(),
        extra: StageFields {
            stage: ctx.stage.name(),
            terms,
        },
    })
}

/// The stage's loss curve (all logged steps, across resumes) as `loss.png`.
fn plot_stage(ctx: &Ctx) -> Result<()> {
    let name = ctx.stage.name();
    Ok(calico_train::plot_logged_loss(
        &ctx.dir,
        name,
        &format!("{name} loss"),
    )?)
}

fn summary(
    ctx: &Ctx,
    outcome: StageOutcome,
    checkpoint: PathBuf,
    start: u64,
    end: u64,
    wall_s: f64,
) -> Result<StageSummary> {
    let losses = calico_train::logged_losses(&ctx.dir.metrics_path())?;
    let frames = (end - start) as f64 * ctx.cfg.stage(ctx.stage).batch_size as f64;
    Ok(StageSummary {
        stage: ctx.stage.name(),
        outcome,
        dir: ctx.dir.path().to_path_buf(),
        checkpoint,
        start_step: start,
        end_step: end,
        total_steps: ctx.total,
        wall_s,
        frames_per_s: if wall_s > 0.0 { frames / wall_s } else { 0.0 },
        first_loss: losses.first().map(|p| p.1),
        last_loss: losses.last().map(|p| p.1),
    })
}
