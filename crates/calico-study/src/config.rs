//! The label-efficiency table's config: its rows (an initialisation and the modality fine-tuned), its
//! synthetic worlds, the encoder geometry shared by its pre-training and fine-tuning, and the config of every
//! pre-training run and every cell.

use std::path::{Path, PathBuf};

use calico_finetune::{FinetuneConfig, Preset, Task};
use calico_models::config::{DetectionHeadKind, Modality};
use calico_models::lidar::{LidarBackbone, OutGrid};
use calico_pretrain::{Method, PretrainConfig};
use calico_sim::config::CarPaint;
use calico_train::RunConfig as _;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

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
    /// The LiDAR encoder of every pre-training run and cell (`pointpillars`, the default and what a table folder
    /// written before this key existed used, or `voxelnet`: the tiny VoxelNet on the table's 64 x 64 grid).
    #[serde(default, skip_serializing_if = "is_pointpillars")]
    pub lidar: LidarBackbone,
}

fn is_pointpillars(b: &LidarBackbone) -> bool {
    *b == LidarBackbone::PointPillars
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
            det_head: calico_finetune::TINY_DETECTION_HEAD,
            lidar: LidarBackbone::PointPillars,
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

    /// The simulator config of the training world: one val scene only (the sim always keeps one), so 1/f
    /// scenes of `synth_train` exist.
    pub fn train_world(&self) -> calico_sim::SimConfig {
        self.world_sim(
            self.world.train_scenes,
            self.world.train_scenes + 1,
            self.world.seed,
        )
    }

    /// The simulator config of the evaluation world (another town: seed + 1; every scene in `synth_val`).
    pub fn val_world(&self) -> calico_sim::SimConfig {
        self.world_sim(self.world.val_scenes, 1, self.world.seed + 1)
    }

    fn world_sim(&self, scenes: usize, val_every: usize, seed: u64) -> calico_sim::SimConfig {
        let mut sim = calico_sim::SimConfig::tiny();
        sim.scenes = scenes;
        sim.keyframes_per_scene = self.world.keyframes_per_scene;
        sim.val_every = val_every;
        sim.seed = seed;
        sim.lidar.detection_range_10pct_m = self.world.lidar_range_10pct_m;
        sim.traffic.car_paint = self.world.car_paint;
        sim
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
        let mut base = PretrainConfig::tiny();
        base.set_lidar_backbone(Preset::Tiny, self.lidar);
        let mut cfg = base.with_overrides(&sets)?;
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
        calico_finetune::set_lidar_encoder(&mut cfg.model, pre.lidar.clone());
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

impl calico_train::RunConfig for TableConfig {
    type Error = Error;

    /// Checks ranges.
    fn validate(&self) -> Result<()> {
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use calico_finetune::tiny_model;

    #[test]
    fn a_voxelnet_table_pretrains_and_fine_tunes_one_voxelnet_encoder() {
        let table = TableConfig {
            lidar: LidarBackbone::VoxelNet,
            ..TableConfig::quick()
        };
        assert!(!table.shares_runs_with(&TableConfig::quick()));
        let out = Path::new("runs/t");
        let pre = table.pretrain_config(Method::Calico, out).unwrap();
        assert_eq!(pre.lidar.backbone, LidarBackbone::VoxelNet);
        for row in [Row::Prc, Row::Calico] {
            for task in [Task::Detection, Task::Segmentation] {
                let cell = table.finetune_config(out, row, task, 0.5, 0).unwrap();
                assert_eq!(cell.model.lidar.as_ref(), Some(&pre.lidar), "{row:?} {task:?}");
                let model = calico_finetune::Network::new(&cell);
                assert!(model.is_ok(), "{row:?} {task:?}: {:?}", model.err());
            }
        }
        // An old table folder's config (no `lidar` key) reads as PointPillars.
        use calico_train::RunConfig as _;
        let text = TableConfig::quick().to_toml().unwrap();
        assert!(!text.contains("lidar = "), "{text}");
    }

    #[test]
    fn backbone_weights_set_for_the_pretraining_reach_every_camera_cell() {
        let mut table = TableConfig::tiny();
        table
            .pretrain_overrides
            .push(r#"camera.backbone_init={ path = "imagenet/resnet.safetensors" }"#.into());
        let out = Path::new("runs/t");
        let pre = table.pretrain_config(Method::Calico, out).unwrap();
        let init = pre.camera.backbone_init.clone().unwrap();
        assert_eq!(init.path, Path::new("imagenet/resnet.safetensors"));
        // Random-init and pre-trained rows alike: the fine-tune's camera is the pre-training's.
        for row in [Row::Calico, Row::RandCamera, Row::RadCamera] {
            let cell = table.finetune_config(out, row, Task::Detection, 0.05, 0).unwrap();
            let cam = cell.model.camera.as_ref().unwrap();
            assert_eq!(cam.backbone_init.as_ref(), Some(&init), "{row:?}");
        }
    }

    #[test]
    fn switching_a_table_cell_to_camera_only_keeps_its_bev_geometry() {
        let table = TableConfig::tiny();
        let out = Path::new("runs/t");
        for task in [Task::Detection, Task::Segmentation] {
            let cell = table.finetune_config(out, Row::Calico, task, 0.05, 0).unwrap();
            let mut cam = cell.clone();
            cam.set_task_modality(Preset::Tiny, task, Modality::Camera)
                .unwrap();
            assert_eq!(cam.modality(), Modality::Camera);
            assert!(cam.model.lidar.is_none() && cam.model.fuser.is_none());
            assert_eq!(cam.model.camera, cell.model.camera);
            assert_eq!(
                cam.model.heads.map.as_ref().map(|m| &m.output_grid),
                cell.model.heads.map.as_ref().map(|m| &m.output_grid)
            );
            // The table's own camera row is the same model.
            let row = table.finetune_config(out, Row::RadCamera, task, 0.05, 0).unwrap();
            assert_eq!(cam.model, row.model);
            // Back to fusion: the camera stays, the LiDAR encoder (absent in the camera config) is the preset's.
            let mut back = cam.clone();
            back.set_task_modality(Preset::Tiny, task, Modality::Fusion)
                .unwrap();
            assert_eq!(back.model.camera, cell.model.camera);
            let preset = FinetuneConfig::preset(Preset::Tiny, task, Modality::Fusion).unwrap();
            assert_eq!(back.model.lidar, preset.model.lidar);
            assert_ne!(back.model.lidar, cell.model.lidar);
        }
        // A preset is never changed by the config it starts from.
        let p = FinetuneConfig::preset(Preset::Tiny, Task::Detection, Modality::Camera).unwrap();
        assert_eq!(p.model, tiny_model(Task::Detection, Modality::Camera).unwrap());
    }

    #[test]
    fn a_table_can_change_the_camera_image_size_in_both_stages() {
        let mut table = TableConfig::tiny();
        let out = Path::new("runs/t");
        table.pretrain_overrides.extend(
            [
                "data.image.final_size_wh_px=[352, 128]",
                "camera.vtransform.image_size_hw_px=[128, 352]",
                "camera.vtransform.feature_size_hw=[16, 44]",
            ]
            .map(String::from),
        );
        // Only the pre-training side: the fine-tune images still have the preset's size, a clear error.
        let err = table
            .finetune_config(out, Row::Calico, Task::Detection, 0.05, 0)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("final_size_wh_px must equal the camera's image size"),
            "{err}"
        );
        table.finetune_overrides.extend(
            [
                "data.image_train.final_size_wh_px=[352, 128]",
                "data.image_test.final_size_wh_px=[352, 128]",
            ]
            .map(String::from),
        );
        for row in [Row::Calico, Row::RadCamera, Row::RandFusion] {
            let cell = table.finetune_config(out, row, Task::Detection, 0.05, 0).unwrap();
            let cam = cell.model.camera.as_ref().unwrap();
            assert_eq!(cam.vtransform.image_size_hw_px, [128, 352]);
            assert_eq!(cell.data.image_test.final_size_wh_px, [352, 128]);
        }
        // A fine-tune override that breaks the config still fails, at the end.
        table.finetune_overrides.push("train.batch_size=0".into());
        assert!(
            table
                .finetune_config(out, Row::Calico, Task::Detection, 0.05, 0)
                .is_err()
        );
    }
}
