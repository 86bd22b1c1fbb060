//! Scene splits: the devkit's official lists and custom `<root>/<version>/splits.json` files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::nuscenes::split_lists;
use crate::nuscenes::tables::write_atomic;

/// A split of scenes, as named in the devkit (`nuscenes/utils/splits.py`).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Split {
    /// `train` (700 scenes: `train_detect` then `train_track`), version `*trainval`.
    Train,
    /// `val` (150), version `*trainval`.
    Val,
    /// `test` (150), version `*test`.
    Test,
    /// `mini_train` (8), version `*mini`.
    MiniTrain,
    /// `mini_val` (2), version `*mini`.
    MiniVal,
    /// `train_detect` (350), version `*trainval`.
    TrainDetect,
    /// `train_track` (350), version `*trainval`.
    TrainTrack,
    /// Any other name, looked up in `<root>/<version>/splits.json` (no version check).
    Custom(String),
}

impl Split {
    /// Parses a split name; names that are not official are [`Split::Custom`].
    pub fn parse(name: &str) -> Split {
        match name {
            "train" => Split::Train,
            "val" => Split::Val,
            "test" => Split::Test,
            "mini_train" => Split::MiniTrain,
            "mini_val" => Split::MiniVal,
            "train_detect" => Split::TrainDetect,
            "train_track" => Split::TrainTrack,
            other => Split::Custom(other.to_string()),
        }
    }

    /// The split's name.
    pub fn name(&self) -> &str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::MiniTrain => "mini_train",
            Split::MiniVal => "mini_val",
            Split::TrainDetect => "train_detect",
            Split::TrainTrack => "train_track",
            Split::Custom(name) => name,
        }
    }

    /// The version suffix an official split requires (devkit `create_splits_logs` / eval loaders).
    pub fn required_version_suffix(&self) -> Option<&'static str> {
        match self {
            Split::Train | Split::Val | Split::TrainDetect | Split::TrainTrack => Some("trainval"),
            Split::MiniTrain | Split::MiniVal => Some("mini"),
            Split::Test => Some("test"),
            Split::Custom(_) => None,
        }
    }

    /// The scene names of the split for a dataset at `root` with `version`, in list order.
    pub fn scene_names(&self, root: &Path, version: &str) -> Result<Vec<String>> {
        if let Some(needs) = self.required_version_suffix()
            && !version.ends_with(needs)
        {
            return Err(Error::SplitVersionMismatch {
                name: self.name().to_string(),
                needs,
                version: version.to_string(),
            });
        }
        let official: &[&str] = match self {
            Split::Train => {
                let mut v: Vec<String> = split_lists::TRAIN_DETECT.iter().map(|s| s.to_string()).collect();
                v.extend(split_lists::TRAIN_TRACK.iter().map(|s| s.to_string()));
                return Ok(v);
            }
            Split::Val => &split_lists::VAL,
            Split::Test => &split_lists::TEST,
            Split::MiniTrain => &split_lists::MINI_TRAIN,
            Split::MiniVal => &split_lists::MINI_VAL,
            Split::TrainDetect => &split_lists::TRAIN_DETECT,
            Split::TrainTrack => &split_lists::TRAIN_TRACK,
            Split::Custom(name) => {
                let path = custom_splits_path(root, version);
                let splits = CustomSplits::read(&path)?;
                return splits.0.get(name).cloned().ok_or_else(|| Error::UnknownSplit {
                    name: name.clone(),
                    version: version.to_string(),
                    path,
                });
            }
        };
        Ok(official.iter().map(|s| s.to_string()).collect())
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Path of the custom split file: `<root>/<version>/splits.json`.
pub fn custom_splits_path(root: &Path, version: &str) -> PathBuf {
    root.join(version).join("splits.json")
}

/// The content of a `splits.json` file: split name → scene names.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct CustomSplits(pub BTreeMap<String, Vec<String>>);

impl CustomSplits {
    /// Reads a `splits.json` file.
    pub fn read(path: &Path) -> Result<CustomSplits> {
        let bytes = crate::limits::read_capped(path, "splits file", crate::limits::MAX_TABLE_BYTES)?;
        serde_json::from_slice(&bytes).map_err(|source| Error::Json {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Writes a `splits.json` file atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        write_atomic(path, |w| {
            serde_json::to_writer_pretty(w, self).map_err(std::io::Error::other)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_lists_have_devkit_sizes() {
        let root = Path::new("/nonexistent");
        assert_eq!(
            Split::Train.scene_names(root, "v1.0-trainval").unwrap().len(),
            700
        );
        assert_eq!(Split::Val.scene_names(root, "v1.0-trainval").unwrap().len(), 150);
        let mini = Split::MiniTrain.scene_names(root, "v1.0-mini").unwrap();
        assert_eq!(mini.first().map(String::as_str), Some("scene-0061"));
        assert_eq!(
            Split::MiniVal.scene_names(root, "v1.0-mini").unwrap(),
            ["scene-0103", "scene-0916"]
        );
        let mut all: Vec<String> = Split::Train.scene_names(root, "v1.0-trainval").unwrap();
        all.extend(Split::Val.scene_names(root, "v1.0-trainval").unwrap());
        all.extend(Split::Test.scene_names(root, "v1.0-test").unwrap());
        all.sort();
        all.dedup();
        assert_eq!(all.len(), 1000);
    }

    #[test]
    fn version_suffix_is_checked() {
        let err = Split::Val.scene_names(Path::new("."), "v1.0-mini").unwrap_err();
        assert!(
            matches!(
                err,
                Error::SplitVersionMismatch {
                    needs: "trainval",
                    ..
                }
            ),
            "{err}"
        );
        assert_eq!(Split::parse("mini_val"), Split::MiniVal);
        assert_eq!(
            Split::parse("synthetic_train"),
            Split::Custom("synthetic_train".into())
        );
    }

    #[test]
    fn custom_split_file_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("v1.0-synth")).unwrap();
        let mut splits = CustomSplits::default();
        splits
            .0
            .insert("synth_train".into(), vec!["scene-a".into(), "scene-b".into()]);
        splits
            .write(&custom_splits_path(dir.path(), "v1.0-synth"))
            .unwrap();
        let names = Split::parse("synth_train")
            .scene_names(dir.path(), "v1.0-synth")
            .unwrap();
        assert_eq!(names, ["scene-a", "scene-b"]);
        let err = Split::parse("nope")
            .scene_names(dir.path(), "v1.0-synth")
            .unwrap_err();
        assert!(matches!(err, Error::UnknownSplit { .. }), "{err}");
    }
}
