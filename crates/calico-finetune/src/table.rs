//! The label-efficiency table (the paper's Table 1 in miniature) on the synthetic world: every pre-training
//! method once, then a fine-tune of every row × label fraction × seed for detection and segmentation, and the
//! mean ± spread of NDS, mAP and mIoU over the seeds.
//!
//! Layout of the table folder (every step is cached: a finished world, pre-training stage or cell is never
//! recomputed, an interrupted one resumes from its last checkpoint):
//!
//! ```text
//! <out>/table.toml                    the resolved TableConfig (checked on reuse)
//! <out>/world-train, <out>/world-val  the two generated datasets (pre-training never sees the val world)
//! <out>/pretrain/<method>/            one calico-pretrain run per method
//! <out>/cells/<row>-<task>-f<fraction>-s<seed>/   one fine-tune run folder per cell
//! <out>/table.md, table.json, table.png, table_miou.png   rewritten after every cell
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_models::config::{DetectionHeadKind, Modality};
use calico_models::lidar::OutGrid;
use calico_pretrain::{Method, PretrainConfig, Stage};
use calico_sim::config::CarPaint;
use serde::{Deserialize, Serialize};

use crate::config::{FinetuneConfig, Preset, Task};
use crate::error::{Error, Result, io_err};
use crate::predict::EvalOutcome;
use crate::table_report::{CellResult, write_reports};
use crate::train::{Observer, RunOptions};

/// A row of the table: an initialisation and the modality fine-tuned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Row {
    /// Random init, LiDAR only.
    #[serde(rename = "rand-l")]
    RandLidar,
    /// PointContrast pre-training, LiDAR only.
    #[serde(rename = "pointcontrast")]
    PointContrast,
    /// PLRC with grid regions, LiDAR only.
    #[serde(rename = "plrc-grid")]
    PlrcGrid,
    /// PRC (CALICO's stage 1), LiDAR only.
    #[serde(rename = "prc")]
    Prc,
    /// Random init, camera + LiDAR.
    #[serde(rename = "rand-lc")]
    RandFusion,
    /// PRC LiDAR + BEVDistill camera, fused.
    #[serde(rename = "prc-bevdistill")]
    PrcBevDistill,
    /// SimIPU, fused.
    #[serde(rename = "simipu")]
    SimIpu,
    /// CALICO (PRC + RAD), fused.
    #[serde(rename = "calico")]
    Calico,
    /// PRC LiDAR + a random camera branch, fused: CALICO without RAD, which isolates what RAD adds.
    #[serde(rename = "prc-randc")]
    PrcRandCamera,
    /// Random init, camera only.
    #[serde(rename = "rand-c")]
    RandCamera,
    /// RAD (CALICO's stage 2) camera encoder, camera only: RAD's effect without a LiDAR branch to mask it.
    #[serde(rename = "rad-c")]
    RadCamera,
}

impl Row {
    /// Every row, in table order.
    pub const ALL: [Row; 8] = [
        Row::RandLidar,
        Row::PointContrast,
        Row::PlrcGrid,
        Row::Prc,
        Row::RandFusion,
        Row::SimIpu,
        Row::PrcBevDistill,
        Row::Calico,
    ];

    /// Rows outside the paper's table, for ablations: never run unless `--rows` names them.
    pub const EXTRA: [Row; 3] = [Row::PrcRandCamera, Row::RandCamera, Row::RadCamera];

