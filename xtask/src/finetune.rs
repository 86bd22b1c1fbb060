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
//! Settings, later ones winning: `--preset` (or `--config FILE`) with `--task` and `--modality`, then the flags,
//! then every `--set key=value`. `--resume RUN` continues an interrupted run with its stored config.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use calico_finetune::{
    EvalOutcome, FinetuneConfig, FinetuneSummary, Observer, Preset, RunOptions, StepRecord, Task,
};
use calico_models::config::Modality;
use indicatif::{ProgressBar, ProgressStyle};

/// Scenes of the built-in synthetic world (as `cargo xtask pretrain` writes it).
const SYNTHETIC_SCENES: usize = 6;

/// Arguments of `cargo xtask finetune`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task: det (3-D detection) or seg (BEV map segmentation).
    #[arg(long, value_parser = parse_task, default_value = "det")]
    task: Task,
    /// Label fraction in (0, 1]: every round(1/F)-th scene of the training split.
    #[arg(long, default_value_t = 1.0)]
    fraction: f64,
    /// A pre-training run folder, or `none` for random initialisation.
    #[arg(long, default_value = "none")]
    init: String,
    /// Sensors: lidar, camera or fusion.
    #[arg(long, value_parser = parse_modality, default_value = "lidar")]
    modality: Modality,
    /// Preset: tiny (synthetic world, CPU) or nuscenes (BEVFusion's fine-tune defaults).
    #[arg(long, value_parser = parse_preset, default_value = "tiny")]
    preset: Preset,
    /// A full TOML config instead of the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Stop after this many steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Seed.
    #[arg(long)]
    seed: Option<u64>,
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

fn parse_preset(s: &str) -> Result<Preset, String> {
    s.parse().map_err(|e: calico_finetune::Error| e.to_string())
}

impl Args {
    fn config(&self, root: &Path) -> anyhow::Result<FinetuneConfig> {
        let mut cfg = match &self.config {
            Some(p) => FinetuneConfig::load(p)?,
            None => FinetuneConfig::preset(self.preset, self.task, self.modality)?,
        };
        cfg.fraction = self.fraction;
        cfg.init = match self.init.as_str() {
            "none" => None,
            p => Some(absolute(root, Path::new(p))),
        };
        if let Some(e) = self.epochs {
            cfg.train.epochs = e;
        }
        if let Some(n) = self.max_steps {
            cfg.train.max_steps = Some(n);
        }
        if let Some(s) = self.seed {
            cfg.seed = s;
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

/// Runs `cargo xtask finetune`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let root = crate::util::project_root();
    let t0 = Instant::now();
    let mut bar = Bar::default();
    let summary = if let Some(run_dir) = &args.resume {
        println!("resuming {}", run_dir.display());
        let options = RunOptions {
            skip_eval: args.skip_eval,
            ..Default::default()
        };
        calico_finetune::resume(run_dir, &options, &mut bar)
            .with_context(|| format!("resuming {}", run_dir.display()))?
    } else {
        let cfg = args.config(&root)?;
        if args.print_config {
            print!("{}", cfg.to_toml()?);
            return Ok(());
        }
        let synthetic = root.join("data").join("synthetic");
        if cfg.data.root == synthetic {
            let wrote = calico_pretrain::ensure_synthetic_world(
                &synthetic,
                &cfg.data.version,
                SYNTHETIC_SCENES,
                0,
                &|_| {},
            )
            .with_context(|| format!("writing the synthetic world to {}", synthetic.display()))?;
            if wrote {
                println!(
                    "wrote the synthetic world ({SYNTHETIC_SCENES} scenes) to {}",
                    synthetic.display()
                );
            }
        }
        let run_dir = args
            .out
            .clone()
            .unwrap_or_else(|| root.join("runs").join(cfg.run_name()));
        println!(
            "run folder {} (task {}, {:?}, fraction {}, init {}, seed {}, {} compute threads)",
            run_dir.display(),
            cfg.task.name(),
            cfg.modality(),
            cfg.fraction,
            cfg.init_name(),
            cfg.seed,
            calico_pretrain::compute_threads()
        );
        let options = RunOptions {
            skip_eval: args.skip_eval,
            ..Default::default()
        };
        calico_finetune::run(&cfg, &run_dir, &options, &mut bar)
            .with_context(|| format!("fine-tuning into {}", run_dir.display()))?
    };
    bar.finish();
    report(&summary, t0.elapsed().as_secs_f64());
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

/// A progress bar with loss, learning rate and frames/s.
#[derive(Default)]
pub struct Bar {
    bar: Option<ProgressBar>,
}

impl Bar {
    /// Ends the bar.
    pub fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}

impl Observer for Bar {
    fn started(&mut self, start_step: u64, total_steps: u64) {
        self.finish();
        let bar = ProgressBar::new(total_steps);
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix:>9} {bar:30} {pos}/{len} [{elapsed_precise} < {eta}] {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_prefix("finetune");
        bar.set_position(start_step);
        self.bar = Some(bar);
    }

    fn step(&mut self, r: &StepRecord) {
        if let Some(b) = &self.bar {
            b.set_position(r.step);
            b.set_message(format!(
                "loss {:.4}  lr {:.2e}  {:.2} frames/s",
                r.loss, r.lr, r.frames_per_s
            ));
        }
    }

    fn message(&mut self, text: &str) {
        match &self.bar {
            Some(b) => b.println(text),
            None => println!("{text}"),
        }
    }
}
