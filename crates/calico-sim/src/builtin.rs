//! Writing a world into a folder once: the built-in synthetic datasets that `cargo xtask pretrain`,
//! `finetune` and `table` use when the user has no nuScenes or Waymo, generated whole or not at all.

use std::path::{Path, PathBuf};

use calico_data::DatasetKind;

use crate::config::SimConfig;
use crate::error::{Error, Result};

/// The sub-folders of a Waymo world written by [`ensure_world`]: every third segment (in file order) is in
/// `validation`, the others in `training`.
pub const WAYMO_SPLITS: [&str; 2] = ["training", "validation"];

/// Whether `root` holds the world [`ensure_world`] writes for `format` (nuScenes: `<root>/<version>`'s
/// tables; Waymo: `*.tfrecord` segments in both [`WAYMO_SPLITS`]).
pub fn world_exists(format: DatasetKind, root: &Path, version: &str) -> bool {
    match format {
        DatasetKind::NuScenes => calico_data::dataset_exists(format, root, version),
        DatasetKind::Waymo => WAYMO_SPLITS
            .iter()
            .all(|s| calico_data::dataset_exists(format, &root.join(s), "")),
    }
}

/// Writes the world of `sim` to `root` in `format` unless it is there already; returns whether it wrote.
/// A non-empty `root` that holds no such world is refused (never overwritten). The world is generated into
/// a temporary sibling folder and renamed into place, so an interrupted generation never leaves half a
/// dataset at `root`. `progress` receives [`work_units`](crate::work_units) (nuScenes) or
/// [`waymo_work_units`](crate::waymo_work_units) (Waymo).
pub fn ensure_world(
    sim: &SimConfig,
    root: &Path,
    format: DatasetKind,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<bool> {
    if world_exists(format, root, &sim.version) {
        return Ok(false);
    }
    sim.validate()?;
    if format == DatasetKind::Waymo && sim.scenes < 2 {
        return Err(Error::InvalidArgument(format!(
            "a synthetic Waymo world needs at least 2 segments (one for validation), got {}",
            sim.scenes
        )));
    }
    let non_empty = root.exists()
        && std::fs::read_dir(root)
            .map_err(calico_io::io_err("read folder", root))?
            .next()
            .is_some();
    if non_empty {
        let what = match format {
            DatasetKind::NuScenes => format!("no {} dataset", sim.version),
            DatasetKind::Waymo => "no training/ and validation/ Waymo segments".to_string(),
        };
        return Err(Error::NotAWorld {
            path: root.to_path_buf(),
            what,
        });
    }
    calico_io::replace_atomic(root, |tmp| match format {
        DatasetKind::NuScenes => crate::generate(sim, tmp, progress).map(drop),
        DatasetKind::Waymo => write_waymo_splits(sim, tmp, progress),
    })?;
    Ok(true)
}

/// Generates the Waymo segments into `<tmp>/all`, then moves each into its split folder.
fn write_waymo_splits(sim: &SimConfig, tmp: &Path, progress: &(dyn Fn(u64) + Sync)) -> Result<()> {
    let all = tmp.join("all");
    let summary = crate::generate_waymo(sim, &all, &crate::WaymoOptions::default(), progress)?;
    let mut files: Vec<PathBuf> = summary.files.clone();
    files.sort();
    for (i, file) in files.iter().enumerate() {
        let sub = tmp.join(WAYMO_SPLITS[usize::from(i % 3 == 2)]);
        std::fs::create_dir_all(&sub).map_err(calico_io::io_err("create folder", &sub))?;
        let name = file
            .file_name()
            .ok_or_else(|| Error::InvalidArgument(format!("segment file {} has no name", file.display())))?;
        std::fs::rename(file, sub.join(name)).map_err(calico_io::io_err("move", file))?;
    }
    std::fs::remove_dir_all(&all).map_err(calico_io::io_err("remove", &all))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_empty_folder_without_a_world_is_refused_and_kept() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("notes.txt"), b"mine").unwrap();
        for format in [DatasetKind::NuScenes, DatasetKind::Waymo] {
            let mut sim = SimConfig::tiny();
            sim.scenes = 2;
            let err = ensure_world(&sim, dir.path(), format, &|_| {}).unwrap_err();
            assert!(matches!(err, Error::NotAWorld { .. }), "{err}");
            assert!(err.to_string().contains("not empty"), "{err}");
        }
        assert_eq!(std::fs::read(dir.path().join("notes.txt")).unwrap(), b"mine");
        let mut one = SimConfig::tiny();
        one.scenes = 1;
        let empty = dir.path().join("empty");
        assert!(ensure_world(&one, &empty, DatasetKind::Waymo, &|_| {}).is_err());
        assert!(!empty.exists(), "nothing is written for a refused world");
    }
}