    /// Folder-name form.
    pub fn name(self) -> &'static str {
        match self {
            Row::RandLidar => "rand-l",
            Row::PointContrast => "pointcontrast",
            Row::PlrcGrid => "plrc-grid",
            Row::Prc => "prc",
            Row::RandFusion => "rand-lc",
            Row::PrcBevDistill => "prc-bevdistill",
            Row::SimIpu => "simipu",
            Row::Calico => "calico",
            Row::PrcRandCamera => "prc-randc",
            Row::RandCamera => "rand-c",
            Row::RadCamera => "rad-c",
        }
    }

    /// The row of a folder-name form (`rand-l`, `prc`, `calico`, ..., or an [`Row::EXTRA`] row).
    pub fn from_name(name: &str) -> Result<Row> {
        let every = || Row::ALL.into_iter().chain(Row::EXTRA);
        every().find(|r| r.name() == name).ok_or_else(|| {
            let names: Vec<&str> = every().map(|r| r.name()).collect();
            Error::InvalidArgument(format!(
                "unknown table row {name:?} (expected one of {})",
                names.join(", ")
            ))
        })
    }

    /// The paper's row label.
    pub fn label(self) -> &'static str {
        match self {
            Row::RandLidar => "Rand. Init. (L)",
            Row::PointContrast => "PointContrast (L)",
            Row::PlrcGrid => "PLRC-grid (L)",
            Row::Prc => "PRC (L)",
            Row::RandFusion => "Rand. Init. (L+C)",
            Row::PrcBevDistill => "PRC + BEVDistill (L+C)",
            Row::SimIpu => "SimIPU (L+C)",
            Row::Calico => "CALICO (L+C)",
            Row::PrcRandCamera => "PRC + Rand. Init. (L+C)",
            Row::RandCamera => "Rand. Init. (C)",
            Row::RadCamera => "RAD (C)",
        }
    }

    /// The fine-tuned modality.
    pub fn modality(self) -> Modality {
        match self {
            Row::RandLidar | Row::PointContrast | Row::PlrcGrid | Row::Prc => Modality::Lidar,
            Row::RandCamera | Row::RadCamera => Modality::Camera,
            _ => Modality::Fusion,
        }
    }

    /// The pre-training run whose encoders initialise the row (`None`: random). PRC (L) uses the LiDAR stage
    /// of the CALICO run (its stage 1 is PRC), RAD (C) its camera stage; PRC + Rand. Init. (L+C) a PRC-only
    /// run (a copy of that stage), so the camera branch starts random.
    pub fn method(self) -> Option<Method> {
        match self {
            Row::RandLidar | Row::RandFusion | Row::RandCamera => None,
            Row::PointContrast => Some(Method::PointContrast),
            Row::PlrcGrid => Some(Method::PlrcGrid),
            Row::Prc | Row::Calico | Row::RadCamera => Some(Method::Calico),
            Row::PrcRandCamera => Some(Method::Prc),
            Row::PrcBevDistill => Some(Method::PrcBevDistill),
            Row::SimIpu => Some(Method::SimIpu),
        }
    }
}

/// The synthetic datasets of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableWorld {
    /// Scenes of the training world (its last scene is the sim's one `synth_val` scene and stays unused by the
    /// fine-tunes; pre-training uses all of them).
    pub train_scenes: usize,
    /// Scenes of the evaluation world (all in `synth_val`).
    pub val_scenes: usize,
    /// Keyframes per scene (2 Hz).
    pub keyframes_per_scene: usize,
    /// Seed of the training world; the evaluation world uses `seed + 1` (another town).
    pub seed: u64,
    /// The LiDAR's detection limit in both worlds
    /// ([`calico_sim::config::LidarConfig::detection_range_10pct_m`]; absent: none, every hit returns).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar_range_10pct_m: Option<f32>,
    /// Car paint reflectivity in both worlds ([`calico_sim::config::CarPaint`]; absent: uniform).
    #[serde(default, skip_serializing_if = "CarPaint::is_uniform")]
    pub car_paint: CarPaint,
}

/// The encoder geometry of the table (pre-training and fine-tuning alike): the tiny encoders on a 64 x 64 grid
/// of 1.6 m cells over ±51.2 m (a quarter of the tiny preset's cells, so the whole table fits in about an
/// hour on two cores: `docs/results/label-efficiency-default-table.md`), the camera BEV on the LiDAR grid (no
/// BEV downsample) as a fusion model needs.
pub const TABLE_GEOMETRY: [&str; 5] = [
    "lidar.voxelize.pillar_m=1.6",
    "lidar.voxelize.max_pillars=4096",
    "camera.vtransform.grid.x_bound_m=[-51.2, 51.2, 1.6]",
    "camera.vtransform.grid.y_bound_m=[-51.2, 51.2, 1.6]",
    "camera.vtransform.downsample=1",
];

/// The map head's output grid of the table: ±50 m in 64 x 64 cells.
pub fn table_map_grid() -> OutGrid {
    OutGrid {
        x_range_m: [-50.0, 50.0],
        y_range_m: [-50.0, 50.0],
        cell_m: 1.5625,
        nx: 64,
        ny: 64,
    }
}

