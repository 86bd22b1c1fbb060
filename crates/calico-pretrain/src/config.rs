//! The strict, typed configuration of a pre-training run, its presets and `key=value` overrides.
//!
//! A run is fully described by one [`PretrainConfig`]: the data and augmentations, the two encoders, the
//! projection heads, the point sampler, the losses and one [`StageConfig`] per stage. Every struct refuses
//! unknown keys (`deny_unknown_fields`), so a typo in a TOML file or an override fails at load time instead of
//! being ignored. The resolved config is written into the run folder and read back on `--resume`.

use std::path::PathBuf;
use std::str::FromStr;

use calico_cluster::PoolingConfig;
use calico_contrast::{LossConfig, SamplerConfig, Shortfall};
use calico_data::DatasetKind;
use calico_geometry::BevAugmentationConfig;
use calico_geometry::camera::{ImageAugMode, ImageAugmentationConfig};
use calico_models::camera::CameraEncoderConfig;
use calico_models::lidar::{LidarBackbone, LidarEncoderConfig, VoxelNetConfig};
use calico_models::model::{CAMERA_PREFIX, LIDAR_PREFIX};
use calico_train::{AdamWConfig, CosineSchedule};
use calico_train::{DeviceSpec, Preset};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The pre-training method (the rows of the paper's comparison table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Method {
    /// PRC on the LiDAR encoder, then RAD of the camera encoder from the frozen PRC teacher (the default).
    #[serde(rename = "calico")]
    Calico,
    /// PRC only (LiDAR).
    #[serde(rename = "prc")]
    Prc,
    /// PointContrast's PointInfoNCE on the LiDAR encoder (no regions).
    #[serde(rename = "pointcontrast")]
    PointContrast,
    /// PLRC with a random BEV grid partition as regions instead of semantic pooling (LiDAR).
    #[serde(rename = "plrc-grid")]
    PlrcGrid,
    /// PRC, then BEVDistill's dense foreground-weighted feature distillation into the camera encoder.
    #[serde(rename = "prc-bevdistill")]
    PrcBevDistill,
    /// SimIPU-style single-stage joint training: LiDAR intra-modal plus LiDAR-camera inter-modal contrast.
    #[serde(rename = "simipu")]
    SimIpu,
}

impl Method {
    /// Every method, in the order of the comparison table.
    pub const ALL: [Method; 6] = [
        Method::Calico,
        Method::Prc,
        Method::PointContrast,
        Method::PlrcGrid,
        Method::PrcBevDistill,
        Method::SimIpu,
    ];

    /// The name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            Method::Calico => "calico",
            Method::Prc => "prc",
            Method::PointContrast => "pointcontrast",
            Method::PlrcGrid => "plrc-grid",
            Method::PrcBevDistill => "prc-bevdistill",
            Method::SimIpu => "simipu",
        }
    }

    /// The stages the method runs, in order.
    pub fn stages(self) -> Vec<Stage> {
        match self {
            Method::Calico => vec![Stage::Prc, Stage::Rad],
            Method::Prc => vec![Stage::Prc],
            Method::PointContrast => vec![Stage::PointContrast],
            Method::PlrcGrid => vec![Stage::PlrcGrid],
            Method::PrcBevDistill => vec![Stage::Prc, Stage::BevDistill],
            Method::SimIpu => vec![Stage::SimIpu],
        }
    }
}

impl FromStr for Method {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
            Error::InvalidArgument(format!(
                "unknown method `{s}` (expected one of {})",
                names.join(", ")
            ))
        })
    }
}

/// One training stage: what is trained, on which batches, with which loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Stage {
    /// LiDAR encoder, two views, `L_PRC` (docs/method.md §4).
    Prc,
    /// LiDAR encoder, two views, PointInfoNCE (docs/method.md §9.1).
    PointContrast,
    /// LiDAR encoder, two views, PLRC on random grid regions (docs/method.md §9.2).
    PlrcGrid,
    /// Camera encoder distilled from the frozen PRC teacher with `L_RAD` (docs/method.md §5).
    Rad,
    /// Camera encoder distilled from the frozen PRC teacher with BEVDistill's dense loss
    /// (docs/method.md §9.3).
    BevDistill,
    /// LiDAR and camera encoders trained jointly (docs/method.md §9.5).
    SimIpu,
}

