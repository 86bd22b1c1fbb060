//! `cargo xtask pretrain`: the CALICO pre-training pipeline (pooling -> PRC -> RAD, or a baseline), resumable.
//!
//! With no arguments it runs the `tiny` preset on the built-in synthetic world: the world is written to
//! `data/synthetic` when absent, its keyframes are pooled into the region cache, both stages run, and the
//! checkpoint paths are printed. The run folder (default `runs/pretrain-<method>-<unix time>`) holds the
//! resolved `config.toml`, one folder per stage (`metrics.jsonl`, `loss.png`, `checkpoints/`), `losses.png`
//! and `summary.json`.
//!
//! Settings, later ones winning: `--preset` (or `--config FILE`), then the explicit flags (`--method`,
//! `--epochs`, `--batch`, `--lr`, `--seed`, `--device`, `--data`/`--root`, `--dataset`, `--limit`,
//! `--max-steps`, `--lidar pointpillars|voxelnet`), then every `--set key=value` (dotted keys of the TOML
//! config, values in TOML syntax: `--set loss.prc_alpha=0.9`). `--dataset waymo --root DIR` adapts the preset to Waymo data first.
//! `--print-config` prints the resolved config and exits. `--resume RUN` continues a stopped or interrupted
//! run with the config stored in it (other settings are refused). `--device cuda:N` needs a build with the
//! opt-in `cuda` feature (and the CUDA toolkit): `cargo run -p xtask --features cuda -- pretrain --device cuda:0`.
//!
//! Data-parallel: launched by `mpirun -n N` (or `srun`) from a build with `--features mpi`, the N processes
//! train one run together (calico-mpi): `--batch` is the global batch, each rank builds its share, gradients
//! and batch statistics are synchronised, and only rank 0 writes the run folder and prints progress. An error
//! on any rank is printed with its rank and stops every rank (`MPI_Abort`).

use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use calico_models::lidar::LidarBackbone;
use calico_pretrain::StageFields;
use calico_pretrain::{DeviceSpec, Method, Preset, PretrainConfig, RunSummary};
use calico_train::{Group, Observer, RunConfig, RunOptions, Silent};
use indicatif::{ProgressBar, ProgressStyle};

use crate::progress::Bars;

use crate::info::DatasetKind;

/// Scenes of the built-in synthetic world (4 keyframes each).
pub const SYNTHETIC_SCENES: usize = 6;

/// Arguments of `cargo xtask pretrain`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Preset the run starts from.
    #[arg(long, value_parser = parse_preset, default_value = "tiny")]
    preset: Preset,
    /// A full TOML config instead of the preset.
    #[arg(long, conflicts_with = "preset")]
    config: Option<PathBuf>,
    /// Method: calico, prc, pointcontrast, plrc-grid, prc-bevdistill, simipu.
    #[arg(long, value_parser = parse_method)]
    method: Option<Method>,
    /// Epochs of every stage.
    #[arg(long)]
    epochs: Option<usize>,
    /// Keyframes per batch in every stage.
    #[arg(long)]
    batch: Option<usize>,
    /// Peak learning rate of every stage.
    #[arg(long)]
    lr: Option<f64>,
    /// Master seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Device: cpu, cuda:N, or cuda (the local rank's GPU under mpirun/srun); CUDA needs the `cuda` feature.
    #[arg(long, value_parser = crate::util::parse_device)]
    device: Option<DeviceSpec>,
    /// Dataset root (relative paths are taken from the workspace root); `--root` is the same.
    #[arg(long, visible_alias = "root")]
    data: Option<PathBuf>,
    /// Dataset format of the root: nuscenes or waymo (every `*.tfrecord` under the root). `waymo` also switches
    /// to the Waymo pooling (ground at z = 0 of the vehicle frame) and pillar z range; see
    /// `PretrainConfig::for_dataset`.
    #[arg(long, value_enum)]
    dataset: Option<DatasetKind>,
    /// Use only the first N keyframes.
    #[arg(long)]
    limit: Option<usize>,
    /// Stop every stage after this many steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// LiDAR encoder of every stage (and RAD's teacher): pointpillars (the preset's) or voxelnet (the preset's
    /// VoxelNet; `lidar.voxelnet.*` keys then tune it).
    #[arg(long, value_parser = crate::util::parse_lidar)]
    lidar: Option<LidarBackbone>,
    /// Override any config key: `--set prc.epochs=3 --set loss.prc_alpha=0.9` (TOML values).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Run folder (default `runs/pretrain-<method>-<unix time>` in the workspace).
    #[arg(long)]
    run: Option<PathBuf>,
    /// Continue the run in this folder with its stored config.
    #[arg(long, value_name = "RUN")]
    resume: Option<PathBuf>,
    /// Print the resolved config as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