/// Everything that determines a table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableConfig {
    /// The datasets.
    pub world: TableWorld,
    /// Seed of every pre-training run (shared by all fine-tune seeds).
    pub pretrain_seed: u64,
    /// Overrides on [`PretrainConfig::tiny`] for every method (data paths are set by the table).
    pub pretrain_overrides: Vec<String>,
    /// Overrides on the tiny fine-tune preset of every cell (data paths, task, init, seed set by the table).
    pub finetune_overrides: Vec<String>,
    /// Label fractions (columns).
    pub fractions: Vec<f64>,
    /// Fine-tune seeds per cell.
    pub seeds: Vec<u64>,
    /// Rows.
    pub rows: Vec<Row>,
    /// Tasks.
    pub tasks: Vec<Task>,
    /// The detection head of the detection cells (table folders written before this key existed used
    /// TransFusion, so that is what a missing key means).
    #[serde(default = "transfusion")]
    pub det_head: DetectionHeadKind,
}

fn transfusion() -> DetectionHeadKind {
    DetectionHeadKind::TransFusion
}

impl TableConfig {
    /// Whether `self` and `other` share their worlds, pre-training runs and cell recipe, so that one table
    /// folder can hold both: they may differ only in which cells they list (rows, fractions, seeds, tasks).
    /// Each cell's own `config.toml` is still checked before a finished cell is reused.
    pub fn shares_runs_with(&self, other: &TableConfig) -> bool {
        let cells_of = |c: &TableConfig| TableConfig {
            fractions: Vec::new(),
            seeds: Vec::new(),
            rows: Vec::new(),
            tasks: Vec::new(),
            ..c.clone()
        };
        cells_of(self) == cells_of(other)
    }

    /// The full table of `cargo xtask table`, sized to take about an hour on two cores
    /// (`docs/results/label-efficiency-default-table.md`):
    /// 21 + 5 scenes of 4 keyframes, 5 / 10 / 20 % labels (1 / 2 / 4 scenes), 3 seeds, 200 + 150
    /// pre-training steps per method (precise BN at the end of each stage), 40 fine-tune steps per cell at
    /// lr 5e-3 with precise BN on 16 batches before the evaluation.
    pub fn tiny() -> Self {
        TableConfig {
            world: TableWorld {
                train_scenes: 21,
                val_scenes: 5,
                keyframes_per_scene: 4,
                seed: 0,
                lidar_range_10pct_m: None,
                car_paint: CarPaint::Uniform,
            },
            pretrain_seed: 0,
            pretrain_overrides: [
                TABLE_GEOMETRY.as_slice(),
                &[
                    "prc.epochs=5",
                    "rad.epochs=4",
                    "prc.max_steps=200",
                    "rad.max_steps=150",
                    "prc.checkpoint_every_steps=50",
                    "rad.checkpoint_every_steps=50",
                ],
            ]
            .concat()
            .iter()
            .map(|s| s.to_string())
            .collect(),
            finetune_overrides: vec![
                "train.epochs=1".into(),
                "train.min_steps=40".into(),
                "train.max_steps=40".into(),
                "train.optim.lr=5e-3".into(),
                "train.schedule.warmup_steps=4".into(),
                "train.checkpoint_every_steps=20".into(),
                "train.precise_bn_batches=16".into(),
            ],
            fractions: vec![0.05, 0.1, 0.2],
            seeds: vec![0, 1, 2],
            rows: Row::ALL.to_vec(),
            tasks: vec![Task::Detection, Task::Segmentation],
            det_head: crate::config::TINY_DETECTION_HEAD,
        }
    }

    /// `--quick`: one fraction (5 %) and one seed, a small world and very short schedules (a smoke run of
    /// every step in a few minutes; its numbers mean nothing).
    pub fn quick() -> Self {
        TableConfig {
            world: TableWorld {
                train_scenes: 3,
                val_scenes: 1,
                keyframes_per_scene: 2,
                seed: 0,
                lidar_range_10pct_m: None,
                car_paint: CarPaint::Uniform,
            },
            pretrain_overrides: [
                TABLE_GEOMETRY.as_slice(),
                &[
                    "prc.epochs=1",
                    "rad.epochs=1",
                    "prc.max_steps=2",
                    "rad.max_steps=2",
                ],
            ]
            .concat()
            .iter()
            .map(|s| s.to_string())
            .collect(),
            finetune_overrides: vec![
                "train.epochs=1".into(),
                "train.min_steps=2".into(),
                "train.max_steps=2".into(),
            ],
            fractions: vec![0.5],
            seeds: vec![0],
            ..Self::tiny()
        }
    }