impl Stage {
    /// The stage's folder name inside the run folder.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Prc => "prc",
            Stage::PointContrast => "pointcontrast",
            Stage::PlrcGrid => "plrc-grid",
            Stage::Rad => "rad",
            Stage::BevDistill => "bevdistill",
            Stage::SimIpu => "simipu",
        }
    }

    /// Whether the stage trains the camera encoder from a frozen LiDAR teacher (and so uses `[rad]`).
    pub fn is_distillation(self) -> bool {
        matches!(self, Stage::Rad | Stage::BevDistill)
    }

    /// Whether the stage needs camera images.
    pub fn needs_images(self) -> bool {
        matches!(self, Stage::Rad | Stage::BevDistill | Stage::SimIpu)
    }

    /// The prefixes of the encoders whose weights the stage trains (what its final checkpoint exports):
    /// the LiDAR stages the LiDAR encoder, the distillation stages the camera encoder, SimIPU both.
    pub fn exported_prefixes(self) -> &'static [&'static str] {
        match self {
            Stage::Prc | Stage::PointContrast | Stage::PlrcGrid => &[LIDAR_PREFIX],
            Stage::Rad | Stage::BevDistill => &[CAMERA_PREFIX],
            Stage::SimIpu => &[LIDAR_PREFIX, CAMERA_PREFIX],
        }
    }

    /// A stable number for seed derivation.
    pub(crate) fn id(self) -> u64 {
        match self {
            Stage::Prc => 1,
            Stage::PointContrast => 2,
            Stage::PlrcGrid => 3,
            Stage::Rad => 4,
            Stage::BevDistill => 5,
            Stage::SimIpu => 6,
        }
    }
}

/// Where the keyframes come from and how they are loaded and augmented.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The on-disk format of `root` (`"nuscenes"`, the default when absent, or `"waymo"`: every `*.tfrecord`
    /// under `root`, points and boxes in the vehicle frame).
    #[serde(default)]
    pub format: DatasetKind,
    /// Dataset root (nuScenes: the folder holding `samples/` and the table folder; Waymo: searched recursively
    /// for `*.tfrecord` files).
    pub root: PathBuf,
    /// Table folder name (`v1.0-trainval`, `v1.0-mini`, ...); unused for Waymo.
    pub version: String,
    /// LiDAR sweeps aggregated per keyframe, keyframe included (sweep points get region id -1 and are never
    /// sampled).
    pub sweeps: usize,
    /// Close-point removal radius (square), metres.
    pub min_distance_m: f32,
    /// Use only the first `limit` keyframes (dataset order).
    pub limit: Option<usize>,
    /// Data-loading worker threads.
    pub workers: usize,
    /// Batches each worker may prepare ahead of the compute.
    pub prefetch_batches: usize,
    /// Region-id cache folder (default `<root>/calico_cache/pool`, the folder of `cargo xtask pool`).
    pub pool_cache: Option<PathBuf>,
    /// Distribution of the two PRC views T1, T2 (docs/method.md §4.1).
    pub views: BevAugmentationConfig,
    /// Distribution of the RAD transformation T3, applied to the LiDAR points and the camera geometry.
    pub t3: BevAugmentationConfig,
    /// Image augmentation (resize, crop, flip, rotate), undone by the LSS geometry.
    pub image: ImageAugmentationConfig,
}

/// Sizes of the projection heads (docs/method.md §11 #8: `C → 256 → 128`, BN + ReLU, L2-normalised).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadConfig {
    /// Hidden width.
    pub hidden_dim: usize,
    /// Output (embedding) width; the RAD adaptation head outputs this width too.
    pub out_dim: usize,
}

