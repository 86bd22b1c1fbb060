//! `cargo xtask finetune`: fine-tune on a label fraction (detection or map segmentation), from a pre-training
//! run or from scratch, then evaluate.
//!
//! `cargo xtask finetune --task det --fraction 0.2 --init runs/pretrain-calico-<time>` loads the run's PRC
//! weights into the LiDAR branch (and, with `--modality fusion`, its RAD weights into the camera branch), trains
//! on every `round(1/F)`-th scene of the training split (no GT paste), and writes into the run folder (default
//! `runs/finetune-<task>-<modality>-<init>-f<F>-s<seed>`): `config.toml`, `init.json`, `metrics.jsonl`,
//! `loss.png`, `checkpoints/`, then `results_nusc.json` (official submission format, detection) and
//! `metrics.json` (the object `cargo xtask eval` prints, or the map IoUs and mIoU), `summary.json`.
//!
//! Settings, later ones winning: `--preset` (or `--config FILE`) with `--task` and `--modality`, then
//! `--dataset`, then the flags, then every `--set key=value`. `--resume RUN` continues an interrupted run with
//! its stored config.
//!
//! `--dataset waymo` fine-tunes a detector (vehicle, pedestrian, cyclist; no map segmentation) on Waymo
//! segments: `--root DIR` holds `training/` and `validation/` sub-folders of `*.tfrecord` files (default
//! `data/waymo-synthetic`, written from the synthetic world on first use), and the evaluation writes
//! `results_waymo.json` and a `metrics.json` with AP / APH at LEVEL_1 and LEVEL_2.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use calico_finetune::{EvalOutcome, Evaluation, FinetuneConfig, FinetuneSummary, Preset, Task};
use calico_models::config::{DetectionHeadKind, Modality};
use calico_models::lidar::LidarBackbone;
use calico_train::{Group, Observer, RunConfig, RunOptions, Silent};

use crate::info::DatasetKind;
use crate::pretrain::{SYNTHETIC_SCENES, builtin_world};
use crate::progress::Bars;

/// Segments of the built-in synthetic Waymo world (4 in `training/`, 2 in `validation/`).
const SYNTHETIC_WAYMO_SEGMENTS: usize = 6;

/// Arguments of `cargo xtask finetune`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task: det (3-D detection) or seg (BEV map segmentation) [preset default: det; with --config: the
    /// file's unless given].
    #[arg(long, value_parser = parse_task)]
    task: Option<Task>,
    /// Label fraction in (0, 1]: every round(1/F)-th scene of the training split [preset default: 1; with
    /// --config: the file's unless given].
    #[arg(long)]
    fraction: Option<f64>,
    /// A pre-training run folder, or `none` for random initialisation [preset default: none; with --config:
    /// the file's unless given].
    #[arg(long)]
    init: Option<String>,
    /// Sensors: lidar, camera or fusion [preset default: lidar; with --config: the file's unless given].
    #[arg(long, value_parser = parse_modality)]
    modality: Option<Modality>,
    /// Detection head: centerpoint or transfusion [preset default: tiny centerpoint, nuscenes transfusion;
    /// with --config: the file's unless given].
    #[arg(long, value_parser = parse_head)]
    head: Option<DetectionHeadKind>,
    /// LiDAR branch: pointpillars (the preset's) or voxelnet (the preset's VoxelNet, as `cargo xtask pretrain
    /// --lidar voxelnet` pre-trains it) [with --config: the file's unless given].
    #[arg(long, value_parser = crate::util::parse_lidar)]
    lidar: Option<LidarBackbone>,
    /// Preset: tiny (synthetic world, CPU) or nuscenes (BEVFusion's fine-tune defaults).
    #[arg(long, value_parser = parse_preset, default_value = "tiny")]
    preset: Preset,
    /// A full TOML config instead of the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Dataset format: nuscenes, or waymo (detection only; `--root` holds `training/` and `validation/`
    /// folders of `*.tfrecord` segments, default data/waymo-synthetic).
    #[arg(long, value_enum)]
    dataset: Option<DatasetKind>,
    /// Epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Stop after this many steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Device: cpu, cuda:N or cuda (the local rank's GPU; needs the `cuda` feature) [preset default: cpu].
    #[arg(long, value_parser = crate::util::parse_device)]
    device: Option<calico_train::DeviceSpec>,
    /// Dataset root (relative paths from the workspace root).
    #[arg(long)]
    root: Option<PathBuf>,
    /// Version folder name.
    #[arg(long)]
    version: Option<String>,
    /// Override any config key: `--set train.optim.lr=1e-3` (TOML values).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Run folder (default `runs/finetune-<task>-<modality>-<init>-f<F>-s<seed>`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in this folder with its stored config.
    #[arg(long, value_name = "RUN")]
    resume: Option<PathBuf>,
    /// Train only; do not evaluate at the end.
    #[arg(long)]
    skip_eval: bool,
    /// Print the resolved config as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

