//! Generating a whole dataset: worlds, scenes, sensor blobs, the 13 tables, maps and `splits.json`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_data::nuscenes::tables::{
    ATTRIBUTE_NAMES, Attribute, CATEGORY_NAMES, Category, MapRecord, Sensor, Tables, VISIBILITY_LEVELS,
    Visibility, write_atomic,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use crate::annotate::TruthBox;
use crate::camera::CameraModel;
use crate::config::{Location, SimConfig};
use crate::error::{Error, Result};
use crate::lidar::LidarModel;
use crate::rng::{Domain, token};
use crate::scene_gen::{SceneOut, generate_scene};
use crate::timeline::Timeline;
use crate::world::World;
use crate::world::map_expansion::{build_map_expansion, write_map_expansion, write_prior_png};

/// The LiDAR channel.
pub const LIDAR_CHANNEL: &str = "LIDAR_TOP";

/// Ground truth of one keyframe as generated (what a reader must reproduce).
#[derive(Debug, Clone, Serialize)]
pub struct KeyframeTruth {
    /// `sample` token.
    pub sample_token: String,
    /// Scene name.
    pub scene_name: String,
    /// Keyframe timestamp (µs).
    pub timestamp_us: i64,
    /// LIDAR_TOP file, relative to the dataset root.
    pub lidar_filename: String,
    /// Points in that file.
    pub lidar_points: usize,
    /// LIDAR_TOP sensor to global at the keyframe.
    pub global_from_lidar: Isometry3<f64>,
    /// Annotations.
    pub boxes: Vec<TruthBox>,
}

/// What was written, with counts and timings.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Output folder.
    pub root: PathBuf,
    /// Table folder name.
    pub version: String,
    /// Scenes.
    pub scenes: usize,
    /// Samples (keyframes).
    pub samples: usize,
    /// sample_data rows.
    pub sample_data: usize,
    /// LiDAR sweeps written.
    pub lidar_sweeps: usize,
    /// Camera images written.
    pub camera_images: usize,
    /// Annotations.
    pub annotations: usize,
    /// Annotations per category.
    pub per_category: BTreeMap<String, usize>,
    /// Mean LIDAR_TOP points per keyframe.
    pub mean_points_per_keyframe: f64,
    /// Wall time (s).
    pub wall_s: f64,
    /// Ground truth per keyframe, in table order.
    pub keyframes: Vec<KeyframeTruth>,
}

/// Shared state of one generation run.
pub(crate) struct Ctx<'a> {
    pub cfg: &'a SimConfig,
    pub out: &'a Path,
    pub worlds: Vec<Option<World>>,
    pub lidar: LidarModel,
    pub cameras: Vec<CameraModel>,
    pub sensor_tokens: Vec<String>,
    pub category_tokens: BTreeMap<&'static str, String>,
    pub attribute_tokens: BTreeMap<&'static str, String>,
    pub progress: &'a (dyn Fn(u64) + Sync),
}

impl Ctx<'_> {
    pub fn world(&self, loc: Location) -> Result<&World> {
        self.worlds[loc.index()]
            .as_ref()
            .ok_or(Error::NoRoute { location: loc.name() })
    }
}

/// Channels written: LIDAR_TOP first, then the cameras in rig order.
pub fn channels(cfg: &SimConfig) -> Vec<&'static str> {
    let mut v = vec![LIDAR_CHANNEL];
    if cfg.cameras.enabled {
        v.extend(crate::camera::RIG.iter().map(|c| c.channel));
    }
    v
}

/// Number of progress units [`generate`] reports: one per LiDAR sweep and one per camera frame (6 images).
pub fn work_units(cfg: &SimConfig) -> u64 {
    let rate = cfg.cameras.enabled.then_some(cfg.cameras.rate);
    let tl = Timeline::new(0, cfg.keyframes_per_scene, &cfg.lidar, rate);
    (cfg.scenes * (tl.lidar.len() + tl.camera.len())) as u64
}

fn create_dir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))
}