/// Optimisation of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// Passes over the keyframes.
    pub epochs: usize,
    /// Keyframes per batch (the last incomplete batch of an epoch is dropped).
    pub batch_size: usize,
    /// AdamW (peak learning rate, weight decay, clipping).
    pub optim: AdamWConfig,
    /// Linear warm-up then cosine decay over all steps of the stage.
    pub schedule: CosineSchedule,
    /// Stop the stage after this many steps in total (the schedule still spans all epochs).
    pub max_steps: Option<u64>,
    /// Write `checkpoints/last.safetensors` every this many steps (and at the end of the stage).
    pub checkpoint_every_steps: u64,
    /// Precise-BN recalibration before `final.safetensors` is written: this many batches of the stage (those
    /// of steps `total, total + 1, ..`) are forwarded in training mode and every BatchNorm's running
    /// statistics become the average of their batch statistics under the final weights (0 = keep the
    /// running averages). Short schedules need it, because the LiDAR stage's model is used in evaluation mode
    /// afterwards (the distillation teacher): with BEVFusion's BN momentum 0.01, 72 steps leave half of every
    /// running statistic at its initial value.
    #[serde(default)]
    pub precise_bn_batches: usize,
}

/// Everything that determines a pre-training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    /// Master seed: weights, shuffling, augmentations and point sampling all derive from it.
    pub seed: u64,
    /// The method (which stages run, with which losses).
    pub method: Method,
    /// The compute device.
    pub device: DeviceSpec,
    /// Data and augmentation.
    pub data: DataConfig,
    /// Semantic pooling (the region ids; part of the cache key).
    pub pooling: PoolingConfig,
    /// The LiDAR encoder (PointPillars + SECOND + FPN).
    pub lidar: LidarEncoderConfig,
    /// The camera encoder (backbone + FPN + LSS).
    pub camera: CameraEncoderConfig,
    /// Projection heads.
    pub head: HeadConfig,
    /// Point sampling per scene (N semantic-rich, M semantic-less).
    pub sampler: SamplerConfig,
    /// Temperatures and weights of every loss.
    pub loss: LossConfig,
    /// The LiDAR stage (PRC, or PointContrast / PLRC-grid, and SimIPU's joint stage).
    pub prc: StageConfig,
    /// The camera stage (RAD or BEVDistill).
    pub rad: StageConfig,
}

impl PretrainConfig {
    /// The config of a preset.
    pub fn preset(preset: Preset) -> Self {
        match preset {
            Preset::Tiny => Self::tiny(),
            Preset::Nuscenes => Self::nuscenes(),
        }
    }

    /// The paper's setup (docs/method.md §2, §4, §5, §11): nuScenes keyframe + 9 sweeps, PointPillars +
    /// SECOND + FPN (384 ch @ 128x128, 0.8 m), Swin-T + FPN + LSS (80 ch @ 128x128), N = M = 1024, τ = 0.1, α
    /// = 0.5, AdamW lr 1e-4 wd 0.01, cosine with a 500-step warm-up, 20 epochs per stage, 4 keyframes per
    /// batch.
    pub fn nuscenes() -> Self {
        let stage = StageConfig {
            epochs: 20,
            batch_size: 4,
            optim: AdamWConfig::calico_pretrain(),
            schedule: CosineSchedule {
                warmup_steps: 500,
                warmup_ratio: 1.0 / 3.0,
                min_ratio: 1e-3,
            },
            max_steps: None,
            checkpoint_every_steps: 500,
            precise_bn_batches: 0,
        };
        PretrainConfig {
            seed: 0,
            method: Method::Calico,
            device: DeviceSpec::Cpu,
            data: DataConfig {
                format: DatasetKind::NuScenes,
                root: PathBuf::from("data/nuscenes"),
                version: "v1.0-trainval".into(),
                sweeps: 10,
                min_distance_m: 1.0,
                limit: None,
                workers: 4,
                prefetch_batches: 2,
                pool_cache: None,
                views: BevAugmentationConfig::calico_pretrain(),
                t3: BevAugmentationConfig::bevfusion_finetune(),
                image: ImageAugmentationConfig::bevfusion_train(),
            },
            pooling: PoolingConfig::nuscenes(),
            lidar: LidarEncoderConfig::nuscenes(),
            camera: CameraEncoderConfig::nuscenes(),
            head: HeadConfig {
                hidden_dim: 256,
                out_dim: 128,
            },
            sampler: SamplerConfig::calico(),
            loss: LossConfig::calico(),
            prc: stage.clone(),
            rad: stage,
        }
    }

