//! The strict, typed configuration of a fine-tuning run, its presets and `key=value` overrides.
//!
//! A run is fully described by one [`FinetuneConfig`]: the task, the label fraction, the pre-trained
//! initialisation, the data and augmentations, the whole BEVFusion model, the optimisation and the evaluation.
//! Every struct refuses unknown keys, so a typo fails at load time. The resolved config is written into the run
//! folder and read back on `--resume` and by [`crate::FinetunedModel::load`].

use std::path::{Path, PathBuf};
use std::str::FromStr;

use calico_data::DatasetKind;
use calico_geometry::BevAugmentationConfig;
use calico_geometry::camera::{ImageAugMode, ImageAugmentationConfig};
use calico_models::config::{BevFusionConfig, DetectionHead, DetectionHeadKind, Modality, NUSCENES_CLASSES};
use calico_models::fuser::FuserInit;
use calico_models::heads::SegmentationHeadConfig;
use calico_models::lidar::{LidarBackbone, LidarEncoderConfig, OutGrid, VoxelNetConfig};
use calico_train::{AdamWConfig, CosineSchedule};
use calico_train::{DeviceSpec, Preset};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The downstream task (the paper's two: 3-D detection and BEV map segmentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Task {
    /// 3-D object detection (CenterPoint or TransFusion head; nuScenes mAP / NDS).
    #[serde(rename = "det", alias = "detection")]
    Detection,
    /// BEV map segmentation (6 classes; IoU at BEVFusion's thresholds, mIoU).
    #[serde(rename = "seg", alias = "segmentation")]
    Segmentation,
}

impl Task {
    /// The short name used on the command line and in run folder names.
    pub fn name(self) -> &'static str {
        match self {
            Task::Detection => "det",
            Task::Segmentation => "seg",
        }
    }
}

impl FromStr for Task {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "det" | "detection" => Ok(Task::Detection),
            "seg" | "segmentation" => Ok(Task::Segmentation),
            _ => Err(Error::InvalidArgument(format!(
                "unknown task `{s}` (expected det or seg)"
            ))),
        }
    }
}

/// The short name of a modality (`lidar`, `camera`, `fusion`).
pub fn modality_name(m: Modality) -> &'static str {
    match m {
        Modality::Lidar => "lidar",
        Modality::Camera => "camera",
        Modality::Fusion => "fusion",
    }
}

/// Parses `lidar`, `camera` or `fusion`.
pub fn parse_modality(s: &str) -> Result<Modality> {
    match s {
        "lidar" => Ok(Modality::Lidar),
        "camera" => Ok(Modality::Camera),
        "fusion" => Ok(Modality::Fusion),
        _ => Err(Error::InvalidArgument(format!(
            "unknown modality `{s}` (expected lidar, camera or fusion)"
        ))),
    }
}

/// Where the labelled keyframes and the evaluation keyframes come from, and how they are augmented.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinetuneDataConfig {
    /// The on-disk format (`"nuscenes"`, the default when absent, or `"waymo"`: `*.tfrecord` segments, boxes
    /// and points in the vehicle frame, detection only).
    #[serde(default)]
    pub format: DatasetKind,
    /// Dataset root of the training split.
    pub root: PathBuf,
    /// Table folder name (`v1.0-trainval`, ...); unused for Waymo.
    pub version: String,
    /// The split the label fraction is taken from (`train`, or `synth_train` on the synthetic world; Waymo: a
    /// sub-folder of the root such as `training`, or `""` for the root itself).
    pub train_split: String,
    /// Dataset root of the evaluation split (default: `root`).
    pub eval_root: Option<PathBuf>,
    /// The evaluation split (`val`, `synth_val`; Waymo: a sub-folder such as `validation`, or `""`); evaluated
    /// whole, as the devkit requires.
    pub eval_split: String,
    /// LiDAR sweeps aggregated per keyframe, keyframe included (BEVFusion: 10).
    pub sweeps: usize,
    /// Close-point removal radius (square), metres.
    pub min_distance_m: f32,
    /// Data-loading worker threads.
    pub workers: usize,
    /// Batches each worker may prepare ahead of the compute.
    pub prefetch_batches: usize,
    /// Keep decoded training samples in memory (small label fractions; off for nuScenes).
    pub cache_samples: bool,
    /// BEVFusion's global rotation / scale / translation / flip of points and boxes (training only).
    pub augmentation: BevAugmentationConfig,
    /// Image augmentation in training (undone by the LSS geometry).
    pub image_train: ImageAugmentationConfig,
    /// Image resize / crop at test time.
    pub image_test: ImageAugmentationConfig,
}

