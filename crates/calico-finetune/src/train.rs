//! The fine-tune run on calico-train's run lifecycle ([`OpenRun`], [`Phase`]): the pre-trained init, the
//! optimizer step of the BEVFusion losses, precise BN, and the evaluation at the end.

use calico_train::RunConfig as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_models::model::BevFusionTargets;
use calico_train::{
    AdamW, Feed, LoadedCheckpoint, Observer, OpenRun, Phase, PhaseState, PhaseTag, RngState, RunKind,
    RunOptions, StepOutcome,
};
use candle_core::Tensor;
use serde::Serialize;

use crate::config::FinetuneConfig;
use crate::data::{FinetuneData, TrainBatch, batch_rng, build_shard, schedule_steps};
use crate::error::{Error, Result};
use crate::model::{InitReport, Network, load_backbone_init, load_init};
use crate::predict::{EvalOutcome, FinetunedModel};

/// Whether a run evaluates its model once training is done.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Evaluation {
    /// Evaluate and write `metrics.json` (the default).
    #[default]
    Run,
    /// Skip the evaluation.
    Skip,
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
    /// What the pre-trained init and the backbone weights loaded (`None`: random init); a resumed run reads it
    /// back from `init.json`.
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

/// Starts a new fine-tune of `cfg` in `run_dir` (refused when the folder holds a run unless
/// `options.existing` is [`calico_train::Existing::Resume`]), or continues it; evaluates at the end unless
/// `evaluation` says to skip it.
pub fn run(
    cfg: &FinetuneConfig,
    run_dir: &Path,
    options: &RunOptions,
    evaluation: Evaluation,
    observer: &mut dyn Observer<()>,
) -> Result<FinetuneSummary> {
    cfg.validate()?;
    let open = OpenRun::open(run_dir, cfg, RunKind::Finetuning, options, FinetuneConfig::load)?;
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
    let rng_at = |epoch: u64, index: u64| RngState::of(&batch_rng(cfg.seed, epoch, index));
    let tag = PhaseTag {
        key: "task",
        name: cfg.task.name().to_string(),
    };
    let shard = options
        .group
        .shard(cfg.train.batch_size)
        .map_err(calico_train::Error::from)?;
    let phase = Phase::new(run_dir, tag, per_epoch, total, &rng_at, &options.group)?;
    let net = Network::new(cfg)?;
    let mut opt = AdamW::new(&net.varmap, cfg.train.optim.clone())?;
    for prefix in [crate::LIDAR_PREFIX, crate::CAMERA_PREFIX] {
        opt.set_lr_scale(prefix, cfg.train.encoder_lr_scale)?;
    }
    let mut init = read_init_report(run_dir)?;
    let start = match phase.state() {
        PhaseState::Done => {
            LoadedCheckpoint::read(&phase.final_path(), &net.device)?.restore_model(&net.varmap)?;
            total
        }
        PhaseState::Partial => phase.restore(&net.varmap, &mut opt, &net.device)?,
        PhaseState::Fresh => {
            let pre = match &cfg.init {
                Some(pre) => Some(load_init(&net, cfg, pre)?),
                None => None,
            };
            let report = load_backbone_init(&net, pre)?;
            if let Some(report) = report {
                for p in &report.loaded {
                    observer.message(&format!(
                        "init: {} tensors ({} values) of {}* from {}",
                        p.tensors,
                        p.elements,
                        p.prefix,
                        p.checkpoint.display()
                    ));
                }
                if let Some(b) = &report.backbone {
                    observer.message(&format!(
                        "init: {} tensors ({} values) of {}backbone.* from {} ({:?})",
                        b.loaded,
                        b.elements,
                        crate::CAMERA_PREFIX,
                        b.path.display(),
                        b.source
                    ));
                }
                open.write_json(INIT_REPORT, &report)?;
                init = Some(report);
            }
            0
        }
    };
    let stop = options.stop_at_step.map_or(total, |s| s.clamp(start, total));
    observer.phase_started(cfg.task.name(), start, total);
    let feed = Feed {
        workers: cfg.data.workers,
        prefetch_batches: cfg.data.prefetch_batches,
        checkpoint_every_steps: cfg.train.checkpoint_every_steps,
    };
    let train_wall_s = phase.train(
        start..stop,
        feed,
        &net.varmap,
        &mut opt,
        |step| build_shard(&data, cfg, step, shard.clone()),
        |opt, step, batch| train_step(cfg, total, &net, opt, batch, step, options),
        |rec| observer.step(rec),
    )?;
    phase.plot_loss("fine-tuning loss", &format!("{} loss", cfg.task.name()))?;
    let stopped = stop < total;
    if !stopped && phase.state() != PhaseState::Done {
        phase.finish(&net.varmap, &opt, || {
            let n = cfg.train.precise_bn_batches;
            if n > 0 {
                observer.message(&format!(
                    "precise BN: recalibrating the running statistics on {n} training batches"
                ));
                recalibrate_bn(cfg, &data, &net, phase.precise_bn_steps(n), shard.clone())?;
            }
            Ok::<(), Error>(())
        })?;
    }
    let (mut metrics, mut eval_wall_s) = (None, 0.0);
    // Rank 0 evaluates (and writes the metrics); the other ranks are done.
    if !stopped && evaluation == Evaluation::Run && options.group.is_writer() {
        let t = Instant::now();
        observer.message("evaluating");
        let model = FinetunedModel::from_parts(cfg.clone(), net, phase.final_path());
        metrics = Some(model.evaluate_into(run_dir)?);
        eval_wall_s = t.elapsed().as_secs_f64();
    }
    if options.group.is_writer() {
        write_output_events(run_dir, stop)?;
    }
    let losses = calico_train::logged_losses(&phase.dir().metrics_path())?;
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
    open.write_summary(&summary)?;
    Ok(summary)
}