fn parse_preset(s: &str) -> Result<Preset, String> {
    s.parse().map_err(|e: calico_train::Error| e.to_string())
}

fn parse_method(s: &str) -> Result<Method, String> {
    s.parse().map_err(|e: calico_pretrain::Error| e.to_string())
}

impl Args {
    fn overridden(&self) -> bool {
        self.config.is_some()
            || self.method.is_some()
            || self.epochs.is_some()
            || self.batch.is_some()
            || self.lr.is_some()
            || self.seed.is_some()
            || self.device.is_some()
            || self.data.is_some()
            || self.dataset.is_some()
            || self.limit.is_some()
            || self.max_steps.is_some()
            || self.lidar.is_some()
            || !self.set.is_empty()
            || self.run.is_some()
    }

    /// The resolved config: preset or file, then flags, then `--set`.
    fn config(&self, root: &Path) -> anyhow::Result<PretrainConfig> {
        let mut base = match &self.config {
            Some(p) => PretrainConfig::load(p)?,
            None => PretrainConfig::preset(self.preset),
        };
        if let Some(kind) = self.dataset {
            base = base.for_dataset(kind.kind());
            let root_given = self.data.is_some()
                || self.config.is_some()
                || self.set.iter().any(|s| s.trim_start().starts_with("data.root"));
            if kind == DatasetKind::Waymo && !root_given {
                bail!("--dataset waymo needs --root DIR (a folder of *.tfrecord files)");
            }
        }
        if let Some(b) = self.lidar {
            base.set_lidar_backbone(self.preset, b);
        }
        let mut sets: Vec<String> = Vec::new();
        if let Some(m) = self.method {
            sets.push(format!("method = \"{}\"", m.name()));
        }
        for stage in ["prc", "rad"] {
            if let Some(e) = self.epochs {
                sets.push(format!("{stage}.epochs={e}"));
            }
            if let Some(b) = self.batch {
                sets.push(format!("{stage}.batch_size={b}"));
            }
            if let Some(lr) = self.lr {
                sets.push(format!("{stage}.optim.lr={lr:e}"));
            }
            if let Some(n) = self.max_steps {
                sets.push(format!("{stage}.max_steps={n}"));
            }
        }
        if let Some(s) = self.seed {
            sets.push(format!("seed={s}"));
        }
        if let Some(d) = self.device {
            sets.push(format!("device=\"{d}\""));
        }
        if let Some(n) = self.limit {
            sets.push(format!("data.limit={n}"));
        }
        sets.extend(self.set.iter().cloned());
        let mut cfg = base.with_overrides(&sets)?;
        if let Some(d) = &self.data {
            cfg.data.root = d.clone();
        }
        if cfg.data.root.is_relative() {
            cfg.data.root = root.join(&cfg.data.root);
        }
        Ok(cfg)
    }
}

/// Runs `cargo xtask pretrain` (data-parallel under an MPI launcher).
pub fn run(args: Args) -> anyhow::Result<()> {
    crate::util::in_launched_group("pre-training", |group| run_in_group(args, group))
}