/// Optimisation of the fine-tune.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Passes over the labelled keyframes.
    pub epochs: usize,
    /// Keyframes per batch (the last incomplete batch of an epoch is dropped).
    pub batch_size: usize,
    /// AdamW.
    pub optim: AdamWConfig,
    /// Linear warm-up then cosine decay over all steps.
    pub schedule: CosineSchedule,
    /// Train for at least this many steps: when the label fraction is small, the epochs are raised so every
    /// fraction gets the same number of optimizer steps at least (0 disables it).
    pub min_steps: u64,
    /// Stop after this many steps in total (the schedule still spans all epochs).
    pub max_steps: Option<u64>,
    /// Write `checkpoints/last.safetensors` every this many steps (and at the end).
    pub checkpoint_every_steps: u64,
    /// Precise-BN recalibration after the last step: this many training batches (the batches of steps
    /// `total, total + 1, ..`: fresh orders and augmentations) are forwarded in training mode and every
    /// BatchNorm's running statistics become the average of their batch statistics under the final weights
    /// (0 = keep the running averages). Short schedules need it: BEVFusion's BN momentum 0.01 leaves 82 % of
    /// the statistics at their initial values after 20 steps, so the evaluation-mode network would not be the
    /// trained one.
    #[serde(default)]
    pub precise_bn_batches: usize,
    /// Learning-rate factor of the encoders (`encoders.lidar.*`, `encoders.camera.*`) against the fuser,
    /// decoder and heads: below 1 keeps pre-trained encoders nearer their initialisation while the randomly
    /// initialised parts learn (1 = one learning rate for all, BEVFusion's setting and the default; weight
    /// decay scales with it, as in a PyTorch parameter group).
    #[serde(default = "unit_lr_scale")]
    pub encoder_lr_scale: f64,
}

fn unit_lr_scale() -> f64 {
    1.0
}

/// How the finished run is evaluated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Keyframes per forward pass.
    pub batch_size: usize,
    /// Detections below this score are dropped before writing the submission.
    pub score_threshold: f32,
}

/// Everything that determines a fine-tuning run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinetuneConfig {
    /// Master seed: initial weights of the random parts, shuffling and augmentations derive from it.
    pub seed: u64,
    /// The task.
    pub task: Task,
    /// Label fraction in (0, 1]: every `round(1/fraction)`-th scene of the training split
    /// (docs/method.md §6).
    pub fraction: f64,
    /// A pre-training run folder (`runs/pretrain-<method>-...`) whose encoders initialise the model; `None`
    /// is random initialisation.
    pub init: Option<PathBuf>,
    /// The compute device.
    pub device: DeviceSpec,
    /// Data and augmentation (no ground-truth paste: only the fraction's own boxes are ever seen).
    pub data: FinetuneDataConfig,
    /// The whole model (encoders, fuser, decoder, the task's head).
    pub model: BevFusionConfig,
    /// Optimisation.
    pub train: TrainConfig,
    /// Evaluation.
    pub eval: EvalConfig,
}

/// The detection head of the tiny preset: CenterPoint. The dense head learns in a fraction of the steps the
/// tiny TransFusion's set prediction needs (measured in `docs/results/centerpoint-vs-transfusion.md`). The paper's PointPillars tables most likely use CenterPoint
/// too (docs/method.md §2). `--head transfusion` switches.
pub const TINY_DETECTION_HEAD: DetectionHeadKind = DetectionHeadKind::CenterPoint;

/// How the tiny preset's fusion fuser starts: [`FuserInit::PassThrough`], the identity on the LiDAR map, so a
/// fine-tune starts from what the pre-trained LiDAR encoder learnt (against BEVFusion's random fuser:
/// `docs/results/label-efficiency-long-100-scenes.md`, "The fusion penalty, and the pass-through fuser"); the
/// nuscenes preset keeps BEVFusion's random init (not measured there; `--set model.fuser.init=pass-through`).
pub const TINY_FUSER_INIT: FuserInit = FuserInit::PassThrough;