fn parse_task(s: &str) -> Result<Task, String> {
    s.parse().map_err(|e: calico_finetune::Error| e.to_string())
}

fn parse_modality(s: &str) -> Result<Modality, String> {
    calico_finetune::parse_modality(s).map_err(|e| e.to_string())
}

fn parse_head(s: &str) -> Result<DetectionHeadKind, String> {
    s.parse().map_err(|e: calico_models::Error| e.to_string())
}

fn parse_preset(s: &str) -> Result<Preset, String> {
    s.parse().map_err(|e: calico_train::Error| e.to_string())
}

impl Args {
    fn config(&self, root: &Path) -> anyhow::Result<FinetuneConfig> {
        // A config file keeps its own task, modality, fraction and init unless a flag names them.
        let mut cfg = match &self.config {
            Some(p) => {
                let mut cfg = FinetuneConfig::load(p)?;
                if self.task.is_some() || self.modality.is_some() {
                    let (task, modality) = (
                        self.task.unwrap_or(cfg.task),
                        self.modality.unwrap_or(cfg.modality()),
                    );
                    cfg.set_task_modality(self.preset, task, modality)?;
                }
                cfg
            }
            None => FinetuneConfig::preset(
                self.preset,
                self.task.unwrap_or(Task::Detection),
                self.modality.unwrap_or(Modality::Lidar),
            )?,
        };
        if let Some(kind) = self.dataset {
            cfg = cfg.for_dataset(kind.kind());
        }
        if let Some(kind) = self.head {
            if cfg.task != Task::Detection {
                anyhow::bail!("--head {} needs --task det", kind.name());
            }
            cfg.set_detection_head(self.preset, kind);
        }
        if let Some(b) = self.lidar {
            cfg.set_lidar_backbone(self.preset, b);
        }
        if let Some(f) = self.fraction {
            cfg.fraction = f;
        }
        match self.init.as_deref() {
            None => {}
            Some("none") => cfg.init = None,
            Some(p) => cfg.init = Some(absolute(root, Path::new(p))),
        }
        if let Some(e) = self.epochs {
            cfg.train.epochs = e;
        }
        if let Some(n) = self.max_steps {
            cfg.train.max_steps = Some(n);
        }
        if let Some(s) = self.seed {
            cfg.seed = s;
        }
        if let Some(d) = self.device {
            cfg.device = d;
        }
        if let Some(r) = &self.root {
            cfg.data.root = r.clone();
        }
        if let Some(v) = &self.version {
            cfg.data.version = v.clone();
        }
        let mut cfg = cfg.with_overrides(&self.set)?;
        cfg.data.root = absolute(root, &cfg.data.root);
        cfg.data.eval_root = cfg.data.eval_root.as_deref().map(|p| absolute(root, p));
        Ok(cfg)
    }
}

