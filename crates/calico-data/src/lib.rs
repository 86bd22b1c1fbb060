//! Typed readers for driving datasets on disk: nuScenes v1.0 (tables, multi-sweep LiDAR, cameras, boxes,
//! splits, BEV map targets) and the Waymo Open Dataset, behind one [`SceneDataset`] trait.
//!
//! # Overview
//!
//! - [`Sample`]: one annotated keyframe in its LiDAR frame: the aggregated [`PointCloud`] of [`LidarPoint`]s
//!   (x, y, z, intensity, time lag), the [`CameraFrame`]s with intrinsics and extrinsics, and the
//!   [`Annotation`] boxes ([`calico_geometry::Box3d`]) with a [`ClassLabel`].
//! - [`SceneDataset`]: `len` + `get(index) -> Result<Sample>`, implemented by
//!   [`nuscenes::NuScenesSplit`] and [`waymo::WaymoDataset`]; [`LoadOptions`] says how many sweeps and whether
//!   images are decoded.
//! - [`open_dataset`]: a [`DatasetSpec`] (a [`DatasetKind`], root, version, split) opened as an [`AnyDataset`],
//!   so callers handle nuScenes and Waymo with one type (per-call load options, label fractions by scene or
//!   segment, and [`StoredKeyframe`]: the keyframe points as stored, for per-point caches).
//! - [`nuscenes::Tables`]: the 13 nuScenes tables as serde structs, read and written atomically (the synthetic
//!   world in calico-sim writes datasets with them); [`nuscenes::NuScenes`]: an opened dataset with every token
//!   link checked at load; [`nuscenes::Split`]: official and `splits.json` splits;
//!   [`nuscenes::MapExpansion`] / [`nuscenes::BevMapTarget`]: the BEVFusion 6×200×200 map target.
//! - [`nuscenes::fixture`]: a small deterministic dataset writer for tests and benches.
//!
//! Key design decision: the reader reproduces nuscenes-devkit's numerics rather than reinventing them: the
//! multi-sweep cloud is composed exactly as `LidarPointCloud.from_file_multisweep` (4×4 in f64, square close-point
//! removal, keyframe first), boxes go global → ego → lidar as `get_sample_data`, and map masks follow the
//! OpenCV rules of `NuScenesMap.get_map_mask`. An opt-in test (`CALICO_PYTHON_TESTS=1`) checks all three against
//! the devkit itself, so "nuScenes-compatible" is a tested claim. All links are resolved once at
//! [`nuscenes::NuScenes::open`], so a dangling token fails there, named, and never mid-training.
//!
//! Bad input never panics: a `.pcd.bin` whose length is not a multiple of 20 bytes, a missing table or blob,
//! a dangling token, a `filename` escaping the root (with `..`, absolute, or through a symbolic link that resolves
//! outside it) and an undecodable image are [`Error`]s naming the file or record; no size read from a file
//! allocates before it is checked ([`limits`] lists every bound); LiDAR points with NaN/inf (or absurd)
//! coordinates or intensity are **dropped and counted** ([`Sample::invalid_points_dropped`],
//! [`StoredKeyframe::invalid_points`]), while a non-finite box or calibration, or an absurd pose, is an
//! [`Error`]. Every reader has a bytes-level entry point (`parse_table`, `pcd_bin_floats`,
//! `MapExpansion::from_slice`, [`camera_image::decode_image_bytes`], `TfRecordReader` over a slice, the
//! `Frame` proto) that the cargo-fuzz targets in `fuzz/` call.
//!
//! # Example
//!
//! ```
//! use std::sync::Arc;
//! use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
//! use calico_data::nuscenes::{NuScenes, NuScenesSplit};
//! use calico_data::{LoadOptions, SceneDataset};
//!
//! let dir = tempfile::tempdir().unwrap();
//! let spec = FixtureSpec::tiny();
//! write_fixture(dir.path(), &spec).unwrap();
//! let nusc = Arc::new(NuScenes::open(dir.path(), &spec.version).unwrap());
//! let all = NuScenesSplit::all(nusc, LoadOptions::nuscenes()).unwrap();
//! let sample = all.get(2).unwrap();
//! assert_eq!(all.len(), 6);
//! assert_eq!(sample.cameras.len(), 6);
//! assert!(sample.keyframe_points < sample.lidar.len(), "older sweeps follow the keyframe");
//! assert!(sample.lidar.points[..sample.keyframe_points].iter().all(|p| p.time_lag_s == 0.0));
//! ```
//!
//! # Invariants
//!
//! - Every index stored by an opened [`nuscenes::NuScenes`] is valid; loading never looks a token up.
//! - `Sample::lidar` holds the keyframe's points first (`keyframe_points` of them, lag 0), then older sweeps.
//! - Only this crate does dataset file IO; every write is atomic (temp file + rename).
//!
//! Sibling crates: calico-geometry (frames, boxes, BEV grids), calico-sim (writes datasets with
//! [`nuscenes::Tables`]), calico-models and calico-contrast (consume [`Sample`]s).
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

pub mod camera_image;
pub mod dataset;
mod error;
pub mod limits;
pub mod nuscenes;
mod root;
pub mod sample;
pub mod waymo;

pub use dataset::{AnyDataset, DatasetKind, DatasetSpec, StoredKeyframe, dataset_exists, open_dataset};
pub use error::{Error, Result};
pub use nuscenes::{DetectionClass, Tables};
pub use sample::{
    Annotation, CameraFrame, CameraId, ClassLabel, LidarPoint, LoadOptions, PointCloud, Sample, SceneDataset,
    WaymoClass,
};
