//! One pre-training stage on calico-train's [`Phase`]: the stage's model, its optimizer step and loss terms,
//! and precise BN before the `final` checkpoint.

use std::path::Path;

use calico_train::{
    AdamW, Feed, Observer, Phase, PhaseOutcome, PhaseState, PhaseTag, RngState, RunOptions, StepOutcome,
};
use candle_core::Device;
use serde::Serialize;

use crate::config::{PretrainConfig, Stage};
use crate::data::{Batch, PretrainData, batch_rng, build_shard, steps_per_epoch};
use crate::error::{Error, Result};
use crate::stages::StageModel;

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

/// What a stage did.
pub type StageSummary = calico_train::PhaseSummary;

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
pub(crate) fn run_stage(args: StageArgs, observer: &mut dyn Observer<StageFields>) -> Result<StageSummary> {
    let StageArgs {
        cfg,
        stage,
        data,
        run_root,
        device,
        teacher,
        options,
    } = args;
    let scfg = cfg.stage(stage);
    let per_epoch = steps_per_epoch(data.len(), scfg.batch_size)?;
    let full = per_epoch * scfg.epochs as u64;
    let total = scfg.max_steps.map_or(full, |m| m.min(full));
    let rng_at = |epoch: u64, index: u64| RngState::of(&batch_rng(cfg.seed, stage, epoch, index));
    let tag = PhaseTag {
        key: "stage",
        name: stage.name().to_string(),
    };
    let group = &options.group;
    let shard = group.shard(scfg.batch_size).map_err(calico_train::Error::from)?;
    let phase = Phase::new(
        &run_root.join(stage.name()),
        tag,
        per_epoch,
        total,
        &rng_at,
        group,
    )?;
    if phase.state() == PhaseState::Done {
        return Ok(phase.summary(PhaseOutcome::AlreadyDone, total..total, 0.0, scfg.batch_size)?);
    }
    let model = StageModel::new(cfg, stage, device, teacher)?;
    let mut opt = AdamW::new(model.varmap(), scfg.optim.clone())?;
    let start = match phase.state() {
        PhaseState::Partial => phase.restore(model.varmap(), &mut opt, device)?,
        PhaseState::Fresh | PhaseState::Done => {
            record_backbone_init(&model, phase.dir().path(), group.is_writer(), observer)?;
            0
        }
    };
    observer.phase_started(stage.name(), start, total);
    let stop = options.stop_at_step.map_or(total, |s| s.clamp(start, total));
    let feed = Feed {
        workers: cfg.data.workers,
        prefetch_batches: cfg.data.prefetch_batches,
        checkpoint_every_steps: scfg.checkpoint_every_steps,
    };
    let wall_s = phase.train(
        start..stop,
        feed,
        model.varmap(),
        &mut opt,
        |step| build_shard(data, cfg, stage, step, shard.clone()),
        |opt, step, batch| train_step(cfg, stage, &model, opt, batch, step, total, options),
        |rec| observer.step(rec),
    )?;
    let name = stage.name();
    phase.plot_loss(name, &format!("{name} loss"))?;
    let outcome = if stop == total {
        phase.finish(model.varmap(), &opt, || {
            if scfg.precise_bn_batches > 0 {
                observer.message(&format!(
                    "{name}: precise BN on {} batches",
                    scfg.precise_bn_batches
                ));
                recalibrate_bn(
                    cfg,
                    stage,
                    data,
                    &model,
                    phase.precise_bn_steps(scfg.precise_bn_batches),
                    shard.clone(),
                )?;
            }
            Ok::<(), Error>(())
        })?;
        PhaseOutcome::Finished
    } else {
        PhaseOutcome::Stopped
    };
    let s = phase.summary(outcome, start..stop, wall_s, scfg.batch_size)?;
    observer.phase_finished(&s);
    Ok(s)
}

/// The file in a stage folder that records the image-backbone weights the stage started from.
pub const INIT_RECORD: &str = "init.json";

/// Loads `camera.backbone_init` into a fresh stage's camera encoder (stages with a camera branch: RAD, SimIPU,
/// BEVDistill) and records what was loaded in `<stage>/init.json` (rank 0 writes it; every rank loads).
fn record_backbone_init(
    model: &StageModel,
    stage_dir: &Path,
    writer: bool,
    observer: &mut dyn Observer<StageFields>,
) -> Result<()> {
    let Some(report) = model.load_backbone_init()? else {
        return Ok(());
    };
    observer.message(&format!(
        "init: {} tensors ({} values) of the camera backbone from {} ({:?})",
        report.loaded,
        report.elements,
        report.path.display(),
        report.source
    ));
    if writer {
        let path = stage_dir.join(INIT_RECORD);
        let json = serde_json::to_string_pretty(&report)
            .map_err(|e| Error::InvalidArgument(format!("backbone init report as JSON: {e}")))?;
        calico_io::write_atomic(&path, json.as_bytes())?;
    }
    Ok(())
}

/// Precise BN at the end of a stage: the batches of `steps` through the stage's training-mode forward, under
/// [`calico_models::nn::recalibrate_batch_norm`]; the frozen teacher runs in evaluation mode and is untouched.
fn recalibrate_bn(
    cfg: &PretrainConfig,
    stage: Stage,
    data: &PretrainData,
    model: &StageModel,
    steps: std::ops::Range<u64>,
    shard: std::ops::Range<usize>,
) -> Result<()> {
    let n = (steps.end - steps.start) as usize;
    calico_models::nn::recalibrate_batch_norm(n, |k| -> Result<()> {
        let batch = build_shard(data, cfg, stage, steps.start + k as u64, shard.clone())?;
        model.loss(&batch)?;
        Ok(())
    })
}

#[allow(clippy::too_many_arguments)]
fn train_step(
    cfg: &PretrainConfig,
    stage: Stage,
    model: &StageModel,
    opt: &mut AdamW,
    batch: &Batch,
    step: u64,
    total: u64,
    options: &RunOptions,
) -> Result<StepOutcome<StageFields>> {
    let (loss, terms) = model.loss(batch)?;
    let loss = options.poison(step, loss)?;
    let scfg = cfg.stage(stage);
    let lr = scfg.optim.lr * scfg.schedule.factor(step, total);
    let (value, stats) = calico_train::backward_step(opt, &loss, lr, step, &options.group)?;
    Ok(StepOutcome {
        epoch: batch.epoch,
        loss: value,
        stats,
        keyframes: scfg.batch_size,
        extra: StageFields {
            stage: stage.name(),
            terms,
        },
    })
}