fn run_in_group(args: Args, group: &Group) -> anyhow::Result<()> {
    let root = crate::util::project_root();
    let t0 = Instant::now();
    let writer = group.is_writer();
    let (mut bars, mut silent) = (Bars::default(), Silent);
    let observer: &mut dyn Observer<StageFields> = if writer { &mut bars } else { &mut silent };
    let options = RunOptions {
        group: group.clone(),
        ..RunOptions::default()
    };
    let summary = if let Some(run_dir) = &args.resume {
        if args.overridden() || args.print_config {
            bail!("--resume continues a run with the config stored in it; other settings are not allowed");
        }
        if writer {
            println!("resuming {}", run_dir.display());
        }
        calico_pretrain::resume(run_dir, &options, observer)
            .with_context(|| format!("resuming {}", run_dir.display()))?
    } else {
        let cfg = args.config(&root)?;
        if args.print_config {
            print!("{}", cfg.to_toml()?);
            return Ok(());
        }
        let synthetic = root.join("data").join("synthetic");
        if cfg.data.root == synthetic && cfg.data.format == calico_data::DatasetKind::NuScenes && writer {
            write_world(&cfg, &synthetic)?;
        }
        group.barrier()?;
        let run_dir = match &args.run {
            Some(r) => r.clone(),
            None => {
                let secs = SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .map(|d| d.as_secs())
                    .unwrap_or(0);
                let secs = group.broadcast_u64(secs, 0)?; // one folder for every rank
                root.join("runs")
                    .join(format!("pretrain-{}-{secs}", cfg.method.name()))
            }
        };
        if writer {
            println!(
                "run folder {} (method {}, device {}, {} compute threads)",
                run_dir.display(),
                cfg.method.name(),
                cfg.device,
                calico_pretrain::compute_threads()
            );
        }
        calico_pretrain::run(&cfg, &run_dir, &options, observer)
            .with_context(|| format!("pre-training into {}", run_dir.display()))?
    };
    bars.finish();
    if writer {
        report(&summary, t0.elapsed().as_secs_f64());
    }
    Ok(())
}

fn write_world(cfg: &PretrainConfig, root: &Path) -> anyhow::Result<()> {
    let sim = builtin_world(&cfg.data.version);
    let bar = ProgressBar::new(calico_sim::work_units(&sim));
    bar.set_style(
        ProgressStyle::with_template("world {bar:40} {pos}/{len} sweeps+frames [{elapsed_precise} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t = Instant::now();
    let wrote = calico_sim::ensure_world(&sim, root, calico_data::DatasetKind::NuScenes, &|n| bar.inc(n))
        .with_context(|| format!("writing the synthetic world to {}", root.display()))?;
    bar.finish_and_clear();
    if wrote {
        println!(
            "wrote the synthetic world ({SYNTHETIC_SCENES} scenes) to {} in {:.1} s",
            root.display(),
            t.elapsed().as_secs_f64()
        );
    } else {
        println!("using the synthetic world in {}", root.display());
    }
    Ok(())
}

/// The built-in synthetic world (`data/synthetic`): the simulator's tiny preset with
/// [`SYNTHETIC_SCENES`] scenes, seed 0, written under `version`.
pub fn builtin_world(version: &str) -> calico_sim::SimConfig {
    let mut sim = calico_sim::SimConfig::tiny();
    sim.scenes = SYNTHETIC_SCENES;
    sim.seed = 0;
    sim.version = version.to_string();
    sim
}

fn report(summary: &RunSummary, wall_s: f64) {
    println!(
        "{:<14} {:>11} {:>9} {:>10} {:>11} {:>11}",
        "stage", "steps", "wall s", "frames/s", "first loss", "last loss"
    );
    let loss = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.4}"));
    for s in &summary.stages {
        println!(
            "{:<14} {:>5}/{:<5} {:>9.1} {:>10.2} {:>11} {:>11}",
            s.name,
            s.end_step,
            s.total_steps,
            s.wall_s,
            s.frames_per_s,
            loss(s.first_loss),
            loss(s.last_loss)
        );
    }
    if let Some((computed, cached)) = summary.pooled {
        println!(
            "pooling: {computed} keyframes computed, {cached} cached, {:.1} s",
            summary.pool_s
        );
    }
    for s in &summary.stages {
        println!("{} checkpoint: {}", s.name, s.checkpoint.display());
    }
    println!("losses: {}", summary.run_dir.join("losses.png").display());
    if summary.stopped {
        println!(
            "stopped early; continue with: cargo xtask pretrain --resume {}",
            summary.run_dir.display()
        );
    }
    println!("done in {wall_s:.1} s ({} keyframes)", summary.keyframes);
}
