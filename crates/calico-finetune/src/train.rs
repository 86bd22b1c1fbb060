//! The fine-tune run: the run folder, prefetching data workers, the optimizer step, metrics, checkpoints with
//! exact resume, the NaN guard, the loss plot, and the evaluation at the end.

use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_models::model::BevFusionTargets;
use calico_train::{
    AdamW, CheckpointMeta, LoadedCheckpoint, RngState, RunDir, StepOutcome, StepPlan, save_checkpoint,
};
use candle_core::Tensor;
use serde::Serialize;

use crate::config::FinetuneConfig;
use crate::data::{FinetuneData, TrainBatch, batch_rng, build_batch, schedule_steps};
use crate::error::{Error, Result, io_err};
use crate::model::{InitReport, Network, load_init};
use crate::predict::{EvalOutcome, FinetunedModel};

/// What the caller wants besides the config.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Continue the run found in the folder instead of refusing an existing folder.
    pub resume: bool,
    /// Stop (with a checkpoint, before evaluation) once this many steps are done in total; the schedule still
    /// spans the whole run, so a later resume continues exactly.
    pub stop_at_step: Option<u64>,
    /// Skip the evaluation at the end.
    pub skip_eval: bool,
}

/// One line of `metrics.jsonl` (the common fields only).
pub type StepRecord = calico_train::StepRecord<()>;

/// What a run did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FinetuneSummary {
    /// The run folder.
    pub run_dir: PathBuf,
    /// Labelled keyframes.
    pub keyframes: usize,
    /// The fraction's scene (nuScenes) or segment (Waymo) names.
    pub scenes: Vec<String>,
    /// What the pre-trained init loaded (`None`: random init, or a resumed run).
    pub init: Option<InitReport>,
    /// Step the run started from (> 0 after a resume).
    pub start_step: u64,
    /// Steps done at the end.
    pub end_step: u64,
    /// Steps of the whole run.
    pub total_steps: u64,
    /// Training wall time of this invocation, seconds.
    pub train_wall_s: f64,
    /// Evaluation wall time, seconds (0 when skipped).
    pub eval_wall_s: f64,
    /// First logged loss (from the log, so it survives resumes).
    pub first_loss: Option<f64>,
    /// Last logged loss.
    pub last_loss: Option<f64>,
    /// Whether the run stopped early on request.
    pub stopped: bool,
    /// The metrics (`None` when stopped or skipped).
    pub metrics: Option<EvalOutcome>,
}

/// Progress reports; `cargo xtask finetune` draws a progress bar from them.
pub trait Observer {
    /// Training starts (or resumes) at `start_step` of `total_steps`.
    fn started(&mut self, _start_step: u64, _total_steps: u64) {}
    /// One optimizer step finished.
    fn step(&mut self, _record: &StepRecord) {}
    /// A line of information.
    fn message(&mut self, _text: &str) {}
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct Silent;

impl Observer for Silent {}

struct Ctx<'a> {
    cfg: &'a FinetuneConfig,
    data: &'a FinetuneData,
    dir: RunDir,
    per_epoch: u64,
    total: u64,
}

impl Ctx<'_> {
    fn meta(&self, step: u64, loss: f64) -> CheckpointMeta {
        let rng = batch_rng(self.cfg.seed, step / self.per_epoch, step % self.per_epoch);
        CheckpointMeta {
            step,
            epoch: step / self.per_epoch,
            rng: RngState::of(&rng),
            extra: serde_json::json!({"task": self.cfg.task.name(), "total_steps": self.total, "loss": loss}),
        }
    }
}