/// The tiny model of `task` and `modality`: calico-models' tiny encoders (LiDAR 96 ch @ 128x128, 0.8 m;
/// camera 16 ch on the same grid), for fusion its tiny ConvFuser 16 + 96 -> 64 started as
/// [`TINY_FUSER_INIT`] (a fuser that keeps the LiDAR width, 16 + 96 -> 96 like BEVFusion's 256 -> 256, was
/// measured no better: `docs/results/label-efficiency-long-100-scenes.md`), the tiny decoder, and a
/// [`TINY_DETECTION_HEAD`] head or a 100x100 @ 1 m map head.
pub fn tiny_model(task: Task, modality: Modality) -> Result<BevFusionConfig> {
    let mut cfg = match modality {
        Modality::Lidar => BevFusionConfig::tiny_lidar(NUSCENES_CLASSES.len()),
        Modality::Fusion => {
            let mut c = BevFusionConfig::tiny(NUSCENES_CLASSES.len());
            if let Some(f) = c.fuser.as_mut() {
                f.init = TINY_FUSER_INIT;
            }
            c
        }
        Modality::Camera => {
            let mut c = BevFusionConfig::tiny(NUSCENES_CLASSES.len());
            c.modality = Modality::Camera;
            c.lidar = None;
            c.fuser = None;
            let cam = c.camera.as_ref().map(|c| c.vtransform.out_channels).unwrap_or(16);
            c.decoder = Some(calico_models::config::tiny_decoder(cam));
            if let Some(DetectionHead::TransFusion(t)) = c.heads.object.as_mut() {
                t.in_channels = c
                    .decoder
                    .as_ref()
                    .map(|d| d.neck.total_out_channels())
                    .unwrap_or(64);
            }
            c
        }
    };
    set_detection_head(&mut cfg, Preset::Tiny, TINY_DETECTION_HEAD);
    set_task_heads(&mut cfg, task, tiny_map_grid());
    cfg.validate()?;
    Ok(cfg)
}

/// Keeps the encoders (pillar size, BEV grid, ...) and the map grid of `old` in the rebuilt `model` wherever
/// both have the part and an encoder's output channels agree, so that switching the modality of a run's config
/// (a table cell's, say) keeps the geometry its pre-trained weights were learnt on.
fn keep_geometry(model: &mut BevFusionConfig, old: &BevFusionConfig) {
    if let (Some(new), Some(old)) = (model.lidar.as_ref(), old.lidar.as_ref())
        && (new.out_channels() == old.out_channels() || old.backbone != new.backbone)
    {
        set_lidar_encoder(model, old.clone());
    }
    if let (Some(new), Some(old)) = (model.camera.as_mut(), old.camera.as_ref())
        && new.vtransform.out_channels == old.vtransform.out_channels
    {
        *new = old.clone();
    }
    if let (Some(new), Some(old)) = (model.heads.map.as_mut(), old.heads.map.as_ref()) {
        new.output_grid = old.output_grid;
    }
}

/// Puts `lidar` into a model that has a LiDAR branch, and its output channels into the first module that reads
/// them: the fuser's LiDAR input, else the decoder, else the heads. A model without a LiDAR branch is left
/// alone.
pub fn set_lidar_encoder(cfg: &mut BevFusionConfig, lidar: LidarEncoderConfig) {
    if cfg.lidar.is_none() {
        return;
    }
    let c = lidar.out_channels();
    cfg.lidar = Some(lidar);
    if let Some(f) = cfg.fuser.as_mut() {
        if let Some(l) = f.in_channels.last_mut() {
            *l = c;
        }
        return;
    }
    if let Some(d) = cfg.decoder.as_mut() {
        d.backbone.in_channels = c;
        return;
    }
    match cfg.heads.object.as_mut() {
        Some(DetectionHead::TransFusion(t)) => t.in_channels = c,
        Some(DetectionHead::CenterPoint(p)) => p.in_channels = c,
        None => {}
    }
    if let Some(m) = cfg.heads.map.as_mut() {
        m.in_channels = c;
    }
}

/// The `preset`'s VoxelNet: [`VoxelNetConfig::tiny_wide`] (32 channels on 64 x 64 cells of 1.6 m) or
/// [`VoxelNetConfig::nuscenes`] (BEVFusion's voxelnet_0p075), as pre-training's `set_lidar_backbone` picks it.
pub fn voxelnet_preset(preset: Preset) -> VoxelNetConfig {
    match preset {
        Preset::Tiny => VoxelNetConfig::tiny_wide(),
        Preset::Nuscenes => VoxelNetConfig::nuscenes(),
    }
}