    /// CPU-sized, the default: the synthetic world in `data/synthetic` (keyframe sweep only), the tiny
    /// encoders of calico-models (LiDAR 96 ch @ 128x128, 0.8 m; camera ResNet-10 + LSS 16 ch on the same
    /// 128x128 grid, no BEV downsample, so a fusion fine-tune loads it; 176x64 images), N = M = 256, AdamW lr
    /// 1e-3 with an 8-step warm-up, batch 2, 6 epochs per stage, precise BN on 8 batches after each stage
    /// (the default run on the 24-keyframe world: `docs/results/speed-commands.md`).
    pub fn tiny() -> Self {
        let stage = StageConfig {
            epochs: 6,
            batch_size: 2,
            optim: AdamWConfig {
                lr: 1e-3,
                ..AdamWConfig::calico_pretrain()
            },
            schedule: CosineSchedule {
                warmup_steps: 8,
                warmup_ratio: 1.0 / 3.0,
                min_ratio: 1e-2,
            },
            max_steps: None,
            checkpoint_every_steps: 10,
            precise_bn_batches: 8,
        };
        let image = ImageAugmentationConfig {
            final_size_wh_px: [176, 64],
            resize_range: [0.44, 0.52],
            bottom_crop_range: [0.0, 0.0],
            rotate_range_deg: [-5.4, 5.4],
            flip_prob: 0.5,
            mode: ImageAugMode::Random,
        };
        PretrainConfig {
            seed: 0,
            method: Method::Calico,
            device: DeviceSpec::Cpu,
            data: DataConfig {
                format: DatasetKind::NuScenes,
                root: PathBuf::from("data/synthetic"),
                version: "v1.0-trainval".into(),
                sweeps: 1,
                min_distance_m: 1.0,
                limit: None,
                workers: 2,
                prefetch_batches: 2,
                pool_cache: None,
                views: BevAugmentationConfig::calico_pretrain(),
                t3: BevAugmentationConfig::bevfusion_finetune(),
                image,
            },
            pooling: PoolingConfig::nuscenes(),
            lidar: LidarEncoderConfig::tiny(),
            camera: {
                // On the LiDAR grid (128 x 128 @ 0.8 m, no BEV downsample), as the tiny fusion fine-tune needs.
                let mut camera = CameraEncoderConfig::tiny();
                camera.vtransform.downsample = 1;
                camera
            },
            head: HeadConfig {
                hidden_dim: 128,
                out_dim: 64,
            },
            sampler: SamplerConfig {
                n_rich: 256,
                n_less: 256,
                shortfall: Shortfall::UseAll,
            },
            loss: LossConfig::calico(),
            prc: stage.clone(),
            rad: stage,
        }
    }

    /// The config adapted to a dataset format: `data.format`, the format's default pooling
    /// ([`crate::default_pooling`]: ground at z = 0 for Waymo's vehicle frame) and, for Waymo, the pillar z
    /// range `[-2, 4]` m of the vehicle frame (mmdetection3d's Waymo range) instead of nuScenes' LiDAR-frame
    /// `[-5, 3]` m. nuScenes leaves the config as it is apart from `data.format`.
    pub fn for_dataset(&self, kind: DatasetKind) -> Self {
        let mut cfg = self.clone();
        cfg.data.format = kind;
        if kind == DatasetKind::Waymo {
            cfg.pooling = crate::regions::default_pooling(kind);
            cfg.lidar.set_z_range_m([-2.0, 4.0]);
        }
        cfg
    }

    /// Switches the LiDAR encoder (`lidar.backbone`) of every stage, the frozen teacher of RAD and BEVDistill
    /// included: VoxelNet is the `preset`'s ([`VoxelNetConfig::tiny_wide`]: 32 channels on 64 x 64 cells of
    /// 1.6 m; [`VoxelNetConfig::nuscenes`]: BEVFusion's voxelnet_0p075), on the pillars' z range (the
    /// dataset's); PointPillars drops the `lidar.voxelnet` section. The projection heads follow the encoder's
    /// channels.
    pub fn set_lidar_backbone(&mut self, preset: Preset, backbone: LidarBackbone) {
        let voxelnet = match preset {
            Preset::Tiny => VoxelNetConfig::tiny_wide(),
            Preset::Nuscenes => VoxelNetConfig::nuscenes(),
        };
        self.lidar.set_backbone(backbone, voxelnet);
    }