/// Starts a new fine-tune of `cfg` in `run_dir` (refused when the folder holds a run unless `options.resume`),
/// or continues it; evaluates at the end.
pub fn run(
    cfg: &FinetuneConfig,
    run_dir: &Path,
    options: &RunOptions,
    observer: &mut dyn Observer,
) -> Result<FinetuneSummary> {
    cfg.validate()?;
    let dir = RunDir::create(run_dir)?;
    let _lock = calico_train::lock_run_folder(run_dir, "fine-tuning")?;
    let config_path = dir.config_path();
    if config_path.exists() {
        if !options.resume {
            return Err(Error::Run {
                path: run_dir.to_path_buf(),
                reason: "already holds a run; resume it or pick a new folder".into(),
            });
        }
        if &FinetuneConfig::load(&config_path)? != cfg {
            return Err(Error::Run {
                path: run_dir.to_path_buf(),
                reason: "config.toml differs from the config to resume with".into(),
            });
        }
    } else {
        calico_train::write_atomic(&config_path, cfg.to_toml()?.as_bytes())?;
    }
    let data = FinetuneData::open_any(cfg)?;
    let scenes = data.scene_names();
    let unit = match cfg.data.format {
        calico_data::DatasetKind::NuScenes => "scenes",
        calico_data::DatasetKind::Waymo => "segments",
    };
    observer.message(&format!(
        "label fraction {}: {} keyframes of {} {unit} ({})",
        cfg.fraction,
        data.len(),
        scenes.len(),
        name_list(&scenes, SCENES_SHOWN)
    ));
    let (per_epoch, total) = schedule_steps(cfg, data.len())?;
    let ctx = Ctx {
        cfg,
        data: &data,
        dir,
        per_epoch,
        total,
    };
    let (last, fin) = (ctx.dir.checkpoint_path("last"), ctx.dir.checkpoint_path("final"));
    let net = Network::new(cfg)?;
    let mut opt = AdamW::new(&net.varmap, cfg.train.optim.clone())?;
    for prefix in [crate::LIDAR_PREFIX, crate::CAMERA_PREFIX] {
        opt.set_lr_scale(prefix, cfg.train.encoder_lr_scale)?;
    }
    let mut init = None;
    let start = if fin.exists() {
        LoadedCheckpoint::read(&fin, &net.device)?.restore_model(&net.varmap)?;
        total
    } else if last.exists() {
        restore(&ctx, &last, &net, &mut opt)?
    } else {
        if let Some(run) = &cfg.init {
            let report = load_init(&net, cfg, run)?;
            for p in &report.loaded {
                observer.message(&format!(
                    "init: {} tensors ({} values) of {}* from {}",
                    p.tensors,
                    p.elements,
                    p.prefix,
                    p.checkpoint.display()
                ));
            }
            let json =
                serde_json::to_string_pretty(&report).map_err(|e| Error::InvalidArgument(e.to_string()))?;
            calico_train::write_atomic(&run_dir.join("init.json"), json.as_bytes())?;
            init = Some(report);
        }
        0
    };
    let stop = options.stop_at_step.map_or(total, |s| s.clamp(start, total));
    observer.started(start, total);
    let t0 = Instant::now();
    if start < stop {
        train_steps(&ctx, &net, &mut opt, start, stop, observer)?;
    }
    let train_wall_s = t0.elapsed().as_secs_f64();
    plot_loss(&ctx)?;
    let stopped = stop < total;
    if !stopped && !fin.exists() {
        if cfg.train.precise_bn_batches > 0 {
            observer.message(&format!(
                "precise BN: recalibrating the running statistics on {} training batches",
                cfg.train.precise_bn_batches
            ));
            recalibrate_bn(&ctx, &net)?;
        }
        save_checkpoint(&fin, &net.varmap, Some(&opt), &ctx.meta(total, f64::NAN))?;
    }
    let (mut metrics, mut eval_wall_s) = (None, 0.0);
    if !stopped && !options.skip_eval {
        let t = Instant::now();
        observer.message("evaluating");
        let model = FinetunedModel::from_parts(cfg.clone(), net, fin.clone());
        metrics = Some(model.evaluate_into(run_dir)?);
        eval_wall_s = t.elapsed().as_secs_f64();
    }
    let losses = logged_losses(&ctx.dir.metrics_path())?;
    let summary = FinetuneSummary {
        run_dir: run_dir.to_path_buf(),
        keyframes: data.len(),
        scenes,
        init,
        start_step: start,
        end_step: stop,
        total_steps: total,
        train_wall_s,
        eval_wall_s,
        first_loss: losses.first().map(|p| p.1),
        last_loss: losses.last().map(|p| p.1),
        stopped,
        metrics,
    };
    let json = serde_json::to_string_pretty(&summary).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    calico_train::write_atomic(&run_dir.join("summary.json"), json.as_bytes())?;
    Ok(summary)
}

/// Continues the run in `run_dir` with the config stored there.
pub fn resume(run_dir: &Path, options: &RunOptions, observer: &mut dyn Observer) -> Result<FinetuneSummary> {
    let cfg = FinetuneConfig::load(&run_dir.join("config.toml"))?;
    let options = RunOptions {
        resume: true,
        ..options.clone()
    };
    run(&cfg, run_dir, &options, observer)
}

/// Scene names a run prints on its "label fraction" line (every name is in `summary.json`).
const SCENES_SHOWN: usize = 6;

/// `names` joined by ", ", the first `shown` only, then how many more there are.
fn name_list(names: &[String], shown: usize) -> String {
    if names.len() <= shown {
        return names.join(", ");
    }
    format!(
        "{}, ... {} more in summary.json",
        names[..shown].join(", "),
        names.len() - shown
    )
}