/// Generates the dataset of `cfg` into `out`, which must be empty or not exist yet. `progress` is called with
/// increments of [`work_units`].
pub fn generate(cfg: &SimConfig, out: &Path, progress: &(dyn Fn(u64) + Sync)) -> Result<Summary> {
    cfg.validate()?;
    let start = Instant::now();
    if out.exists() {
        let mut entries = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?;
        if entries.next().is_some() {
            return Err(Error::InvalidArgument(format!(
                "output folder {} is not empty; choose an empty or new folder",
                out.display()
            )));
        }
    }
    for ch in channels(cfg) {
        create_dir(&out.join("samples").join(ch))?;
        create_dir(&out.join("sweeps").join(ch))?;
    }
    create_dir(&out.join("maps").join("expansion"))?;
    let version_dir = out.join(&cfg.version);
    create_dir(&version_dir)?;

    let used: Vec<Location> = Location::ALL
        .into_iter()
        .filter(|l| (0..cfg.scenes).any(|i| cfg.locations[i % cfg.locations.len()] == *l))
        .collect();
    let mut worlds: Vec<Option<World>> = (0..4).map(|_| None).collect();
    let built: Vec<World> = used
        .par_iter()
        .map(|&l| World::generate(&cfg.world, l, cfg.seed))
        .collect();
    for w in built {
        let idx = w.location.index();
        worlds[idx] = Some(w);
    }
    let mut tables = meta_tables(cfg);
    let map_tokens: Vec<String> = used
        .iter()
        .map(|l| token(cfg.seed, Domain::MetaToken, &[5, l.index() as u64]))
        .collect();
    used.par_iter()
        .zip(&map_tokens)
        .try_for_each(|(l, map_token)| -> Result<()> {
            let w = worlds[l.index()]
                .as_ref()
                .ok_or(Error::NoRoute { location: l.name() })?;
            let exp = build_map_expansion(&w.grid, cfg.seed, l.index());
            write_map_expansion(
                &exp,
                &out.join("maps")
                    .join("expansion")
                    .join(format!("{}.json", l.name())),
            )?;
            write_prior_png(&w.grid, &out.join("maps").join(format!("{map_token}.png")))
        })?;

    let ctx = Ctx {
        cfg,
        out,
        worlds,
        lidar: LidarModel::new(&cfg.lidar),
        cameras: if cfg.cameras.enabled {
            CameraModel::rig(cfg.cameras.image_scale)
        } else {
            Vec::new()
        },
        sensor_tokens: tables.sensor.iter().map(|s| s.token.clone()).collect(),
        category_tokens: CATEGORY_NAMES
            .iter()
            .copied()
            .zip(tables.category.iter().map(|c| c.token.clone()))
            .collect(),
        attribute_tokens: ATTRIBUTE_NAMES
            .iter()
            .copied()
            .zip(tables.attribute.iter().map(|a| a.token.clone()))
            .collect(),
        progress,
    };
    let scenes: Vec<SceneOut> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| generate_scene(&ctx, i))
        .collect::<Result<_>>()?;

    let mut summary = Summary {
        root: out.to_path_buf(),
        version: cfg.version.clone(),
        scenes: scenes.len(),
        samples: 0,
        sample_data: 0,
        lidar_sweeps: 0,
        camera_images: 0,
        annotations: 0,
        per_category: BTreeMap::new(),
        mean_points_per_keyframe: 0.0,
        wall_s: 0.0,
        keyframes: Vec::new(),
    };
    let mut logs_by_location: BTreeMap<usize, Vec<String>> = BTreeMap::new();
    for s in scenes {
        logs_by_location
            .entry(s.location.index())
            .or_default()
            .push(s.log.token.clone());
        summary.lidar_sweeps += s.lidar_sweeps;
        summary.camera_images += s.camera_images;
        tables.log.push(s.log);
        tables.scene.push(s.scene);
        tables.sample.extend(s.samples);
        tables.sample_data.extend(s.sample_data);
        tables.ego_pose.extend(s.ego_pose);
        tables.calibrated_sensor.extend(s.calibrated_sensor);
        tables.instance.extend(s.instances);
        tables.sample_annotation.extend(s.annotations);
        summary.keyframes.extend(s.truth);
    }
    for (l, map_token) in used.iter().zip(&map_tokens) {
        tables.map.push(MapRecord {
            token: map_token.clone(),
            log_tokens: logs_by_location.remove(&l.index()).unwrap_or_default(),
            category: "semantic_prior".to_string(),
            filename: format!("maps/{map_token}.png"),
        });
    }
    tables.write_dir(&version_dir)?;
    write_splits(cfg, &tables, &version_dir)?;

    summary.samples = tables.sample.len();
    summary.sample_data = tables.sample_data.len();
    summary.annotations = tables.sample_annotation.len();
    for kf in &summary.keyframes {
        for b in &kf.boxes {
            *summary.per_category.entry(b.category.to_string()).or_default() += 1;
        }
    }
    let pts: usize = summary.keyframes.iter().map(|k| k.lidar_points).sum();
    summary.mean_points_per_keyframe = pts as f64 / summary.keyframes.len().max(1) as f64;
    summary.wall_s = start.elapsed().as_secs_f64();
    Ok(summary)
}

