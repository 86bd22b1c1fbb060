//! The fine-tune run: the run folder, prefetching data workers, the optimizer step, metrics, checkpoints with
//! exact resume, the NaN guard, the loss plot, and the evaluation at the end.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, sync_channel};
use std::time::Instant;

use calico_models::model::BevFusionTargets;
use calico_train::{
    AdamW, CheckpointMeta, LoadedCheckpoint, MetricsLog, RngState, RunDir, Series, save_checkpoint,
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

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepRecord {
    /// Steps completed (this one included).
    pub step: u64,
    /// Steps of the whole run.
    pub total_steps: u64,
    /// Epoch of this step (0-based).
    pub epoch: u64,
    /// The loss.
    pub loss: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Gradient L2 norm before clipping.
    pub grad_norm: f64,
    /// Keyframes per second of this step (data wait included).
    pub frames_per_s: f64,
    /// Seconds the step waited for its batch.
    pub data_wait_s: f64,
    /// Seconds of the step.
    pub step_s: f64,
}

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
        scenes.join(", ")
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
    std::thread::scope(|scope| -> Result<()> {
        let receivers = spawn_workers(scope, ctx, start, stop);
        for step in start..stop {
            let wait = Instant::now();
            let batch = receivers[((step - start) % receivers.len() as u64) as usize]
                .recv()
                .map_err(|_| Error::Loader("a worker stopped before delivering its batch".into()))??;
            let data_wait_s = wait.elapsed().as_secs_f64();
            let (loss, lr, grad_norm) = train_step(ctx, net, opt, &batch, step)?;
            let step_s = wait.elapsed().as_secs_f64();
            let rec = StepRecord {
                step: step + 1,
                total_steps: ctx.total,
                epoch: batch.epoch,
                loss,
                lr,
                grad_norm,
                frames_per_s: batch.keyframes.len() as f64 / step_s.max(1e-9),
                data_wait_s,
                step_s,
            };
            log.append(&rec)?;
            observer.step(&rec);
            let done = step + 1;
            if done % ctx.cfg.train.checkpoint_every_steps == 0 || done == stop {
                save_checkpoint(&last, &net.varmap, Some(opt), &ctx.meta(done, loss))?;
            }
        }
        Ok(())
    })
}

/// One worker per `data.workers`; worker `w` builds batches `start + w, start + w + W, ...` into its own
/// bounded channel and the trainer reads them round-robin, so batches arrive in step order.
fn spawn_workers<'s, 'e: 's>(
    scope: &'s std::thread::Scope<'s, 'e>,
    ctx: &'e Ctx<'e>,
    start: u64,
    stop: u64,
) -> Vec<Receiver<Result<TrainBatch>>> {
    let workers = ctx.cfg.data.workers.max(1) as u64;
    (0..workers)
        .map(|w| {
            let (tx, rx) = sync_channel(ctx.cfg.data.prefetch_batches.max(1));
            scope.spawn(move || {
                let mut step = start + w;
                while step < stop {
                    let batch = build_batch(ctx.data, ctx.cfg, step);
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        break;
                    }
                    step += workers;
                }
            });
            rx
        })
        .collect()
}

fn train_step(
    ctx: &Ctx,
    net: &Network,
    opt: &mut AdamW,
    batch: &TrainBatch,
    step: u64,
) -> Result<(f64, f64, f64)> {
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
    let value = f64::from(loss.to_dtype(candle_core::DType::F32)?.to_scalar::<f32>()?);
    if !value.is_finite() {
        return Err(Error::NonFiniteLoss { step, value });
    }
    let grads = loss.backward()?;
    let lr = ctx.cfg.train.optim.lr * ctx.cfg.train.schedule.factor(step, ctx.total);
    let stats = match opt.step(&grads, lr) {
        Ok(s) => s,
        Err(calico_train::Error::NonFiniteLoss { value, .. }) => {
            return Err(Error::NonFiniteLoss { step, value });
        }
        Err(e) => return Err(e.into()),
    };
    Ok((value, stats.lr, stats.grad_norm))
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
    let bad = |reason: String| Error::Run {
        path: last.to_path_buf(),
        reason,
    };
    let step = ckpt.meta.step;
    if step > ctx.total {
        return Err(bad(format!(
            "checkpoint is at step {step} of a run of {} steps",
            ctx.total
        )));
    }
    if ckpt.meta.rng != ctx.meta(step, 0.0).rng {
        return Err(bad(
            "checkpoint data position does not match this config (seed or batch size changed)".into(),
        ));
    }
    ckpt.restore_model(&net.varmap)?;
    ckpt.restore_optimizer(opt)?;
    Ok(step)
}

/// `loss.png`: every logged step, across resumes.
fn plot_loss(ctx: &Ctx) -> Result<()> {
    let series = [Series {
        name: format!("{} loss", ctx.cfg.task.name()),
        points: logged_losses(&ctx.dir.metrics_path())?,
    }];
    calico_train::plot_series(
        &ctx.dir.path().join("loss.png"),
        "fine-tuning loss",
        &series,
        (800, 480),
    )?;
    Ok(())
}

/// `(step, loss)` of every line of a metrics log (empty when there is none).
pub fn logged_losses(path: &Path) -> Result<Vec<(f64, f64)>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    Ok(MetricsLog::read_all(path)?
        .iter()
        .filter_map(|v| Some((v.get("step")?.as_f64()?, v.get("loss")?.as_f64()?)))
        .collect())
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