    /// The stage config that drives `stage`.
    pub fn stage(&self, stage: Stage) -> &StageConfig {
        if stage.is_distillation() {
            &self.rad
        } else {
            &self.prc
        }
    }

    /// The region-id cache folder.
    pub fn pool_cache_root(&self) -> PathBuf {
        self.data
            .pool_cache
            .clone()
            .unwrap_or_else(|| self.data.root.join("calico_cache").join("pool"))
    }

    /// Distillation compares the camera BEV with the LiDAR teacher's: RAD pools both at the points' metric
    /// coordinates, so the camera grid must cover the LiDAR grid; BEVDistill compares them cell by cell, so the
    /// two must span the same area and the teacher's cells be an integer multiple of the camera's (it is
    /// average-pooled down). Checked here, before any data is read, instead of at the first step.
    fn check_distillation_grids(&self) -> Result<()> {
        let stages = self.method.stages();
        let dense = stages.contains(&Stage::BevDistill);
        if !dense && !stages.contains(&Stage::Rad) {
            return Ok(());
        }
        let lidar = self.lidar.out_grid()?;
        let g = &self.camera.vtransform.grid;
        let (lx, ly) = (lidar.x_range_m.map(f64::from), lidar.y_range_m.map(f64::from));
        let tol = 1e-3;
        let covers = g.x_bound_m[0] <= lx[0] + tol
            && g.x_bound_m[1] >= lx[1] - tol
            && g.y_bound_m[0] <= ly[0] + tol
            && g.y_bound_m[1] >= ly[1] - tol;
        let equal = [
            g.x_bound_m[0] - lx[0],
            g.x_bound_m[1] - lx[1],
            g.y_bound_m[0] - ly[0],
            g.y_bound_m[1] - ly[1],
        ]
        .iter()
        .all(|d| d.abs() < tol);
        if !covers || (dense && !equal) {
            return Err(Error::InvalidArgument(format!(
                "{}: the camera BEV grid (camera.vtransform.grid: x [{}, {}] y [{}, {}] m) must {} the LiDAR \
                 encoder's grid (x [{}, {}] y [{}, {}] m)",
                self.method.name(),
                g.x_bound_m[0],
                g.x_bound_m[1],
                g.y_bound_m[0],
                g.y_bound_m[1],
                if dense { "equal" } else { "cover" },
                lidar.x_range_m[0],
                lidar.x_range_m[1],
                lidar.y_range_m[0],
                lidar.y_range_m[1],
            )));
        }
        let (_, [nx, ny]) = self.camera.output_dims()?;
        let (tx, ty) = (lidar.nx, lidar.ny);
        if dense && !(tx % nx == 0 && ty % ny == 0 && tx / nx == ty / ny) {
            return Err(Error::InvalidArgument(format!(
                "{}: BEVDistill needs the LiDAR BEV ({tx}x{ty} cells) to be an integer multiple of the camera \
                 BEV ({nx}x{ny} cells, camera.vtransform.grid and .downsample)",
                self.method.name()
            )));
        }
        Ok(())
    }
}

impl calico_train::RunConfig for PretrainConfig {
    type Error = Error;