/// Replaces the detection head (if the model has one) by the `preset`'s head of `kind`, on the same BEV channels
/// and classes (tiny CenterPoint: one task group over all classes; nuscenes: BEVFusion's six groups, or one
/// group per class for another class count).
pub fn set_detection_head(cfg: &mut BevFusionConfig, preset: Preset, kind: DetectionHeadKind) {
    let Some(old) = cfg.heads.object.as_ref() else {
        return;
    };
    if old.kind() == kind {
        return;
    }
    let (c, n) = (
        old.in_channels(),
        head_num_classes(cfg).unwrap_or(NUSCENES_CLASSES.len()),
    );
    cfg.heads.object = Some(match preset {
        Preset::Tiny => DetectionHead::tiny(kind, c, n),
        Preset::Nuscenes => DetectionHead::nuscenes(kind, c),
    });
    set_num_classes(cfg, n);
}

/// The map head's output grid of the tiny preset: [-50, 50] m at 1 m (100x100).
pub fn tiny_map_grid() -> OutGrid {
    OutGrid {
        x_range_m: [-50.0, 50.0],
        y_range_m: [-50.0, 50.0],
        cell_m: 1.0,
        nx: 100,
        ny: 100,
    }
}

/// Keeps the head of `task` only: detection drops the map head, segmentation replaces the detection head by a
/// map head on `map_grid`.
pub fn set_task_heads(cfg: &mut BevFusionConfig, task: Task, map_grid: OutGrid) {
    let c = head_in_channels(cfg);
    match task {
        Task::Detection => cfg.heads.map = None,
        Task::Segmentation => {
            cfg.heads.object = None;
            let mut map = SegmentationHeadConfig::nuscenes(c);
            map.output_grid = map_grid;
            cfg.heads.map = Some(map);
        }
    }
}

/// The pillar z range of Waymo's vehicle frame (ground at z = 0), as `calico_pretrain`'s Waymo config uses.
pub const WAYMO_Z_RANGE_M: [f32; 2] = [-2.0, 4.0];

/// The number of classes the detection head predicts (TransFusion: `num_classes`; CenterPoint: one past the
/// largest class index of its task groups); `None` without a detection head.
pub fn head_num_classes(cfg: &BevFusionConfig) -> Option<usize> {
    match cfg.heads.object.as_ref()? {
        DetectionHead::TransFusion(t) => Some(t.num_classes),
        DetectionHead::CenterPoint(c) => Some(c.tasks.iter().flatten().max().map_or(0, |m| m + 1)),
    }
}

/// Makes the detection head predict `n` classes (TransFusion: `num_classes`; CenterPoint: one group over all
/// `n` classes if it had one group, else one task group per class, unless its groups already cover `0..n`).
/// A model without a detection head is left alone.
pub fn set_num_classes(cfg: &mut BevFusionConfig, n: usize) {
    if head_num_classes(cfg) == Some(n) {
        return;
    }
    match cfg.heads.object.as_mut() {
        Some(DetectionHead::TransFusion(t)) => t.num_classes = n,
        Some(DetectionHead::CenterPoint(c)) if c.tasks.len() == 1 => c.tasks = vec![(0..n).collect()],
        Some(DetectionHead::CenterPoint(c)) => c.tasks = (0..n).map(|i| vec![i]).collect(),
        None => {}
    }
}

fn head_in_channels(cfg: &BevFusionConfig) -> usize {
    if let Some(d) = &cfg.decoder {
        return d.neck.total_out_channels();
    }
    match (&cfg.fuser, &cfg.lidar, &cfg.camera) {
        (Some(f), _, _) => f.out_channels,
        (None, Some(l), _) => l.out_channels(),
        (None, None, Some(c)) => c.vtransform.out_channels,
        _ => 0,
    }
}

impl FinetuneConfig {
    /// The config of a preset for `task` and `modality`.
    pub fn preset(preset: Preset, task: Task, modality: Modality) -> Result<Self> {
        let mut cfg = match preset {
            Preset::Tiny => Self::tiny(),
            Preset::Nuscenes => Self::nuscenes(),
        };
        cfg.rebuild_model(preset, task, modality, false)?;
        Ok(cfg)
    }

