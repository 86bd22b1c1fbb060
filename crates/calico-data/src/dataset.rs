//! One way to open either dataset: [`DatasetKind`], [`DatasetSpec`] and [`AnyDataset`].
//!
//! Training code that should run on nuScenes and Waymo alike opens an [`AnyDataset`] from a [`DatasetSpec`]
//! (kind, root, nuScenes version, optional split) and uses it as a [`SceneDataset`]. Two extras sit beside the
//! trait because both datasets can answer them without a branch in the caller:
//!
//! - [`AnyDataset::sample`] loads with per-call [`LoadOptions`] (e.g. images for one stage only);
//! - [`AnyDataset::stored_keyframe`] returns the keyframe's own points **as stored** (before close-point
//!   removal, in the sample's LiDAR frame) with a file-name-safe key: the nuScenes LIDAR_TOP `.pcd.bin` with
//!   its `sample_data` token, or the Waymo frame's converted points with `<context>_<timestamp>`. Per-point
//!   caches (the semantic-pooling region ids) index these points; [`StoredKeyframe::kept`] says which of them
//!   the sample keeps, so a cache entry maps onto `Sample::lidar` exactly.
//!
//! Label-fraction subsets ([`AnyDataset::label_fraction`]) keep every `k`-th nuScenes **scene** or Waymo
//! **segment** (`k = round(1 / fraction)`, starting with the first), so a subset never splits a sequence.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use calico_geometry::Box3d;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::limits::plausible_point;
use crate::nuscenes::lidar::read_pcd_bin_floats;
use crate::nuscenes::{LIDAR_CHANNEL, NuScenes, NuScenesSplit, Split};
use crate::sample::{LoadOptions, Sample, SceneDataset};
use crate::waymo::{WaymoConfig, WaymoDataset, WaymoFrame};

/// Which on-disk format a dataset root holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetKind {
    /// nuScenes v1.0: JSON tables, `.pcd.bin` sweeps, JPEG images.
    #[default]
    NuScenes,
    /// Waymo Open Dataset v1: TFRecord files of `Frame` protos, one segment per file.
    Waymo,
}

impl DatasetKind {
    /// The lower-case name used in configs and on the command line (`nuscenes`, `waymo`).
    pub fn name(self) -> &'static str {
        match self {
            DatasetKind::NuScenes => "nuscenes",
            DatasetKind::Waymo => "waymo",
        }
    }
}

impl std::str::FromStr for DatasetKind {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "nuscenes" => Ok(DatasetKind::NuScenes),
            "waymo" => Ok(DatasetKind::Waymo),
            other => Err(Error::InvalidArgument(format!(
                "unknown dataset kind {other:?} (expected nuscenes or waymo)"
            ))),
        }
    }
}

/// Where a dataset is and which part of it to use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// The format.
    pub kind: DatasetKind,
    /// nuScenes: the folder holding `samples/` and the table folder. Waymo: a folder searched recursively for
    /// `*.tfrecord` files.
    pub root: PathBuf,
    /// nuScenes table folder (`v1.0-trainval`, ...); unused for Waymo.
    pub version: String,
    /// nuScenes: a split name (`train`, `synth_val`, a key of `splits.json`). Waymo: a sub-folder of the root
    /// (`training`, `validation`). `None`: everything.
    pub split: Option<String>,
    /// What [`SceneDataset::get`] loads.
    pub load: LoadOptions,
}

/// An opened nuScenes split or Waymo folder behind one type.
#[derive(Debug)]
pub enum AnyDataset {
    /// The keyframes of a nuScenes split.
    NuScenes(NuScenesSplit),
    /// Every frame of the Waymo segments.
    Waymo(WaymoDataset),
}

/// A keyframe's own points as stored, for per-point caches.
#[derive(Debug, Clone)]
pub struct StoredKeyframe {
    /// A file-name-safe key, unique within the dataset (nuScenes `sample_data` token, Waymo
    /// `<context>_<timestamp_micros>`).
    pub key: String,
    /// `[x, y, z, intensity, 5th value]` per point in the sample's LiDAR frame, in storage order (nuScenes: the
    /// `.pcd.bin` with its ring index; Waymo: the converted range images, 5th value 0).
    pub floats: Vec<f32>,
    /// The keyframe's boxes in the same frame.
    pub boxes: Vec<Box3d>,
}

impl StoredKeyframe {
    /// Number of stored points.
    pub fn len(&self) -> usize {
        self.floats.len() / 5
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.floats.len() < 5
    }