fn absolute(root: &Path, p: &Path) -> PathBuf {
    if p.is_relative() {
        root.join(p)
    } else {
        p.to_path_buf()
    }
}

/// Runs `cargo xtask finetune` (data-parallel under an MPI launcher).
pub fn run(args: Args) -> anyhow::Result<()> {
    crate::util::in_launched_group("fine-tuning", |group| run_in_group(args, group))
}

fn run_in_group(args: Args, group: &Group) -> anyhow::Result<()> {
    let root = crate::util::project_root();
    let t0 = Instant::now();
    let writer = group.is_writer();
    let (mut bars, mut silent) = (Bars::default(), Silent);
    let bar: &mut dyn Observer<()> = if writer { &mut bars } else { &mut silent };
    let options = RunOptions {
        group: group.clone(),
        ..RunOptions::default()
    };
    let evaluation = if args.skip_eval {
        Evaluation::Skip
    } else {
        Evaluation::Run
    };
    let summary = if let Some(run_dir) = &args.resume {
        if writer {
            println!("resuming {}", run_dir.display());
        }
        calico_finetune::resume(run_dir, &options, evaluation, bar)
            .with_context(|| format!("resuming {}", run_dir.display()))?
    } else {
        let cfg = args.config(&root)?;
        if args.print_config {
            print!("{}", cfg.to_toml()?);
            return Ok(());
        }
        let synthetic = root.join("data").join("synthetic");
        let waymo_synthetic = root.join(calico_finetune::SYNTHETIC_WAYMO_ROOT);
        if writer && cfg.data.format == calico_data::DatasetKind::Waymo && cfg.data.root == waymo_synthetic {
            let mut sim = builtin_world(&cfg.data.version);
            sim.scenes = SYNTHETIC_WAYMO_SEGMENTS;
            let wrote =
                calico_sim::ensure_world(&sim, &waymo_synthetic, calico_data::DatasetKind::Waymo, &|_| {})
                    .with_context(|| {
                        format!(
                            "writing the synthetic Waymo world to {}",
                            waymo_synthetic.display()
                        )
                    })?;
            if wrote {
                println!(
                    "wrote the synthetic Waymo world ({SYNTHETIC_WAYMO_SEGMENTS} segments: training/, \
                     validation/) to {}",
                    waymo_synthetic.display()
                );
            }
        }
        if writer && cfg.data.root == synthetic && cfg.data.format == calico_data::DatasetKind::NuScenes {
            let sim = builtin_world(&cfg.data.version);
            let wrote =
                calico_sim::ensure_world(&sim, &synthetic, calico_data::DatasetKind::NuScenes, &|_| {})
                    .with_context(|| format!("writing the synthetic world to {}", synthetic.display()))?;
            if wrote {
                println!(
                    "wrote the synthetic world ({SYNTHETIC_SCENES} scenes) to {}",
                    synthetic.display()
                );
            }
        }
        group.barrier()?; // the world is written before any rank reads it
        let run_dir = args
            .out
            .clone()
            .unwrap_or_else(|| root.join("runs").join(cfg.run_name()));
        if writer {
            println!(
                "run folder {} ({}, task {}, {:?}, fraction {}, init {}, seed {}, {} compute threads)",
                run_dir.display(),
                cfg.data.format.name(),
                cfg.task.name(),
                cfg.modality(),
                cfg.fraction,
                cfg.init_name(),
                cfg.seed,
                calico_pretrain::compute_threads()
            );
        }
        calico_finetune::run(&cfg, &run_dir, &options, evaluation, bar)
            .with_context(|| format!("fine-tuning into {}", run_dir.display()))?
    };
    bars.finish();
    if writer {
        report(&summary, t0.elapsed().as_secs_f64());
    }
    Ok(())
}