    /// Parses and checks a TOML document.
    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Self> {
        calico_train::config::from_toml_str(text, origin, Self::validate)
    }

    /// The config as TOML.
    pub fn to_toml(&self) -> Result<String> {
        Ok(calico_train::config::to_toml(self)?)
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        let w = &self.world;
        if w.train_scenes < 2 || w.val_scenes == 0 || w.keyframes_per_scene == 0 {
            return Err(Error::InvalidArgument(
                "table world: at least 2 train scenes, 1 val scene and 1 keyframe per scene".into(),
            ));
        }
        if let Some(r) = w.lidar_range_10pct_m
            && !(r > 1.0 && r <= 1000.0)
        {
            return Err(Error::InvalidArgument(
                "table world: lidar_range_10pct_m must be in (1, 1000] m".into(),
            ));
        }
        if self.fractions.iter().any(|f| !(*f > 0.0 && *f <= 1.0)) || self.fractions.is_empty() {
            return Err(Error::InvalidArgument("table fractions must be in (0, 1]".into()));
        }
        if self.seeds.is_empty() || self.rows.is_empty() || self.tasks.is_empty() {
            return Err(Error::InvalidArgument("table needs seeds, rows and tasks".into()));
        }
        Ok(())
    }

    /// The pre-training methods the rows need, in run order (CALICO first: PRC + BEVDistill reuses its PRC
    /// stage).
    pub fn methods(&self) -> Vec<Method> {
        let mut out: Vec<Method> = Vec::new();
        let mut rows = self.rows.clone();
        rows.sort_by_key(|r| r.method() != Some(Method::Calico));
        for m in rows.iter().filter_map(|r| r.method()) {
            if !out.contains(&m) {
                out.push(m);
            }
        }
        out
    }

    /// The pre-training config of `method` with the datasets under `out`.
    pub fn pretrain_config(&self, method: Method, out: &Path) -> Result<PretrainConfig> {
        let mut sets = self.pretrain_overrides.clone();
        sets.push(format!("method=\"{}\"", method.name()));
        sets.push(format!("seed={}", self.pretrain_seed));
        let mut cfg = PretrainConfig::tiny().with_overrides(&sets)?;
        cfg.data.root = out.join("world-train");
        Ok(cfg)
    }

    /// The fine-tune config of one cell.
    pub fn finetune_config(
        &self,
        out: &Path,
        row: Row,
        task: Task,
        fraction: f64,
        seed: u64,
    ) -> Result<FinetuneConfig> {
        let mut cfg = FinetuneConfig::preset(Preset::Tiny, task, row.modality())?;
        cfg.set_detection_head(Preset::Tiny, self.det_head);
        // Checked once, below, with the pre-training's encoders in place: an override of the image size
        // (`data.image_train.final_size_wh_px`) must meet the pre-training's camera, not the preset's.
        let mut cfg =
            calico_train::config::with_overrides(&cfg, &self.finetune_overrides, |_| Ok::<(), Error>(()))?;
        // The encoders are exactly the pre-training runs' (same config object), whatever the row.
        let pre = self.pretrain_config(Method::Calico, out)?;
        if cfg.model.lidar.is_some() {
            cfg.model.lidar = Some(pre.lidar.clone());
        }
        if cfg.model.camera.is_some() {
            cfg.model.camera = Some(pre.camera.clone());
        }
        if let Some(map) = cfg.model.heads.map.as_mut() {
            map.output_grid = table_map_grid();
        }
        cfg.seed = seed;
        cfg.fraction = fraction;
        cfg.init = row.method().map(|m| out.join("pretrain").join(m.name()));
        cfg.data.root = out.join("world-train");
        cfg.data.eval_root = Some(out.join("world-val"));
        cfg.data.train_split = "synth_train".into();
        cfg.data.eval_split = "synth_val".into();
        cfg.validate()?;
        Ok(cfg)
    }

    /// Every cell `(row, task, fraction, seed)` in run order: fraction-major, so a partial table has whole
    /// columns.
    pub fn cells(&self) -> Vec<(Row, Task, f64, u64)> {
        let mut out = Vec::new();
        for &f in &self.fractions {
            for &seed in &self.seeds {
                for &task in &self.tasks {
                    for &row in &self.rows {
                        out.push((row, task, f, seed));
                    }
                }
            }
        }
        out
    }
}