    /// Checks the ranges the sub-configs do not check themselves.
    fn validate(&self) -> Result<()> {
        let bad = |what: String| Err(Error::InvalidArgument(what));
        if self.data.sweeps == 0 {
            return bad("data.sweeps must be at least 1 (it counts the keyframe)".into());
        }
        if self.data.workers == 0 || self.data.prefetch_batches == 0 {
            return bad("data.workers and data.prefetch_batches must be at least 1".into());
        }
        for (name, s) in [("prc", &self.prc), ("rad", &self.rad)] {
            if s.epochs == 0 || s.batch_size == 0 || s.checkpoint_every_steps == 0 {
                return bad(format!(
                    "{name}.epochs, {name}.batch_size and {name}.checkpoint_every_steps must be >= 1"
                ));
            }
        }
        if self.head.hidden_dim == 0 || self.head.out_dim == 0 {
            return bad("head.hidden_dim and head.out_dim must be >= 1".into());
        }
        if self.sampler.n_rich + self.sampler.n_less == 0 {
            return bad("sampler.n_rich + sampler.n_less must be >= 1".into());
        }
        self.data.views.validate()?;
        self.data.t3.validate()?;
        self.data.image.validate()?;
        self.pooling.validate()?;
        self.loss.validate()?;
        self.camera.validate()?;
        if self.lidar.backbone == LidarBackbone::VoxelNet && self.lidar.voxelnet.is_none() {
            return bad(
                "lidar.backbone = \"voxelnet\" needs a lidar.voxelnet section (`cargo xtask pretrain --lidar \
                 voxelnet` writes the preset's)"
                    .into(),
            );
        }
        self.lidar.out_grid()?;
        self.check_distillation_grids()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calico_train::RunConfig as _;
    use std::path::Path;

    #[test]
    fn methods_and_devices_parse() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>().unwrap(), m);
        }
        assert!("simclr".parse::<Method>().is_err());
        assert_eq!("cuda:1".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(1));
        assert_eq!("cpu".parse::<DeviceSpec>().unwrap().to_string(), "cpu");
        assert!("tpu".parse::<DeviceSpec>().is_err());
    }

    #[test]
    fn distillation_grids_are_checked_before_any_data_is_read() {
        for preset in [PretrainConfig::tiny(), PretrainConfig::nuscenes()] {
            preset.validate().unwrap();
        }
        let narrow = [
            "camera.vtransform.grid.x_bound_m=[-25.6, 25.6, 0.8]",
            "camera.vtransform.grid.y_bound_m=[-25.6, 25.6, 0.8]",
        ];
        for method in ["calico", "prc-bevdistill"] {
            let m = format!("method={method}");
            let err = PretrainConfig::tiny()
                .with_overrides(&[m.as_str(), narrow[0], narrow[1]])
                .unwrap_err()
                .to_string();
            assert!(err.contains("must cover") || err.contains("must equal"), "{err}");
        }
        // LiDAR-only methods never look at the camera grid.
        PretrainConfig::tiny()
            .with_overrides(&["method=prc", narrow[0], narrow[1]])
            .unwrap()
            .validate()
            .unwrap();
        // BEVDistill pools the teacher down by an integer factor only: 128 LiDAR cells onto 48 camera cells is refused.
        let odd = PretrainConfig::tiny()
            .with_overrides(&[
                "method=prc-bevdistill",
                "camera.vtransform.grid.x_bound_m=[-51.2, 51.2, 2.1333333]",
                "camera.vtransform.grid.y_bound_m=[-51.2, 51.2, 2.1333333]",
                "camera.vtransform.downsample=1",
            ])
            .unwrap_err()
            .to_string();
        assert!(odd.contains("integer multiple"), "{odd}");
    }

    #[test]
    fn overrides_set_nested_values_and_refuse_unknown_keys() {
        let cfg = PretrainConfig::tiny()
            .with_overrides(&[
                "prc.epochs=3",
                "loss.prc_alpha=0.9",
                "method=prc",
                "data.root=/x/y",
                "data.limit=4",
            ])
            .unwrap();
        assert_eq!(
            (cfg.prc.epochs, cfg.loss.prc_alpha, cfg.method),
            (3, 0.9, Method::Prc)
        );
        assert_eq!(
            (cfg.data.root.as_path(), cfg.data.limit),
            (Path::new("/x/y"), Some(4))
        );
        let err = PretrainConfig::tiny()
            .with_overrides(&["prc.epochz=3"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("epochz"), "{err}");
        let err = PretrainConfig::tiny()
            .with_overrides(&["nope.epochs=3"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("nope"), "{err}");
        assert!(PretrainConfig::tiny().with_overrides(&["prc.epochs=0"]).is_err());
        assert!(PretrainConfig::tiny().with_overrides(&["prc.epochs"]).is_err());
    }
}