    /// CPU-sized, the default: LiDAR-only detection on the synthetic world in `data/synthetic` (keyframe sweep,
    /// `synth_train` / `synth_val`), the tiny model, AdamW lr 2e-3 wd 0.01 clip 35, cosine with a 10-step
    /// warm-up, batch 2, 20 epochs (at least 60 steps), BEVFusion's fine-tune augmentation, precise BN on 16
    /// training batches after the last step.
    pub fn tiny() -> Self {
        let image_train = ImageAugmentationConfig {
            final_size_wh_px: [176, 64],
            resize_range: [0.44, 0.52],
            bottom_crop_range: [0.0, 0.0],
            rotate_range_deg: [-5.4, 5.4],
            flip_prob: 0.5,
            mode: ImageAugMode::Random,
        };
        let image_test = ImageAugmentationConfig {
            resize_range: [0.48, 0.48],
            rotate_range_deg: [0.0, 0.0],
            flip_prob: 0.0,
            mode: ImageAugMode::Deterministic,
            ..image_train
        };
        FinetuneConfig {
            seed: 0,
            task: Task::Detection,
            fraction: 1.0,
            init: None,
            device: DeviceSpec::Cpu,
            data: FinetuneDataConfig {
                format: DatasetKind::NuScenes,
                root: PathBuf::from("data/synthetic"),
                version: "v1.0-trainval".into(),
                train_split: "synth_train".into(),
                eval_root: None,
                eval_split: "synth_val".into(),
                sweeps: 1,
                min_distance_m: 1.0,
                workers: 2,
                prefetch_batches: 2,
                cache_samples: true,
                augmentation: BevAugmentationConfig::bevfusion_finetune(),
                image_train,
                image_test,
            },
            model: {
                let mut m = BevFusionConfig::tiny_lidar(NUSCENES_CLASSES.len());
                set_detection_head(&mut m, Preset::Tiny, TINY_DETECTION_HEAD);
                m
            },
            train: TrainConfig {
                epochs: 20,
                batch_size: 2,
                optim: AdamWConfig {
                    lr: 2e-3,
                    ..AdamWConfig::calico_pretrain()
                },
                schedule: CosineSchedule {
                    warmup_steps: 10,
                    warmup_ratio: 1.0 / 3.0,
                    min_ratio: 1e-2,
                },
                min_steps: 60,
                max_steps: None,
                checkpoint_every_steps: 20,
                precise_bn_batches: 16,
                encoder_lr_scale: 1.0,
            },
            eval: EvalConfig {
                batch_size: 2,
                score_threshold: 0.0,
            },
        }
    }

    /// BEVFusion's fine-tune defaults on nuScenes (docs/method.md §2.5): LiDAR-only PointPillars +
    /// TransFusion, 10 sweeps, AdamW lr 1e-4 wd 0.01 clip 35, 20 epochs, batch 4; [`FinetuneConfig::preset`]
    /// with fusion switches to lr 2e-4 and 6 epochs. The cosine schedule (500-step warm-up from 1/3, min
    /// 1e-3) stands in for the LiDAR-only cyclic schedule. No GT paste (BEVFusion's ObjectPaste would leak
    /// labels from outside the fraction unless its database were rebuilt).
    pub fn nuscenes() -> Self {
        let tiny = Self::tiny();
        FinetuneConfig {
            data: FinetuneDataConfig {
                root: PathBuf::from("data/nuscenes"),
                train_split: "train".into(),
                eval_split: "val".into(),
                sweeps: 10,
                workers: 4,
                cache_samples: false,
                image_train: ImageAugmentationConfig::bevfusion_train(),
                image_test: ImageAugmentationConfig::bevfusion_test(),
                ..tiny.data
            },
            model: BevFusionConfig::nuscenes_lidar(),
            train: TrainConfig {
                epochs: 20,
                batch_size: 4,
                optim: AdamWConfig::calico_pretrain(),
                schedule: CosineSchedule {
                    warmup_steps: 500,
                    warmup_ratio: 1.0 / 3.0,
                    min_ratio: 1e-3,
                },
                min_steps: 0,
                max_steps: None,
                checkpoint_every_steps: 500,
                precise_bn_batches: 0,
                encoder_lr_scale: 1.0,
            },
            eval: EvalConfig {
                batch_size: 4,
                score_threshold: 0.0,
            },
            ..tiny
        }
    }