/// The run's output events for TensorBoard ([`calico_train::OUTPUT_EVENTS`]): the numbers of `metrics.json`
/// (when the run has been evaluated) as `eval/<name>` scalars and `loss.png`, at `step`.
fn write_output_events(run_dir: &Path, step: u64) -> Result<()> {
    let path = run_dir.join("metrics.json");
    let scalars = match path.is_file() {
        true => {
            let text = std::fs::read_to_string(&path).map_err(calico_io::io_err("read", &path))?;
            let doc: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Run {
                path: run_dir.to_path_buf(),
                reason: format!("metrics.json is not JSON: {e}"),
            })?;
            calico_train::json_scalars("eval", &doc)
        }
        false => Vec::new(),
    };
    Ok(calico_train::write_output_events(
        run_dir,
        step,
        &scalars,
        &["loss"],
    )?)
}

/// Continues the run in `run_dir` with the config stored there.
pub fn resume(
    run_dir: &Path,
    options: &RunOptions,
    evaluation: Evaluation,
    observer: &mut dyn Observer<()>,
) -> Result<FinetuneSummary> {
    calico_train::resume(run_dir, options, FinetuneConfig::load, |cfg, dir, options| {
        run(cfg, dir, options, evaluation, observer)
    })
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

fn train_step(
    cfg: &FinetuneConfig,
    total: u64,
    net: &Network,
    opt: &mut AdamW,
    batch: &TrainBatch,
    step: u64,
    options: &RunOptions,
) -> Result<StepOutcome<()>> {
    let out = net.forward(&batch.input, true)?;
    let map = match (&batch.map, &cfg.model.heads.map) {
        (Some(m), Some(h)) => {
            let b = batch.keyframes.len();
            let (nx, ny) = (h.output_grid.nx, h.output_grid.ny);
            Some(Tensor::from_slice(m, (b, h.num_classes, nx, ny), &net.device)?)
        }
        _ => None,
    };
    let has_boxes = cfg.model.heads.object.is_some();
    let targets = BevFusionTargets {
        boxes: has_boxes.then_some(batch.boxes.as_slice()),
        map: map.as_ref(),
    };
    let loss = options.poison(step, net.model.loss(&out, &targets)?.total)?;
    let lr = cfg.train.optim.lr * cfg.train.schedule.factor(step, total);
    let (loss, stats) = calico_train::backward_step(opt, &loss, lr, step, &options.group)?;
    Ok(StepOutcome {
        epoch: batch.epoch,
        loss,
        stats,
        keyframes: cfg.train.batch_size,
        extra: (),
    })
}

/// Precise BN after the last step: this rank's share of the batches of `steps` forwarded in training mode
/// under [`calico_models::nn::recalibrate_batch_norm`] (synchronised over the ranks by the phase).
fn recalibrate_bn(
    cfg: &FinetuneConfig,
    data: &FinetuneData,
    net: &Network,
    steps: std::ops::Range<u64>,
    shard: std::ops::Range<usize>,
) -> Result<()> {
    let n = (steps.end - steps.start) as usize;
    calico_models::nn::recalibrate_batch_norm(n, |k| -> Result<()> {
        let batch = build_shard(data, cfg, steps.start + k as u64, shard.clone())?;
        net.forward(&batch.input, true)?;
        Ok(())
    })
}

/// The file in which a fine-tune run records its pre-trained init, read back when the run resumes.
const INIT_REPORT: &str = "init.json";

/// The init report a run wrote when it started (`None` for a fresh run, or one from random init), so that a
/// resumed run's summary says what the interrupted one loaded.
fn read_init_report(run_dir: &Path) -> Result<Option<InitReport>> {
    let path = run_dir.join(INIT_REPORT);
    let bytes = match std::fs::read(&path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(calico_io::io_err("read", &path)(e).into()),
    };
    serde_json::from_slice(&bytes).map(Some).map_err(|e| Error::Run {
        path: path.clone(),
        reason: format!("the init report does not parse: {e}"),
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
