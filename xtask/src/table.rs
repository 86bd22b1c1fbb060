//! `cargo xtask table`: the paper's label-efficiency table (Table 1) in miniature on the synthetic world.
//!
//! Generates (once) a training world and a separate evaluation world, pre-trains every method once (fixed
//! pre-training seed), fine-tunes every row × label fraction × seed for detection and map segmentation,
//! evaluates each, and writes `table.md` (mean ± std over seeds of NDS, mAP and mIoU), `table.json`,
//! `table.png` and `table_miou.png` into the table folder (default `runs/table`, `runs/table-quick` with
//! `--quick`). Everything is cached: rerunning the command skips finished cells and resumes the rest, and the
//! reports are rewritten after every cell. `--quick` runs one fraction and one seed on a small world with very
//! short schedules (a smoke test of the whole pipeline; its numbers mean nothing).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use calico_models::config::DetectionHeadKind;
use calico_study::{Row, TableConfig, TableObserver, run_table};
use calico_train::{Observer, RunConfig, StepRecord};

/// Arguments of `cargo xtask table`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// One fraction, one seed, tiny schedules: a few minutes.
    #[arg(long)]
    quick: bool,
    /// Number of fine-tune seeds (0, 1, ...).
    #[arg(long)]
    seeds: Option<u64>,
    /// Label fractions in percent, comma-separated (`5,10,20`).
    #[arg(long, value_delimiter = ',')]
    fractions: Option<Vec<f64>>,
    /// Tasks, comma-separated (`det,seg`; default both), e.g. `--tasks det` with a longer detection budget.
    #[arg(long, value_delimiter = ',')]
    tasks: Option<Vec<calico_finetune::Task>>,
    /// Rows, comma-separated folder names (`rand-l,prc,rand-lc,calico`; default the paper's eight, in table
    /// order; the ablation rows `prc-randc`, `rand-c`, `rad-c` run only when named).
    #[arg(long, value_delimiter = ',', value_parser = parse_row)]
    rows: Option<Vec<Row>>,
    /// Detection head of the detection cells: centerpoint (default) or transfusion.
    #[arg(long, value_parser = parse_head)]
    head: Option<DetectionHeadKind>,
    /// LiDAR encoder of every pre-training and cell: pointpillars (default) or voxelnet (the tiny VoxelNet on
    /// the table's 64 x 64 grid).
    #[arg(long, value_parser = crate::util::parse_lidar)]
    lidar: Option<calico_models::lidar::LidarBackbone>,
    /// Table folder (default `runs/table`, or `runs/table-quick`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Scenes of the generated training world (default 21: 5 % labels is then one scene).
    #[arg(long)]
    train_scenes: Option<usize>,
    /// Scenes of the generated evaluation world (default 5).
    #[arg(long)]
    val_scenes: Option<usize>,
    /// LiDAR detection limit of both generated worlds: the range (m) at which a 10 % reflective target still
    /// returns (default: none, every hit returns; see `cargo xtask synth --lidar-range-10pct-m`).
    #[arg(long)]
    lidar_range_10pct_m: Option<f32>,
    /// LiDAR reflectivity of car paint in both generated worlds (default uniform; by-colour: dark cars reflect
    /// less, see `cargo xtask synth --car-paint`).
    #[arg(long, value_enum)]
    car_paint: Option<crate::synth::Paint>,
    /// Extra overrides of every fine-tune (`--set-finetune train.max_steps=40`).
    #[arg(long = "set-finetune", value_name = "KEY=VALUE")]
    set_finetune: Vec<String>,
    /// Extra overrides of every pre-training (`--set-pretrain loss.prc_tau=0.2`).
    #[arg(long = "set-pretrain", value_name = "KEY=VALUE")]
    set_pretrain: Vec<String>,
    /// Device of every pre-training and fine-tune: cpu (default), cuda:N or cuda (needs the `cuda` feature). It is
    /// part of the table's recipe (a table folder holds the runs of one device).
    #[arg(long, value_parser = crate::util::parse_device)]
    device: Option<calico_train::DeviceSpec>,
    /// Print the resolved table config and exit.
    #[arg(long)]
    print_config: bool,
    /// Instead of the cells: the robustness comparison (spoofing ASR, mCE) of Rand. Init., PRC, PRC + BEVDistill
    /// and CALICO in the table folder (plan: `<out>/robustness.toml`); writes robustness.{md,json,png}.
    #[arg(long)]
    robustness: bool,
}