    /// Rebuilds the model for `task` and `modality` at the preset's sizes (and the preset's fusion schedule),
    /// keeping the kind of detection head the config had, and its encoders and map grid where the new model has
    /// them with the same channels (so a table cell's config switched to `--modality camera` keeps the table's
    /// BEV geometry, which its pre-trained weights need).
    pub fn set_task_modality(&mut self, preset: Preset, task: Task, modality: Modality) -> Result<()> {
        self.rebuild_model(preset, task, modality, true)
    }

    fn rebuild_model(&mut self, preset: Preset, task: Task, modality: Modality, keep: bool) -> Result<()> {
        let head = self.model.heads.object.as_ref().map(DetectionHead::kind);
        let old = self.model.clone();
        self.task = task;
        self.model = match preset {
            Preset::Tiny => tiny_model(task, modality)?,
            Preset::Nuscenes => {
                let mut m = match modality {
                    Modality::Lidar => BevFusionConfig::nuscenes_lidar(),
                    Modality::Fusion => BevFusionConfig::nuscenes(),
                    Modality::Camera => {
                        return Err(Error::InvalidArgument(
                            "the nuscenes preset has no camera-only model".into(),
                        ));
                    }
                };
                let map = SegmentationHeadConfig::nuscenes(0).output_grid;
                set_task_heads(&mut m, task, map);
                if modality == Modality::Fusion {
                    self.train.optim.lr = 2e-4;
                    self.train.epochs = 6;
                }
                m
            }
        };
        if let Some(kind) = head {
            set_detection_head(&mut self.model, preset, kind);
        }
        if keep {
            keep_geometry(&mut self.model, &old);
        }
        self.apply_dataset_to_model();
        self.model.validate()?;
        Ok(())
    }

    /// Switches the detection head to the `preset`'s head of `kind` (same BEV channels and classes); a
    /// segmentation config is left alone.
    pub fn set_detection_head(&mut self, preset: Preset, kind: DetectionHeadKind) {
        set_detection_head(&mut self.model, preset, kind);
        self.apply_dataset_to_model();
    }

    /// Switches the LiDAR branch (`model.lidar.backbone`) to `backbone` at the `preset`'s sizes
    /// ([`voxelnet_preset`]), on the pillars' z range (the dataset's), with the decoder or fuser following its
    /// channels; a camera-only config is left alone. A VoxelNet fine-tune loads a VoxelNet pre-training run
    /// (`cargo xtask pretrain --lidar voxelnet`): `load_init` refuses a LiDAR config that differs.
    pub fn set_lidar_backbone(&mut self, preset: Preset, backbone: LidarBackbone) {
        if let Some(mut lidar) = self.model.lidar.clone() {
            lidar.set_backbone(backbone, voxelnet_preset(preset));
            set_lidar_encoder(&mut self.model, lidar);
        }
    }

    /// The kind of the detection head (`None` for segmentation).
    pub fn detection_head(&self) -> Option<DetectionHeadKind> {
        self.model.heads.object.as_ref().map(DetectionHead::kind)
    }

    /// The config adapted to a dataset format, as `calico_pretrain::PretrainConfig::for_dataset` adapts a
    /// pre-training config: `data.format`; for Waymo also the detection classes of
    /// [`crate::WAYMO_CLASSES`] (vehicle, pedestrian, cyclist), the pillar z range `[-2, 4]` m of the vehicle
    /// frame (so a `cargo xtask pretrain --dataset waymo` run's LiDAR encoder loads), the splits `training` /
    /// `validation` (sub-folders of the root) and, for a preset's default root, `data/waymo-synthetic`
    /// (`data/synthetic`) or `data/waymo` (`data/nuscenes`). nuScenes changes nothing but `data.format`.
    pub fn for_dataset(&self, kind: DatasetKind) -> Self {
        let mut cfg = self.clone();
        cfg.data.format = kind;
        if kind == DatasetKind::Waymo {
            if cfg.data.root == Path::new("data/synthetic") {
                cfg.data.root = PathBuf::from(crate::waymo::SYNTHETIC_WAYMO_ROOT);
            } else if cfg.data.root == Path::new("data/nuscenes") {
                cfg.data.root = PathBuf::from("data/waymo");
            }
            cfg.data.train_split = "training".into();
            cfg.data.eval_split = "validation".into();
        }
        cfg.apply_dataset_to_model();
        cfg
    }