fn train_steps(
    ctx: &Ctx,
    net: &Network,
    opt: &mut AdamW,
    start: u64,
    stop: u64,
    observer: &mut dyn Observer,
) -> Result<()> {
    let last = ctx.dir.checkpoint_path("last");
    let mut log = ctx.dir.metrics_log(Some(start))?;
    let plan = StepPlan {
        start,
        stop,
        total: ctx.total,
        workers: ctx.cfg.data.workers,
        prefetch_batches: ctx.cfg.data.prefetch_batches,
        checkpoint_every_steps: ctx.cfg.train.checkpoint_every_steps,
    };
    calico_train::run_steps(
        &plan,
        opt,
        &mut log,
        |step| build_batch(ctx.data, ctx.cfg, step),
        |opt, step, batch| train_step(ctx, net, opt, batch, step),
        |rec| observer.step(rec),
        |opt, done, loss| {
            Ok(save_checkpoint(
                &last,
                &net.varmap,
                Some(opt),
                &ctx.meta(done, loss),
            )?)
        },
    )
}

fn train_step(
    ctx: &Ctx,
    net: &Network,
    opt: &mut AdamW,
    batch: &TrainBatch,
    step: u64,
) -> Result<StepOutcome<()>> {
    let out = net.forward(&batch.input, true)?;
    let map = match (&batch.map, &ctx.cfg.model.heads.map) {
        (Some(m), Some(h)) => {
            let b = batch.keyframes.len();
            let (nx, ny) = (h.output_grid.nx, h.output_grid.ny);
            Some(Tensor::from_slice(m, (b, h.num_classes, nx, ny), &net.device)?)
        }
        _ => None,
    };
    let has_boxes = ctx.cfg.model.heads.object.is_some();
    let targets = BevFusionTargets {
        boxes: has_boxes.then_some(batch.boxes.as_slice()),
        map: map.as_ref(),
    };
    let loss = net.model.loss(&out, &targets)?.total;
    let lr = ctx.cfg.train.optim.lr * ctx.cfg.train.schedule.factor(step, ctx.total);
    let (loss, stats) = calico_train::backward_step(opt, &loss, lr, step).map_err(|e| match e {
        calico_train::Error::NonFiniteLoss { step, value } => Error::NonFiniteLoss { step, value },
        other => other.into(),
    })?;
    Ok(StepOutcome {
        epoch: batch.epoch,
        loss,
        stats,
        keyframes: batch.keyframes.len(),
        extra: (),
    })
}

/// Precise BN after the last step: the batches of steps `total..total + precise_bn_batches` (a pure function
/// of the config and the data, like every training batch) forwarded in training mode under
/// [`calico_models::nn::recalibrate_batch_norm`]. A run interrupted here redoes it from `last` on resume.
fn recalibrate_bn(ctx: &Ctx, net: &Network) -> Result<()> {
    calico_models::nn::recalibrate_batch_norm(ctx.cfg.train.precise_bn_batches, |k| -> Result<()> {
        let batch = build_batch(ctx.data, ctx.cfg, ctx.total + k as u64)?;
        net.forward(&batch.input, true)?;
        Ok(())
    })
}

/// Restores weights, optimizer and data position from `last`; returns the step to continue from.
fn restore(ctx: &Ctx, last: &Path, net: &Network, opt: &mut AdamW) -> Result<u64> {
    let ckpt = LoadedCheckpoint::read(last, &net.device)?;
    let step = ckpt.resume_step(ctx.total, |step| ctx.meta(step, 0.0).rng)?;
    ckpt.restore_model(&net.varmap)?;
    ckpt.restore_optimizer(opt)?;
    Ok(step)
}

/// `loss.png`: every logged step, across resumes.
fn plot_loss(ctx: &Ctx) -> Result<()> {
    let name = format!("{} loss", ctx.cfg.task.name());
    Ok(calico_train::plot_logged_loss(
        &ctx.dir,
        "fine-tuning loss",
        &name,
    )?)
}

/// `(step, loss)` of every line of a metrics log (empty when there is none).
pub fn logged_losses(path: &Path) -> Result<Vec<(f64, f64)>> {
    Ok(calico_train::logged_losses(path)?)
}

/// Reads `summary.json` of a finished run folder, if there is one.
pub fn read_summary(run_dir: &Path) -> Result<Option<serde_json::Value>> {
    let path = run_dir.join("summary.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(io_err("read", &path))?;
    serde_json::from_str(&text).map(Some).map_err(|e| Error::Run {
        path,
        reason: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::name_list;

    #[test]
    fn the_fraction_line_names_a_few_scenes_and_counts_the_rest() {
        let names: Vec<String> = (0..9).map(|i| format!("scene-{i:04}")).collect();
        assert_eq!(name_list(&names[..2], 6), "scene-0000, scene-0001");
        assert_eq!(name_list(&names[..6], 6), names[..6].join(", "));
        assert_eq!(
            name_list(&names, 2),
            "scene-0000, scene-0001, ... 7 more in summary.json"
        );
        assert_eq!(name_list(&[], 6), "");
    }
}