fn report(s: &FinetuneSummary, wall_s: f64) {
    let loss = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.4}"));
    println!(
        "steps {}/{}  train {:.1} s  eval {:.1} s  first loss {}  last loss {}",
        s.end_step,
        s.total_steps,
        s.train_wall_s,
        s.eval_wall_s,
        loss(s.first_loss),
        loss(s.last_loss)
    );
    match &s.metrics {
        Some(EvalOutcome::Detection(r)) => println!(
            "NDS {:.4}  mAP {:.4}  ({} samples; {})",
            r.nds,
            r.map,
            r.samples,
            s.run_dir.join("results_nusc.json").display()
        ),
        Some(EvalOutcome::Waymo(r)) => {
            println!(
                "mAP L1 {:.4}  mAPH L1 {:.4}  mAP L2 {:.4}  mAPH L2 {:.4}  ({} frames; {})",
                r.map_l1,
                r.maph_l1,
                r.map_l2,
                r.maph_l2,
                r.num_frames,
                s.run_dir.join("results_waymo.json").display()
            );
            for class in calico_finetune::WAYMO_CLASSES {
                if let Some(c) = r.class(class) {
                    println!(
                        "  {:<10} L1 AP {:.4} APH {:.4} ({} gt)  L2 AP {:.4} APH {:.4} ({} gt)  {} predictions",
                        calico_eval::waymo::class_key(class),
                        c.l1.ap,
                        c.l1.aph,
                        c.l1.num_ground_truth,
                        c.l2.ap,
                        c.l2.aph,
                        c.l2.num_ground_truth,
                        c.l1.num_predictions
                    );
                }
            }
        }
        Some(EvalOutcome::Segmentation(r)) => {
            let per: Vec<String> = r
                .per_class
                .iter()
                .map(|c| format!("{} {:.3}", c.class, c.iou_max))
                .collect();
            println!(
                "mIoU {:.4}  ({})  ({} samples)",
                r.miou,
                per.join(", "),
                r.samples
            );
        }
        None => {}
    }
    if s.stopped {
        println!(
            "stopped early; continue with: cargo xtask finetune --resume {}",
            s.run_dir.display()
        );
    } else if s.metrics.is_some() {
        println!("metrics: {}", s.run_dir.join("metrics.json").display());
    }
    println!("loss: {}", s.run_dir.join("loss.png").display());
    println!("done in {wall_s:.1} s ({} labelled keyframes)", s.keyframes);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::parse_args;

    fn resolve(extra: &[&str], file: &Path) -> FinetuneConfig {
        let mut argv = vec!["finetune", "--config", file.to_str().unwrap_or_default()];
        argv.extend_from_slice(extra);
        parse_args::<Args>(&argv)
            .unwrap()
            .config(Path::new("/root"))
            .unwrap()
    }

    #[test]
    fn a_config_file_keeps_its_task_fraction_and_init_unless_a_flag_names_them() {
        let dir = std::env::temp_dir().join(format!("calico-xtask-ft-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut cfg = FinetuneConfig::preset(Preset::Tiny, Task::Segmentation, Modality::Lidar).unwrap();
        cfg.fraction = 0.05;
        cfg.init = Some(PathBuf::from("/runs/pre"));
        let file = dir.join("ft.toml");
        std::fs::write(&file, cfg.to_toml().unwrap()).unwrap();
        let kept = resolve(&[], &file);
        assert_eq!(
            (kept.task, kept.fraction, kept.init.clone()),
            (Task::Segmentation, 0.05, cfg.init.clone())
        );
        let flagged = resolve(&["--fraction", "0.5", "--init", "none", "--task", "det"], &file);
        assert_eq!(
            (flagged.task, flagged.fraction, flagged.init),
            (Task::Detection, 0.5, None)
        );
        assert!(flagged.model.heads.object.is_some() && flagged.model.heads.map.is_none());
        assert_eq!(kept.device, calico_train::DeviceSpec::Cpu);
        let gpu = resolve(&["--device", "cuda:2"], &file);
        assert_eq!(gpu.device, calico_train::DeviceSpec::Cuda(2));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