    /// Sets the detection head's classes to the dataset's class set and, for Waymo, the pillar z range of the
    /// vehicle frame (a no-op for nuScenes presets).
    fn apply_dataset_to_model(&mut self) {
        set_num_classes(&mut self.model, crate::waymo::num_classes(self.data.format));
        if self.data.format == DatasetKind::Waymo
            && let Some(l) = self.model.lidar.as_mut()
        {
            l.set_z_range_m(WAYMO_Z_RANGE_M);
        }
    }

    /// The model's modality.
    pub fn modality(&self) -> Modality {
        self.model.modality
    }

    /// The name of the init (`none`, or the pre-training run folder's name).
    pub fn init_name(&self) -> String {
        match &self.init {
            None => "none".into(),
            Some(p) => p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "init".into()),
        }
    }

    /// The default run folder name: `finetune-<task>-<modality>-<init>-f<fraction>-s<seed>`.
    pub fn run_name(&self) -> String {
        format!(
            "finetune-{}-{}-{}-f{}-s{}",
            self.task.name(),
            modality_name(self.modality()),
            self.init_name(),
            self.fraction,
            self.seed
        )
    }

    /// The evaluation dataset root.
    pub fn eval_root(&self) -> &Path {
        self.data.eval_root.as_deref().unwrap_or(&self.data.root)
    }
}

impl calico_train::RunConfig for FinetuneConfig {
    type Error = Error;

    /// Checks the ranges the sub-configs do not check themselves.
    fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(Error::InvalidArgument(what.to_string()));
        if !(self.fraction > 0.0 && self.fraction <= 1.0) {
            return bad("fraction must be in (0, 1]");
        }
        if self.data.sweeps == 0 || self.data.workers == 0 || self.data.prefetch_batches == 0 {
            return bad("data.sweeps, data.workers and data.prefetch_batches must be at least 1");
        }
        let t = &self.train;
        if t.epochs == 0 || t.batch_size == 0 || t.checkpoint_every_steps == 0 || self.eval.batch_size == 0 {
            return bad(
                "train.epochs, train.batch_size, train.checkpoint_every_steps, eval.batch_size must be >= 1",
            );
        }
        if !(t.encoder_lr_scale.is_finite() && t.encoder_lr_scale >= 0.0) {
            return bad("train.encoder_lr_scale must be a finite number >= 0");
        }
        if self.data.format == DatasetKind::Waymo && self.task == Task::Segmentation {
            return bad(
                "task seg is not available for data.format waymo: the Waymo Open Dataset has no map to \
                 rasterise a BEV map target from (use --task det)",
            );
        }
        let classes = crate::waymo::num_classes(self.data.format);
        if let Some(n) = head_num_classes(&self.model)
            && n != classes
        {
            return Err(Error::InvalidArgument(format!(
                "the detection head predicts {n} classes but data.format {} has {classes} ({})",
                self.data.format.name(),
                crate::waymo::class_names(self.data.format).join(", ")
            )));
        }
        match self.task {
            Task::Detection if self.model.heads.object.is_none() => {
                return bad("task det needs model.heads.object");
            }
            Task::Segmentation if self.model.heads.map.is_none() => {
                return bad("task seg needs model.heads.map");
            }
            _ => {}
        }
        if let Some(cam) = &self.model.camera {
            let [w, h] = self.data.image_train.final_size_wh_px;
            let [wt, ht] = self.data.image_test.final_size_wh_px;
            let want = cam.vtransform.image_size_hw_px;
            if [h as usize, w as usize] != want || [ht as usize, wt as usize] != want {
                return bad(
                    "data.image_train/image_test final_size_wh_px must equal the camera's image size",
                );
            }
        }
        self.data.augmentation.validate()?;
        self.data.image_train.validate()?;
        self.data.image_test.validate()?;
        if let Some(l) = &self.model.lidar {
            if l.backbone == LidarBackbone::VoxelNet && l.voxelnet.is_none() {
                return bad(
                    "model.lidar.backbone = \"voxelnet\" needs a model.lidar.voxelnet section (`cargo xtask \
                     finetune --lidar voxelnet` writes the preset's)",
                );
            }
            l.out_grid()?;
        }
        self.model.validate()?;
        Ok(())
    }
}

#[cfg(test)]
#[path = "config_tests.rs"]
mod tests;