/// Sensors, categories, attributes and visibility levels (shared by all scenes).
fn meta_tables(cfg: &SimConfig) -> Tables {
    let seed = cfg.seed;
    let mut t = Tables::default();
    for (k, ch) in channels(cfg).into_iter().enumerate() {
        let modality = if ch == LIDAR_CHANNEL { "lidar" } else { "camera" };
        t.sensor.push(Sensor {
            token: token(seed, Domain::MetaToken, &[2, k as u64]),
            channel: ch.to_string(),
            modality: modality.to_string(),
        });
    }
    for (k, name) in CATEGORY_NAMES.iter().enumerate() {
        t.category.push(Category {
            token: token(seed, Domain::MetaToken, &[3, k as u64]),
            name: name.to_string(),
            description: format!("calico-sim {name}"),
            index: None,
        });
    }
    for (k, name) in ATTRIBUTE_NAMES.iter().enumerate() {
        t.attribute.push(Attribute {
            token: token(seed, Domain::MetaToken, &[4, k as u64]),
            name: name.to_string(),
            description: format!("calico-sim {name}"),
        });
    }
    for (k, level) in VISIBILITY_LEVELS.iter().enumerate() {
        t.visibility.push(Visibility {
            token: (k + 1).to_string(),
            level: level.to_string(),
            description: format!("visibility of whole object is {level}"),
        });
    }
    t
}

/// `splits.json`: the custom splits `synth_train`/`synth_val` (every `val_every`-th scene is val; at least one
/// val scene when there are two or more scenes) and `synth_mini_train`/`synth_mini_val` (their first 8 and 2
/// scenes). The same lists are also stored under `train`/`val`/`mini_train`/`mini_val` for tools that read the
/// file directly, but nuscenes-devkit and calico-data resolve those four names from their hard-coded official
/// lists and never read them here: select the synthetic splits by their `synth_*` names.
fn write_splits(cfg: &SimConfig, tables: &Tables, version_dir: &Path) -> Result<()> {
    let names: Vec<&str> = tables.scene.iter().map(|s| s.name.as_str()).collect();
    let mut val: Vec<&str> = names
        .iter()
        .enumerate()
        .filter(|(i, _)| i % cfg.val_every == cfg.val_every - 1)
        .map(|(_, n)| *n)
        .collect();
    if val.is_empty() && names.len() >= 2 {
        val.push(names[names.len() - 1]);
    }
    let train: Vec<&str> = names.iter().copied().filter(|n| !val.contains(n)).collect();
    let mut splits: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    splits.insert("mini_train", train.iter().copied().take(8).collect());
    splits.insert("mini_val", val.iter().copied().take(2).collect());
    splits.insert("synth_mini_train", train.iter().copied().take(8).collect());
    splits.insert("synth_mini_val", val.iter().copied().take(2).collect());
    splits.insert("synth_train", train.clone());
    splits.insert("synth_val", val.clone());
    splits.insert("train", train);
    splits.insert("val", val);
    write_atomic(&version_dir.join("splits.json"), |w| {
        serde_json::to_writer_pretty(&mut *w, &splits).map_err(std::io::Error::other)
    })?;
    Ok(())
}

/// Writes bytes atomically to `path`.
pub(crate) fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| std::io::Write::write_all(w, bytes))?;
    Ok(())
}

/// Ego-to-global transform of an ego state (z = 0), from the exact numbers written to `ego_pose`.
pub(crate) fn ego_pose_numbers(xy: [f32; 2], yaw_rad: f32) -> ([f64; 3], [f64; 4]) {
    let h = 0.5 * f64::from(yaw_rad);
    (
        [f64::from(xy[0]), f64::from(xy[1]), 0.0],
        [h.cos(), 0.0, 0.0, h.sin()],
    )
}

/// Isometry of a translation and a `[w, x, y, z]` quaternion.
pub(crate) fn iso(t: [f64; 3], q: [f64; 4]) -> Isometry3<f64> {
    let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    Isometry3::from_parts(Translation3::from(Vector3::from(t)), uq)
}
