//! A procedural driving world that writes a genuine nuScenes v1.0 dataset (tables, LiDAR sweeps, camera
//! images, semantic-prior maps and map-expansion layers) or Waymo v1 TFRecords, deterministically from a seed.
//!
//! # Overview
//!
//! - [`SimConfig`] (presets [`SimConfig::tiny`], [`SimConfig::nuscenes_like`]) fixes everything: the road grid
//!   ([`config::WorldConfig`]), the traffic ([`config::TrafficConfig`]), the LiDAR ([`config::LidarConfig`],
//!   HDL-32E by default) and the cameras ([`config::CameraConfig`]).
//! - [`world::World`] is one map location: a Manhattan grid of two-way roads ([`world::layout::RoadGrid`]) with
//!   lanes, dividers, sidewalks, zebra crossings, stop lines and car parks, plus semantic-less scenery
//!   (buildings, walls, trees, street lights, bushes). [`world::map_expansion`] writes the same network as
//!   map expansion v1.3 layers and a semantic-prior PNG.
//! - [`traffic`] spawns the ego route and the road users of a scene: all 10 detection classes (and bicycle
//!   racks) with class-typical sizes, shapes ([`objects`]) and looks ([`material`]), moving along paths or
//!   parked, never overlapping each other or the ego; car paint reflects uniformly or by its colour
//!   ([`config::CarPaint`]).
//! - [`lidar::LidarModel`] casts 32 x 1084 rays a sweep (20 Hz, 2 Hz keyframes), optionally with a detection
//!   limit that thins out dark, distant and grazing returns ([`config::LidarConfig::detection_range_10pct_m`]),
//!   and [`camera::CameraModel`] renders the six nuScenes cameras, both with parry3d against a per-instant
//!   [`raycast::Scene`].
//! - [`generate`] writes the dataset and returns a [`Summary`] with the ground truth of every keyframe.
//! - [`generate_waymo`] writes the same worlds as a Waymo Open Dataset v1 folder instead ([`waymo`]: one
//!   TFRecord of `Frame` protos per segment, five lasers as range images cast through the official pixel
//!   centres, five cameras with Waymo calibrations, laser labels) and returns a [`WaymoSummary`].
//!
//! Key design decision: the simulator writes files, not tensors. Everything downstream (the calico-data
//! reader, nuscenes-devkit, BEVFusion-style tools) reads the synthetic data through the same on-disk format
//! as the real data, so one reader serves both and the synthetic set doubles as a format oracle. All
//! randomness comes from ChaCha8 streams keyed by `(seed, purpose, ids)`, so scenes and sweeps are generated
//! in parallel and the bytes do not depend on the thread count. Annotated boxes are 3 cm larger than the
//! shapes on every side and 3 cm above the ground, so `num_lidar_pts` (counted from the written keyframe
//! cloud) does not depend on rounding.
//!
//! # Example
//!
//! ```
//! use calico_sim::{SimConfig, generate};
//!
//! let mut cfg = SimConfig::tiny();
//! cfg.scenes = 1;
//! cfg.keyframes_per_scene = 1;
//! cfg.lidar.lead_in_sweeps = 0;
//! cfg.lidar.azimuth_steps = 180;
//! cfg.cameras.image_scale = 0.05;
//! let dir = tempfile::tempdir().unwrap();
//! let summary = generate(&cfg, dir.path(), &|_| {}).unwrap();
//! assert_eq!(summary.samples, 1);
//! assert!(dir.path().join("v1.0-trainval/sample_annotation.json").exists());
//! assert!(summary.keyframes[0].lidar_points > 1000);
//! ```
//!
//! # Output
//!
//! - Tables in `<out>/v1.0-trainval/` by default ([`SimConfig::version`]); with nuscenes-devkit or calico-data
//!   select scenes with the custom splits `synth_train` / `synth_val` (`synth_mini_*`) of `splits.json`: both
//!   resolve the official names (`train`, `val`, `mini_*`) from their hard-coded nuScenes lists.
//! - One log per scene (location cycles through [`SimConfig::locations`]), one calibrated_sensor per sensor and
//!   scene, one ego_pose per sample_data. Sensors: `LIDAR_TOP` and, unless disabled, the six cameras; no radar.
//! - LiDAR sweeps at 20 Hz (with 9 lead-in sweeps before the first keyframe, pointing to the first sample),
//!   keyframes at 2 Hz; camera images at the keyframes only ([`config::CameraRate::KeyframesOnly`], the tiny
//!   default) or at 12 Hz ([`config::CameraRate::Hz12`]).
//! - Maps: `maps/expansion/<location>.json` (v1.3) and `maps/<map token>.png` (0.1 m per pixel).
//! - Simplifications: a sweep is cast from the sensor pose at its timestamp (no motion during a sweep, no
//!   rolling shutter); the ego's own body is invisible to its sensors; no radar (`num_radar_pts` is 0); road
//!   users other than the ego move on straight lines at constant speed.
//!
//! # Invariants
//!
//! - Same seed and config: byte-identical files.
//! - Every annotation's `num_lidar_pts` equals the number of points of its keyframe `.pcd.bin` inside its box.
//! - Writes are atomic and never leave the output folder.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod error;

pub mod annotate;
mod builtin;
pub mod camera;
pub mod config;
pub mod dataset;
pub mod lidar;
pub mod material;
pub mod objects;
pub mod path;
pub mod raycast;
pub mod rng;
mod scene_gen;
pub mod timeline;
pub mod traffic;
pub mod waymo;
pub mod world;

pub use builtin::{WAYMO_SPLITS, ensure_world, world_exists};
pub use config::SimConfig;
pub use dataset::{KeyframeTruth, Summary, generate, work_units};
pub use error::{Error, Result};
pub use scene_gen::{LIDAR_ROTATION_WXYZ, LIDAR_TRANSLATION_M};
pub use waymo::{WaymoOptions, WaymoSummary, generate_waymo, waymo_work_units};