fn parse_row(s: &str) -> Result<Row, String> {
    Row::from_name(s).map_err(|e| e.to_string())
}

fn parse_head(s: &str) -> Result<DetectionHeadKind, String> {
    s.parse().map_err(|e: calico_models::Error| e.to_string())
}

struct Log {
    t0: Instant,
}

impl Observer<()> for Log {
    fn step(&mut self, r: &StepRecord<()>) {
        if r.step == 1 || r.step.is_multiple_of(10) || r.step == r.total_steps {
            println!(
                "    step {:>3}/{} loss {:.4} lr {:.2e} {:.2} frames/s",
                r.step, r.total_steps, r.loss, r.lr, r.frames_per_s
            );
        }
    }

    fn message(&mut self, text: &str) {
        println!("    {text}");
    }
}

impl TableObserver for Log {
    fn section(&mut self, text: &str) {
        println!("[{:>7.1} s] {text}", self.t0.elapsed().as_secs_f64());
    }
}

/// The table config the flags describe (the preset, then seeds, fractions, tasks and overrides), validated.
fn table_config(args: &Args) -> anyhow::Result<TableConfig> {
    let mut cfg = if args.quick {
        TableConfig::quick()
    } else {
        TableConfig::tiny()
    };
    if let Some(n) = args.seeds {
        cfg.seeds = (0..n).collect();
    }
    if let Some(f) = &args.fractions {
        cfg.fractions = f.iter().map(|p| p / 100.0).collect();
    }
    if let Some(t) = &args.tasks {
        cfg.tasks = t.clone();
    }
    if let Some(r) = &args.rows {
        cfg.rows = r.clone();
    }
    if let Some(h) = args.head {
        cfg.det_head = h;
    }
    if let Some(b) = args.lidar {
        cfg.lidar = b;
    }
    if let Some(n) = args.train_scenes {
        cfg.world.train_scenes = n;
    }
    if let Some(n) = args.val_scenes {
        cfg.world.val_scenes = n;
    }
    if args.lidar_range_10pct_m.is_some() {
        cfg.world.lidar_range_10pct_m = args.lidar_range_10pct_m;
    }
    if let Some(p) = args.car_paint {
        cfg.world.car_paint = p.car_paint();
    }
    if let Some(d) = args.device {
        cfg.pretrain_overrides.push(format!("device=\"{d}\""));
        cfg.finetune_overrides.push(format!("device=\"{d}\""));
    }
    cfg.finetune_overrides.extend(args.set_finetune.iter().cloned());
    cfg.pretrain_overrides.extend(args.set_pretrain.iter().cloned());
    cfg.validate()?;
    Ok(cfg)
}