/// The folder of a cell.
pub fn cell_dir(out: &Path, row: Row, task: Task, fraction: f64, seed: u64) -> PathBuf {
    out.join("cells")
        .join(format!("{}-{}-f{fraction}-s{seed}", row.name(), task.name()))
}

/// Progress of a table run.
pub trait TableObserver: Observer {
    /// A phase starts (`world`, `pretrain <method>`, `cell i/n ...`).
    fn phase(&mut self, _text: &str) {}
}

/// What a table run did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableSummary {
    /// The table folder.
    pub out: PathBuf,
    /// Cells evaluated (now or before).
    pub cells: Vec<CellResult>,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
    /// Seconds spent generating worlds, pre-training, fine-tuning (training + evaluation) in this invocation.
    pub world_s: f64,
    /// Pre-training seconds.
    pub pretrain_s: f64,
    /// Fine-tuning seconds (cells computed now).
    pub finetune_s: f64,
}

/// Runs (or continues) the whole table in `out`.
pub fn run_table(cfg: &TableConfig, out: &Path, observer: &mut dyn TableObserver) -> Result<TableSummary> {
    cfg.validate()?;
    let t0 = Instant::now();
    std::fs::create_dir_all(out).map_err(io_err("create folder", out))?;
    let cfg_path = out.join("table.toml");
    if cfg_path.exists() {
        let text = std::fs::read_to_string(&cfg_path).map_err(io_err("read", &cfg_path))?;
        let stored = TableConfig::from_toml_str(&text, &cfg_path)?;
        if !stored.shares_runs_with(cfg) {
            return Err(Error::Run {
                path: out.to_path_buf(),
                reason: "table.toml differs from this table's config in the world, the pre-training, the \
                         fine-tune overrides or the head; pick another --out"
                    .into(),
            });
        }
        if &stored != cfg {
            // Same shared runs, another set of cells (more seeds, rows, fractions or tasks): the table grows.
            calico_train::write_atomic(&cfg_path, cfg.to_toml()?.as_bytes())?;
        }
    } else {
        calico_train::write_atomic(&cfg_path, cfg.to_toml()?.as_bytes())?;
    }
    let t = Instant::now();
    observer.phase("synthetic worlds");
    ensure_worlds(cfg, out, observer)?;
    let world_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    for m in cfg.methods() {
        observer.phase(&format!("pre-training {}", m.name()));
        pretrain(cfg, m, out)?;
    }
    let pretrain_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let cells = cfg.cells();
    let mut results: Vec<CellResult> = Vec::new();
    for (i, &(row, task, fraction, seed)) in cells.iter().enumerate() {
        observer.phase(&format!(
            "cell {}/{}: {} {} f{fraction} s{seed}",
            i + 1,
            cells.len(),
            row.label(),
            task.name()
        ));
        let r = run_cell(cfg, out, row, task, fraction, seed, observer)?;
        results.push(r);
        write_reports(cfg, out, &results)?;
    }
    Ok(TableSummary {
        out: out.to_path_buf(),
        cells: results,
        wall_s: t0.elapsed().as_secs_f64(),
        world_s,
        pretrain_s,
        finetune_s: t.elapsed().as_secs_f64(),
    })
}

fn ensure_worlds(cfg: &TableConfig, out: &Path, observer: &mut dyn TableObserver) -> Result<()> {
    let w = &cfg.world;
    // Train world: one val scene only (the sim always keeps one), so 1/f scenes of `synth_train` exist.
    for (name, scenes, val_every, seed) in [
        ("world-train", w.train_scenes, w.train_scenes + 1, w.seed),
        ("world-val", w.val_scenes, 1, w.seed + 1),
    ] {
        let root = out.join(name);
        if root.join("v1.0-trainval").join("sample.json").is_file() {
            continue;
        }
        let mut sim = calico_sim::SimConfig::tiny();
        sim.scenes = scenes;
        sim.keyframes_per_scene = w.keyframes_per_scene;
        sim.val_every = val_every;
        sim.seed = seed;
        sim.lidar.detection_range_10pct_m = w.lidar_range_10pct_m;
        sim.traffic.car_paint = w.car_paint;
        let t = Instant::now();
        let tmp = out.join(format!(".{name}.tmp-{}", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io_err("remove", &tmp))?;
        }
        calico_sim::generate(&sim, &tmp, &|_| {})?;
        std::fs::rename(&tmp, &root).map_err(io_err("rename", &root))?;
        observer.message(&format!(
            "wrote {} ({scenes} scenes x {} keyframes) in {:.1} s",
            root.display(),
            w.keyframes_per_scene,
            t.elapsed().as_secs_f64()
        ));
    }
    Ok(())
}

