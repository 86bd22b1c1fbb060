//! Fine-tuning pre-trained BEV encoders on a fraction of the labels, for 3-D detection and BEV map
//! segmentation, with nuScenes or Waymo evaluation.
//!
//! # Overview
//!
//! - [`FinetuneConfig`] (strict TOML; presets [`FinetuneConfig::tiny`], the CPU default on the synthetic
//!   world, and [`FinetuneConfig::nuscenes`], BEVFusion's fine-tune defaults; dotted overrides with
//!   [`FinetuneConfig::with_overrides`]): the [`Task`], the label fraction, the pre-trained init, the data and
//!   augmentations, the whole BEVFusion model ([`calico_models::config::BevFusionConfig`]), optimisation and
//!   evaluation.
//! - [`FinetuneData`] opens the label fraction (every `round(1/f)`-th training scene, docs/method.md §6;
//!   `data.format` nuScenes or Waymo through [`calico_data::open_dataset`], Waymo keeping whole segments);
//!   [`build_batch`] makes the typed [`TrainBatch`] of a step, with BEVFusion's global rotation / scale /
//!   translation / flip applied to points, boxes, camera geometry and map targets alike.
//! - [`load_init`] puts a pre-training run's encoders in place through the run's `encoders.json`
//!   ([`calico_train::Exports`]: `encoders.lidar.*` and `encoders.camera.*` with the checkpoint and config of
//!   each), after checking that each exported config equals the model's (the camera's without its
//!   `backbone_init`); fuser, decoder and heads stay random. [`load_backbone_init`] loads the camera
//!   backbone's `camera.backbone_init` (ImageNet weights, `calico_models::camera::import`) when no pre-trained
//!   camera encoder replaces it; `init.json` records both.
//! - [`run`] / [`resume`]: the run folder (`config.toml`, `init.json`, `metrics.jsonl`, `loss.png`,
//!   `checkpoints/{last,final}.safetensors`, `summary.json`, and `run.lock`, held while a process trains
//!   into it), then the evaluation: `results_nusc.json` in the official submission format and `metrics.json`
//!   (detection: the `cargo xtask eval` object; segmentation: IoU per class at BEVFusion's thresholds and
//!   mIoU). TensorBoard event files: the steps ([`calico_train::STEP_EVENTS`]), and the metrics as `eval/`
//!   scalars with `loss.png` ([`calico_train::OUTPUT_EVENTS`]).
//! - Waymo ([`FinetuneConfig::for_dataset`]): detection only, over [`WAYMO_CLASSES`] (vehicle, pedestrian,
//!   cyclist) in the vehicle frame; the evaluation writes `results_waymo.json` ([`WaymoResults`]) and a
//!   `metrics.json` with AP / APH at LEVEL_1 and LEVEL_2 from [`calico_eval::waymo`].
//! - [`FinetunedModel`] opens a run folder for inference: evaluation samples, detections, submission,
//!   metrics (the API the robustness harness builds on).
//!
//! A key design decision: a training batch is a pure function of `(seed, epoch, batch index)`, as in
//! calico-pretrain. The keyframe order of an epoch, every augmentation and every image warp come from ChaCha8
//! generators keyed by those numbers, so prefetch workers may build batches in any order, the same seed gives
//! the same losses, and a run stopped and resumed from its checkpoint (weights, AdamW moments, step and the
//! checked data position) continues exactly. There is no ground-truth paste: only the fraction's own keyframes
//! are ever loaded, so no label from outside the fraction reaches the model.
//!
//! # Example
//!
//! ```
//! use calico_finetune::{FinetuneConfig, Preset, RunConfig, Task};
//! use calico_models::config::Modality;
//! use std::path::Path;
//!
//! let cfg = FinetuneConfig::preset(Preset::Tiny, Task::Segmentation, Modality::Fusion)?
//!     .with_overrides(&["fraction=0.05", "seed=2", "train.epochs=4"])?;
//! assert_eq!(cfg.run_name(), "finetune-seg-fusion-none-f0.05-s2");
//! assert!(cfg.model.heads.map.is_some() && cfg.model.heads.object.is_none());
//! // The resolved config round-trips through TOML, and unknown keys are refused.
//! let text = cfg.to_toml()?;
//! assert_eq!(FinetuneConfig::from_toml_str(&text, Path::new("run/config.toml"))?, cfg);
//! assert!(cfg.with_overrides(&["train.epochz=3"]).is_err());
//! # Ok::<(), calico_finetune::Error>(())
//! ```
//!
//! Sibling crates: calico-models (the network), calico-images (the camera image path), calico-data (reader,
//! splits, map targets), calico-eval (metrics and the submission format), calico-train (the run lifecycle and
//! the exports of pre-training runs); calico-study runs the label-efficiency table over it.
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod config;
mod data;
mod error;
mod model;
mod predict;
mod train;
mod waymo;

pub use calico_models::model::{CAMERA_PREFIX, LIDAR_PREFIX};
pub use calico_train::{DeviceSpec, Existing, Observer, Preset, RunConfig, RunOptions, Silent};
pub use config::{
    EvalConfig, FinetuneConfig, FinetuneDataConfig, TINY_DETECTION_HEAD, TINY_FUSER_INIT, Task, TrainConfig,
    WAYMO_Z_RANGE_M, head_num_classes, modality_name, parse_modality, set_detection_head, set_lidar_encoder,
    set_num_classes, set_task_heads, tiny_map_grid, tiny_model, voxelnet_preset,
};
pub use data::{
    FinetuneData, ImageBatch, InputBatch, LabelSource, TrainBatch, augmented_points, batch_rng, build_batch,
    class_index, dataset_spec, epoch_order, eval_input, gt_boxes, lidar_order, load_options, map_target,
    schedule_steps, steps_per_epoch,
};
pub use error::{Error, Result};
pub use model::{InitReport, LoadedPart, Network, load_backbone_init, load_init};
pub use predict::{
    ClassIou, EvalOutcome, FinetunedModel, MAP_CLASS_NAMES, SegmentationReport, default_attribute,
    label_detections,
};
pub use train::{Evaluation, FinetuneSummary, StepRecord, resume, run};
pub use waymo::{
    SYNTHETIC_WAYMO_ROOT, WAYMO_CLASSES, WaymoResultBox, WaymoResults, class_names, num_classes,
    waymo_class_index, waymo_prediction,
};