/// Runs `cargo xtask table`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let root = crate::util::project_root();
    let cfg = table_config(&args)?;
    if args.print_config {
        print!("{}", cfg.to_toml()?);
        return Ok(());
    }
    let out = args.out.clone().unwrap_or_else(|| {
        root.join("runs")
            .join(if args.quick { "table-quick" } else { "table" })
    });
    if args.robustness {
        println!(
            "{}",
            calico_study::robustness::run_comparison(&cfg, &out, &mut Log { t0: Instant::now() })?
        );
        return Ok(());
    }
    println!(
        "table folder {} ({} rows x {} fractions x {} seeds x {} tasks = {} cells, {} compute threads)",
        out.display(),
        cfg.rows.len(),
        cfg.fractions.len(),
        cfg.seeds.len(),
        cfg.tasks.len(),
        cfg.cells().len(),
        calico_pretrain::compute_threads()
    );
    let t0 = Instant::now();
    let mut log = Log { t0 };
    let s = run_table(&cfg, &out, &mut log)
        .with_context(|| format!("building the table in {}", out.display()))?;
    let text = std::fs::read_to_string(out.join("table.md")).unwrap_or_default();
    println!("\n{text}");
    let (train_s, eval_s): (f64, f64) = s
        .cells
        .iter()
        .fold((0.0, 0.0), |(a, b), c| (a + c.train_s, b + c.eval_s));
    println!(
        "worlds {:.1} s, pre-training {:.1} s, fine-tuning {:.1} s (cells: train {:.1} s, eval {:.1} s in all), total {:.1} s",
        s.world_s, s.pretrain_s, s.finetune_s, train_s, eval_s, s.wall_s
    );
    println!("table: {}", out.join("table.md").display());
    println!(
        "plots: {} {}",
        out.join("table.png").display(),
        out.join("table_miou.png").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::parse_args;
    use calico_finetune::Task;

    fn config(flags: &[&str]) -> anyhow::Result<TableConfig> {
        let mut argv = vec!["table"];
        argv.extend_from_slice(flags);
        table_config(&parse_args::<Args>(&argv)?)
    }

    #[test]
    fn flags_pick_tasks_fractions_seeds_and_extend_the_overrides() {
        let cfg = config(&[
            "--tasks",
            "det",
            "--fractions",
            "5",
            "--seeds",
            "2",
            "--set-finetune",
            "train.max_steps=600",
        ])
        .unwrap();
        assert_eq!(cfg.tasks, vec![Task::Detection]);
        assert_eq!(
            (cfg.fractions.clone(), cfg.seeds.clone()),
            (vec![0.05], vec![0, 1])
        );
        assert_eq!(
            cfg.finetune_overrides.last().map(String::as_str),
            Some("train.max_steps=600")
        );
        assert_eq!(config(&[]).unwrap(), TableConfig::tiny());
        assert!(config(&["--tasks", "det,seg"]).unwrap().tasks.len() == 2);
        assert!(config(&["--tasks", "classification"]).is_err());
        assert_eq!(config(&[]).unwrap().det_head, DetectionHeadKind::CenterPoint);
        let tf = config(&["--head", "transfusion"]).unwrap();
        assert_eq!(tf.det_head, DetectionHeadKind::TransFusion);
        assert!(config(&["--head", "fcos"]).is_err());
        let vox = config(&["--lidar", "voxelnet"]).unwrap();
        assert_eq!(vox.lidar, calico_models::lidar::LidarBackbone::VoxelNet);
        assert!(
            !vox.shares_runs_with(&TableConfig::tiny()),
            "other pre-training runs"
        );
        assert!(config(&["--lidar", "pillars"]).is_err());
        let rows = config(&["--rows", "rand-l,calico"]).unwrap().rows;
        assert_eq!(rows, vec![Row::RandLidar, Row::Calico]);
        assert!(config(&["--rows", "rand-l,simclr"]).is_err());
        let big = config(&["--train-scenes", "100", "--val-scenes", "20"]).unwrap();
        assert_eq!((big.world.train_scenes, big.world.val_scenes), (100, 20));
        assert_eq!(
            big.world.keyframes_per_scene,
            TableConfig::tiny().world.keyframes_per_scene
        );
        assert!(config(&["--train-scenes", "1"]).is_err(), "validated");
        let weak = config(&["--lidar-range-10pct-m", "25"]).unwrap();
        assert_eq!(weak.world.lidar_range_10pct_m, Some(25.0));
        assert!(!weak.shares_runs_with(&TableConfig::tiny()), "another world");
        assert!(config(&["--lidar-range-10pct-m", "-3"]).is_err(), "validated");
        let dark = config(&["--car-paint", "by-colour"]).unwrap();
        assert_eq!(dark.world.car_paint, calico_sim::config::CarPaint::ByColour);
        assert!(!dark.shares_runs_with(&TableConfig::tiny()), "another world");
        let gpu = config(&["--device", "cuda:1"]).unwrap();
        let out = std::path::Path::new("/tables/t");
        let pre = gpu.pretrain_config(calico_pretrain::Method::Calico, out).unwrap();
        let cell = gpu
            .finetune_config(out, Row::Calico, Task::Detection, 0.05, 0)
            .unwrap();
        let cuda1 = calico_train::DeviceSpec::Cuda(1);
        assert_eq!((pre.device, cell.device), (cuda1, cuda1));
        assert!(!gpu.shares_runs_with(&TableConfig::tiny()), "another device");
        assert!(config(&["--device", "gpu"]).is_err());
    }
}