    /// Stored points that are not [`plausible_point`]s (NaN, infinite or absurd): the sample drops them and
    /// the pooling gives them region -1; a caller that pools or trains on the keyframe warns when this is not 0.
    pub fn invalid_points(&self) -> usize {
        self.floats
            .chunks_exact(5)
            .filter(|p| !plausible_point(p))
            .count()
    }

    /// Whether the sample keeps each stored point: a [`plausible_point`] (finite x, y, z and intensity,
    /// coordinates within bounds) outside the square `|x| < min_distance_m && |y| < min_distance_m` (the rule of
    /// both readers).
    pub fn kept(&self, min_distance_m: f32) -> impl Iterator<Item = bool> + '_ {
        self.floats
            .chunks_exact(5)
            .map(move |p| keeps_point(p, min_distance_m))
    }
}

/// The readers' keyframe filter on one `[x, y, z, intensity, ..]` point: a [`plausible_point`] outside the
/// close-point square.
pub(crate) fn keeps_point(p: &[f32], min_distance_m: f32) -> bool {
    plausible_point(p) && !(p[0].abs() < min_distance_m && p[1].abs() < min_distance_m)
}

/// Whether a key can be used as a file name (non-empty ASCII letters, digits, `-` and `_`).
pub fn is_plain_key(key: &str) -> bool {
    !key.is_empty()
        && key
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// Opens the dataset of `spec`.
pub fn open_dataset(spec: &DatasetSpec) -> Result<AnyDataset> {
    match spec.kind {
        DatasetKind::NuScenes => {
            let nusc = Arc::new(NuScenes::open(&spec.root, &spec.version)?);
            let split = match &spec.split {
                Some(name) => NuScenesSplit::new(nusc, &Split::parse(name), spec.load.clone())?,
                None => NuScenesSplit::all(nusc, spec.load.clone())?,
            };
            Ok(AnyDataset::NuScenes(split))
        }
        DatasetKind::Waymo => {
            let root = match &spec.split {
                Some(sub) if is_plain_key(sub) => spec.root.join(sub),
                Some(sub) => {
                    return Err(Error::InvalidArgument(format!(
                        "waymo split {sub:?} is not a plain sub-folder name"
                    )));
                }
                None => spec.root.clone(),
            };
            let config = WaymoConfig {
                load: spec.load.clone(),
                ..WaymoConfig::full()
            };
            Ok(AnyDataset::Waymo(WaymoDataset::open_with(root, config)?))
        }
    }
}

/// Whether `root` looks like a dataset of `kind` (nuScenes: `<root>/<version>/sample.json`; Waymo: at least
/// one `*.tfrecord` under the root).
pub fn dataset_exists(kind: DatasetKind, root: &Path, version: &str) -> bool {
    match kind {
        DatasetKind::NuScenes => root.join(version).join("sample.json").is_file(),
        DatasetKind::Waymo => crate::waymo::tfrecord_files(root).is_ok_and(|f| !f.is_empty()),
    }
}

impl AnyDataset {
    /// The format.
    pub fn kind(&self) -> DatasetKind {
        match self {
            AnyDataset::NuScenes(_) => DatasetKind::NuScenes,
            AnyDataset::Waymo(_) => DatasetKind::Waymo,
        }
    }

    /// Loads sample `index` with explicit options (instead of the ones it was opened with).
    pub fn sample(&self, index: usize, load: &LoadOptions) -> Result<Sample> {
        match self {
            AnyDataset::NuScenes(split) => split.nuscenes().load(nuscenes_sample(split, index)?, load),
            AnyDataset::Waymo(ds) => ds.sample(index, load),
        }
    }

    /// The sequence (nuScenes scene, Waymo segment) of sample `index`, as an index among the kept sequences.
    pub fn sequence_of(&self, index: usize) -> Result<usize> {
        match self {
            AnyDataset::NuScenes(split) => {
                let sample = nuscenes_sample(split, index)?;
                let nusc = split.nuscenes();
                split
                    .scenes()
                    .iter()
                    .position(|&s| nusc.scene_samples(s).contains(&sample))
                    .ok_or(Error::IndexOutOfRange {
                        index,
                        len: split.len(),
                    })
            }
            AnyDataset::Waymo(ds) => ds.segment_of(index),
        }
    }

    /// The label-fraction subset: every `k`-th scene or segment, `k = round(1 / fraction)`.
    pub fn label_fraction(&self, fraction: f64) -> Result<AnyDataset> {
        match self {
            AnyDataset::NuScenes(split) => Ok(AnyDataset::NuScenes(split.label_fraction(fraction)?)),
            AnyDataset::Waymo(ds) => Ok(AnyDataset::Waymo(ds.label_fraction(fraction)?)),
        }
    }

    /// [`AnyDataset::sample`] and [`AnyDataset::stored_keyframe`] together (a Waymo frame is decoded and
    /// converted once for both).
    pub fn sample_and_stored(&self, index: usize, load: &LoadOptions) -> Result<(Sample, StoredKeyframe)> {
        match self {
            AnyDataset::NuScenes(_) => Ok((self.sample(index, load)?, self.stored_keyframe(index)?)),
            AnyDataset::Waymo(ds) => {
                let (sample, frame) = ds.sample_and_frame(index, load)?;
                Ok((sample, checked(waymo_stored(&frame))?))
            }
        }
    }

    /// The keyframe's own points as stored, with a file-name-safe key and the boxes (see [`StoredKeyframe`]).
    pub fn stored_keyframe(&self, index: usize) -> Result<StoredKeyframe> {
        let stored = match self {
            AnyDataset::NuScenes(split) => {
                let nusc = split.nuscenes();
                let sample = nuscenes_sample(split, index)?;
                let sd = nusc.keyframe(sample, LIDAR_CHANNEL)?;
                let rec = &nusc.tables().sample_data[sd];
                let path = nusc.blob_path("sample_data", &rec.token, &rec.filename)?;
                StoredKeyframe {
                    key: rec.token.clone(),
                    floats: read_pcd_bin_floats(&path)?,
                    boxes: nusc
                        .annotations(sample)?
                        .into_iter()
                        .map(|a| a.box_in_lidar)
                        .collect(),
                }
            }
            AnyDataset::Waymo(ds) => waymo_stored(&ds.frame(index)?),
        };
        checked(stored)
    }
}

fn waymo_stored(frame: &WaymoFrame) -> StoredKeyframe {
    StoredKeyframe {
        key: format!("{}_{}", frame.context_name, frame.timestamp_micros),
        floats: frame
            .points
            .iter()
            .flat_map(|p| [p.x_m, p.y_m, p.z_m, p.intensity, 0.0])
            .collect(),
        boxes: frame
            .labels
            .iter()
            .filter(|l| l.class.is_some())
            .map(|l| l.box_in_vehicle)
            .collect(),
    }
}

fn checked(stored: StoredKeyframe) -> Result<StoredKeyframe> {
    if !is_plain_key(&stored.key) {
        return Err(Error::InvalidArgument(format!(
            "keyframe key {:?} is not a plain file name",
            stored.key
        )));
    }
    Ok(stored)
}

fn nuscenes_sample(split: &NuScenesSplit, index: usize) -> Result<usize> {
    split
        .sample_indices()
        .get(index)
        .copied()
        .ok_or(Error::IndexOutOfRange {
            index,
            len: split.len(),
        })
}

impl SceneDataset for AnyDataset {
    fn len(&self) -> usize {
        match self {
            AnyDataset::NuScenes(split) => split.len(),
            AnyDataset::Waymo(ds) => ds.len(),
        }
    }

    fn get(&self, index: usize) -> Result<Sample> {
        match self {
            AnyDataset::NuScenes(split) => split.get(index),
            AnyDataset::Waymo(ds) => ds.get(index),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_parse_and_serialise_lowercase() {
        for k in [DatasetKind::NuScenes, DatasetKind::Waymo] {
            assert_eq!(k.name().parse::<DatasetKind>().unwrap(), k);
            assert_eq!(serde_json::to_string(&k).unwrap(), format!("\"{}\"", k.name()));
        }
        assert!("kitti".parse::<DatasetKind>().is_err());
        assert_eq!(DatasetKind::default(), DatasetKind::NuScenes);
    }

    #[test]
    fn keys_and_the_keep_rule() {
        assert!(is_plain_key("seg_123-4") && !is_plain_key("") && !is_plain_key("../x"));
        let k = StoredKeyframe {
            key: "k".into(),
            floats: vec![
                0.5,
                0.5,
                0.0,
                1.0,
                0.0,
                5.0,
                0.0,
                0.0,
                1.0,
                0.0,
                f32::NAN,
                9.0,
                0.0,
                1.0,
                0.0,
            ],
            boxes: Vec::new(),
        };
        assert_eq!(k.len(), 3);
        assert_eq!(k.kept(1.0).collect::<Vec<_>>(), vec![false, true, false]);
        assert_eq!(k.kept(0.0).collect::<Vec<_>>(), vec![true, true, false]);
    }
}
