//! A whole run: the run folder, region ids, every stage of the method in order, the combined loss plot and
//! `summary.json`; and the built-in synthetic world.

use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_train::Series;
use serde::Serialize;

use crate::config::{PretrainConfig, Stage};
use crate::data::{PretrainData, dataset_exists};
use crate::error::{Error, Result, io_err};
use crate::regions::PoolReport;
use crate::train::{Observer, RunOptions, StageArgs, StageOutcome, StageSummary, run_stage};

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
/// `options.resume`), or continues it.
pub fn run(
    cfg: &PretrainConfig,
    run_dir: &Path,
    options: &RunOptions,
    observer: &mut dyn Observer,
) -> Result<RunSummary> {
    cfg.validate()?;
    let device = cfg.device.device()?;
    let t0 = Instant::now();
    let config_path = run_dir.join("config.toml");
    if config_path.exists() && !options.resume {
        return Err(Error::Run {
            path: run_dir.to_path_buf(),
            reason: "already holds a run; resume it or pick a new folder".into(),
        });
    }
    std::fs::create_dir_all(run_dir).map_err(io_err("create folder", run_dir))?;
    let _lock = calico_train::lock_run_folder(run_dir, "pre-training")?;
    if config_path.exists() {
        let on_disk = PretrainConfig::load(&config_path)?;
        if &on_disk != cfg {
            return Err(Error::Run {
                path: run_dir.to_path_buf(),
                reason: "config.toml differs from the config to resume with".into(),
            });
        }
    } else {
        calico_train::write_atomic(&config_path, cfg.to_toml()?.as_bytes())?;
    }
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
        let PoolReport { cached, computed } = data.ensure_regions()?;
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
            .find(|s| s.stage == Stage::Prc.name())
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
        stopped = s.outcome == StageOutcome::Stopped;
        summaries.push(s);
        if stopped {
            break;
        }
    }
    plot_run(run_dir, &summaries)?;
    let summary = RunSummary {
        run_dir: run_dir.to_path_buf(),
        keyframes: data.len(),
        pooled,
        pool_s,
        stages: summaries,
        stopped,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_string_pretty(&summary).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    calico_train::write_atomic(&run_dir.join("summary.json"), json.as_bytes())?;
    Ok(summary)
}

/// Continues the run in `run_dir` with the config stored there.
pub fn resume(run_dir: &Path, options: &RunOptions, observer: &mut dyn Observer) -> Result<RunSummary> {
    let cfg = PretrainConfig::load(&run_dir.join("config.toml"))?;
    run(
        &cfg,
        run_dir,
        &RunOptions {
            resume: true,
            ..options.clone()
        },
        observer,
    )
}

/// All stage curves in `losses.png`, on a common axis of steps of the whole run.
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
            name: s.stage.to_string(),
            points,
        });
    }
    calico_train::plot_series(
        &run_dir.join("losses.png"),
        "pre-training losses",
        &series,
        (900, 520),
    )?;
    Ok(())
}

/// Writes the built-in synthetic world (calico-sim's tiny preset with `scenes` scenes) to `root` unless a
/// dataset is already there. The world is generated into a temporary sibling folder and renamed, so an
/// interrupted generation never leaves a half dataset at `root`. Returns whether it generated.
pub fn ensure_synthetic_world(
    root: &Path,
    version: &str,
    scenes: usize,
    seed: u64,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<bool> {
    if dataset_exists(calico_data::DatasetKind::NuScenes, root, version) {
        return Ok(false);
    }
    if root.exists()
        && std::fs::read_dir(root)
            .map_err(io_err("read folder", root))?
            .next()
            .is_some()
    {
        return Err(Error::Run {
            path: root.to_path_buf(),
            reason: format!(
                "is not empty but holds no {version} dataset; remove it or point data.root elsewhere"
            ),
        });
    }
    let mut sim = calico_sim::SimConfig::tiny();
    sim.scenes = scenes;
    sim.seed = seed;
    sim.version = version.to_string();
    sim.validate()?;
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "synthetic".into());
    let parent = root
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io_err("create folder", parent))?;
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_err("remove", &tmp))?;
    }
    calico_sim::generate(&sim, &tmp, progress)?;
    if root.exists() {
        std::fs::remove_dir(root).map_err(io_err("remove empty folder", root))?;
    }
    std::fs::rename(&tmp, root).map_err(io_err("rename", root))?;
    Ok(true)
}

/// Work units [`ensure_synthetic_world`] reports through `progress` for `scenes` scenes.
pub fn synthetic_world_work(scenes: usize) -> u64 {
    let mut sim = calico_sim::SimConfig::tiny();
    sim.scenes = scenes;
    calico_sim::work_units(&sim)
}
