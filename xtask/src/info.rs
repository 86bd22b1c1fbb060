//! `cargo xtask info`: one JSON object describing a nuScenes-format dataset (real or synthetic).
//!
//! Output: `{"scenes": n, "samples": n, "keyframes": [{"sample_token": "...", "points": n,
//! "points_10_sweeps": n, "annotations": {"car": n, ...}}, ...]}`, keyframes in dataset order (scenes in
//! table order, samples in chain order). `points` counts the keyframe's LIDAR_TOP file, `points_10_sweeps` what
//! nuscenes-devkit's `LidarPointCloud.from_file_multisweep(nsweeps=10, min_distance=1.0)` returns, and
//! `annotations` the sample's annotations for each of the 10 detection classes (all 10 keys, zeros included).
//!
//! With `--dataset waymo` (every `*.tfrecord` under `--root`, `--version` unused) it prints
//! `{"frames": [{"context": "...", "timestamp_micros": t, "points_first_return": n, "points_both_returns": n,
//! "labels": {"vehicle": n, "pedestrian": n, "sign": n, "cyclist": n}}, ...]}`, point counts over all five lasers.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use calico_data::DetectionClass;
use calico_data::nuscenes::NuScenes;
use rayon::prelude::*;
use serde::Serialize;

/// Arguments of `cargo xtask info`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset root (the folder holding `samples/`, `sweeps/`, `maps/` and the version folder).
    #[arg(long)]
    pub root: PathBuf,
    /// Version folder name (`v1.0-mini`, `v1.0-trainval`, ...); required for nuScenes.
    #[arg(long)]
    pub version: Option<String>,
    /// Which on-disk format `--root` holds.
    #[arg(long, value_enum, default_value_t = DatasetKind::Nuscenes)]
    pub dataset: DatasetKind,
}

/// The dataset formats calico reads (`--dataset` of `info`, `pool`, `pretrain` and `--format` of `synth`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DatasetKind {
    /// nuScenes v1.0 (JSON tables, `.pcd.bin`, JPEG).
    Nuscenes,
    /// Waymo Open Dataset v1 (TFRecord files of `Frame` protos).
    Waymo,
}

impl DatasetKind {
    /// calico-data's kind.
    pub fn kind(self) -> calico_data::DatasetKind {
        match self {
            DatasetKind::Nuscenes => calico_data::DatasetKind::NuScenes,
            DatasetKind::Waymo => calico_data::DatasetKind::Waymo,
        }
    }
}

#[derive(Serialize)]
struct Info {
    scenes: usize,
    samples: usize,
    keyframes: Vec<Keyframe>,
}

#[derive(Serialize)]
struct Keyframe {
    sample_token: String,
    points: usize,
    points_10_sweeps: usize,
    annotations: BTreeMap<&'static str, usize>,
}

/// Runs `cargo xtask info`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.dataset == DatasetKind::Waymo {
        let info = calico_data::waymo::waymo_info(&args.root)
            .with_context(|| format!("reading the Waymo dataset under {}", args.root.display()))?;
        println!("{}", serde_json::to_string(&info)?);
        return Ok(());
    }
    let version = args
        .version
        .context("--version is required for a nuScenes dataset")?;
    let nusc = NuScenes::open(&args.root, &version)
        .with_context(|| format!("opening {} version {version}", args.root.display()))?;
    let order: Vec<usize> = nusc.ordered_samples().collect();
    let keyframes = order
        .par_iter()
        .map(|&sample| {
            let s = nusc.keyframe_summary(sample)?;
            let annotations = DetectionClass::ALL
                .iter()
                .map(|c| (c.name(), s.annotations[c.index()]))
                .collect();
            Ok(Keyframe {
                sample_token: s.sample_token,
                points: s.points,
                points_10_sweeps: s.points_10_sweeps,
                annotations,
            })
        })
        .collect::<calico_data::Result<Vec<_>>>()?;
    let info = Info {
        scenes: nusc.tables().scene.len(),
        samples: nusc.tables().sample.len(),
        keyframes,
    };
    println!("{}", serde_json::to_string(&info)?);
    Ok(())
}