/// Runs (or resumes, or finds finished) the pre-training of `method`. PRC and PRC + BEVDistill start from a
/// copy of the CALICO run's PRC stage: that stage depends only on the seed, the data and the PRC settings,
/// which the runs share, so the copy is exactly what the run would compute.
fn pretrain(cfg: &TableConfig, method: Method, out: &Path) -> Result<()> {
    let pcfg = cfg.pretrain_config(method, out)?;
    let dir = out.join("pretrain").join(method.name());
    let finished = method
        .stages()
        .iter()
        .all(|&s| crate::model::stage_checkpoint(&dir, s).is_file());
    if finished {
        return Ok(());
    }
    if matches!(method, Method::Prc | Method::PrcBevDistill) {
        let src = out
            .join("pretrain")
            .join(Method::Calico.name())
            .join(Stage::Prc.name());
        let dst = dir.join(Stage::Prc.name());
        if src.join("checkpoints").join("final.safetensors").is_file() && !dst.exists() {
            copy_stage(&src, &dst)?;
        }
    }
    let options = calico_pretrain::RunOptions {
        resume: true,
        ..Default::default()
    };
    calico_pretrain::run(&pcfg, &dir, &options, &mut calico_pretrain::Silent)?;
    Ok(())
}

fn copy_stage(src: &Path, dst: &Path) -> Result<()> {
    std::fs::create_dir_all(dst.join("checkpoints")).map_err(io_err("create folder", dst))?;
    for rel in ["metrics.jsonl", "loss.png", "checkpoints/final.safetensors"] {
        let (a, b) = (src.join(rel), dst.join(rel));
        if a.is_file() {
            let bytes = std::fs::read(&a).map_err(io_err("read", &a))?;
            calico_train::write_atomic(&b, &bytes)?;
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn run_cell(
    cfg: &TableConfig,
    out: &Path,
    row: Row,
    task: Task,
    fraction: f64,
    seed: u64,
    observer: &mut dyn TableObserver,
) -> Result<CellResult> {
    let dir = cell_dir(out, row, task, fraction, seed);
    let fcfg = cfg.finetune_config(out, row, task, fraction, seed)?;
    if let Some(r) = CellResult::read(&dir, row, task, fraction, seed)? {
        // A finished cell counts only if it ran this table's config (the presets may have changed since).
        if !same_run(&FinetuneConfig::load(&dir.join("config.toml"))?, &fcfg) {
            return Err(Error::Run {
                path: dir,
                reason: "holds a finished cell whose config.toml differs from this table's (the presets \
                         changed since it ran); move the cell away or pick another --out"
                    .into(),
            });
        }
        return Ok(r);
    }
    let options = RunOptions {
        resume: true,
        ..Default::default()
    };
    let s = crate::train::run(&fcfg, &dir, &options, observer)?;
    let metrics = s.metrics.ok_or_else(|| Error::Run {
        path: dir.clone(),
        reason: "finished without metrics".into(),
    })?;
    Ok(CellResult::new(
        row,
        task,
        fraction,
        seed,
        &metrics,
        s.train_wall_s,
        s.eval_wall_s,
        s.last_loss,
    ))
}

/// Whether two fine-tune configs describe the same run: equal once their dataset and pre-training paths are
/// resolved (a cell fine-tuned with `--config` records absolute paths, the table relative ones).
fn same_run(a: &FinetuneConfig, b: &FinetuneConfig) -> bool {
    let resolved = |c: &FinetuneConfig| {
        let canon = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
        let mut c = c.clone();
        c.data.root = canon(&c.data.root);
        c.data.eval_root = c.data.eval_root.as_deref().map(canon);
        c.init = c.init.as_deref().map(canon);
        c
    };
    a == b || resolved(a) == resolved(b)
}

/// The `(NDS, mAP)` or mIoU of an outcome, as table values.
pub(crate) fn outcome_values(m: &EvalOutcome) -> (Option<f64>, Option<f64>, Option<f64>) {
    let (nds, map) = m.detection().map_or((None, None), |(n, a)| (Some(n), Some(a)));
    (nds, map, m.miou())
}
