//! A whole run: the run folder (calico-train's [`OpenRun`]), region ids, every stage of the method in order,
//! the combined loss plot and `summary.json`.

use calico_train::RunConfig as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_train::{ExportedPart, Exports, Observer, OpenRun, PhaseOutcome, RunKind, RunOptions, Series};
use serde::Serialize;

use calico_models::model::LIDAR_PREFIX;

use crate::config::{PretrainConfig, Stage};
use crate::data::PretrainData;
use crate::error::{Error, Result};
use crate::regions::PoolReport;
use crate::train::{StageArgs, StageFields, StageSummary, run_stage};

/// What a run did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSummary {
    /// The run folder.
    pub run_dir: PathBuf,
    /// Keyframes used.
    pub keyframes: usize,
    /// Keyframes pooled now / found in the region cache (`None` when no stage needs region ids).
    pub pooled: Option<(usize, usize)>,
    /// Seconds spent pooling.
    pub pool_s: f64,
    /// Every stage that ran (or was found finished), in order.
    pub stages: Vec<StageSummary>,
    /// Whether the run stopped early on request (resume it to continue).
    pub stopped: bool,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
}

/// Starts a new run of `cfg` in `run_dir` (refused when the folder already holds a run unless
/// `options.existing` is [`calico_train::Existing::Resume`]), or continues it.
pub fn run(
    cfg: &PretrainConfig,
    run_dir: &Path,
    options: &RunOptions,
    observer: &mut dyn Observer<StageFields>,
) -> Result<RunSummary> {
    cfg.validate()?;
    let device = cfg.device.device()?;
    let t0 = Instant::now();
    let group = &options.group;
    let open = OpenRun::open(run_dir, cfg, RunKind::Pretraining, options, PretrainConfig::load)?;
    let data = PretrainData::open(cfg)?;
    let stages = cfg.method.stages();
    let needs_regions = stages
        .iter()
        .any(|s| !matches!(s, Stage::PointContrast | Stage::PlrcGrid));
    let (mut pooled, mut pool_s) = (None, 0.0);
    if needs_regions {
        let t = Instant::now();
        observer.message(&format!(
            "semantic pooling of {} keyframes into {}",
            data.len(),
            data.cache().dir().display()
        ));
        // Every rank pools its share into the shared cache (region files are written atomically); the barrier
        // waits for all shares, so that every keyframe is cached before any stage reads it, and the counts are
        // summed over the ranks.
        let mine = data.ensure_regions_share(group.rank(), group.world_size());
        group.barrier().map_err(calico_train::Error::from)?;
        let PoolReport { cached, computed } = mine?;
        let mut counts = [computed as f64, cached as f64];
        group
            .all_reduce_f64(&mut counts)
            .map_err(calico_train::Error::from)?;
        let (computed, cached) = (counts[0] as usize, counts[1] as usize);
        pool_s = t.elapsed().as_secs_f64();
        observer.message(&format!(
            "pooled {computed} keyframes, {cached} were cached ({pool_s:.1} s)"
        ));
        pooled = Some((computed, cached));
    }
    let mut summaries: Vec<StageSummary> = Vec::new();
    let mut stopped = false;
    for stage in stages {
        let teacher = summaries
            .iter()
            .find(|s| s.name == Stage::Prc.name())
            .map(|s| s.checkpoint.clone());
        let args = StageArgs {
            cfg,
            stage,
            data: &data,
            run_root: run_dir,
            device: &device,
            teacher: teacher.as_deref(),
            options,
        };
        let s = run_stage(args, observer)?;
        stopped = s.outcome == PhaseOutcome::Stopped;
        summaries.push(s);
        if stopped {
            break;
        }
    }
    if open.is_writer() {
        plot_run(run_dir, &summaries)?;
        exports(cfg, &summaries)?.write(run_dir)?;
    }
    let summary = RunSummary {
        run_dir: run_dir.to_path_buf(),
        keyframes: data.len(),
        pooled,
        pool_s,
        stages: summaries,
        stopped,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    open.write_summary(&summary)?;
    Ok(summary)
}

/// Continues the run in `run_dir` with the config stored there.
pub fn resume(
    run_dir: &Path,
    options: &RunOptions,
    observer: &mut dyn Observer<StageFields>,
) -> Result<RunSummary> {
    calico_train::resume(run_dir, options, PretrainConfig::load, |cfg, dir, options| {
        run(cfg, dir, options, observer)
    })
}

/// What the run exports (`encoders.json`): for each encoder, the first finished stage that trains it.
fn exports(cfg: &PretrainConfig, stages: &[StageSummary]) -> Result<Exports> {
    let mut parts: Vec<ExportedPart> = Vec::new();
    for s in stages.iter().filter(|s| s.outcome != PhaseOutcome::Stopped) {
        let stage = cfg
            .method
            .stages()
            .into_iter()
            .find(|st| st.name() == s.name)
            .ok_or_else(|| Error::InvalidArgument(format!("stage {} is not one of the method's", s.name)))?;
        for &prefix in stage.exported_prefixes() {
            if parts.iter().any(|p| p.prefix == prefix) {
                continue;
            }
            let config = if prefix == LIDAR_PREFIX {
                serde_json::to_value(&cfg.lidar)
            } else {
                serde_json::to_value(&cfg.camera)
            }
            .map_err(|e| Error::InvalidArgument(format!("encoder config as JSON: {e}")))?;
            parts.push(ExportedPart {
                prefix: prefix.to_string(),
                phase: s.name.clone(),
                checkpoint: PathBuf::from(&s.name)
                    .join("checkpoints")
                    .join("final.safetensors"),
                config,
            });
        }
    }
    Ok(Exports {
        method: cfg.method.name().to_string(),
        parts,
    })
}

/// All stage curves in `losses.png`, on a common axis of steps of the whole run, and the picture in the run
/// folder's output events (TensorBoard), at the steps done.
fn plot_run(run_dir: &Path, stages: &[StageSummary]) -> Result<()> {
    let mut offset = 0.0;
    let mut series = Vec::new();
    for s in stages {
        let points: Vec<(f64, f64)> = calico_train::logged_losses(&s.dir.join("metrics.jsonl"))?
            .into_iter()
            .map(|(x, y)| (x + offset, y))
            .collect();
        offset += s.total_steps as f64;
        series.push(Series {
            name: s.name.clone(),
            points,
        });
    }
    calico_train::plot_series(
        &run_dir.join("losses.png"),
        "pre-training losses",
        &series,
        (900, 520),
    )?;
    let steps = stages.iter().map(|s| s.end_step).sum();
    calico_train::write_output_events(run_dir, steps, &[], &["losses"])?;
    Ok(())
}
