//! Replays the inputs the fuzzer found (`fuzz/regressions/<target>/*`, minimized crash, hang and allocation
//! inputs, each a fixed bug) through the fuzz targets' own entry points (`fuzz/entries/data.rs`), so CI keeps them
//! fixed without the fuzzer; then the same entry points on genuine files of the tiny fixture and on damaged
//! copies of them, so the invariants the entries assert are exercised on every run.

use std::path::{Path, PathBuf};

use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
use calico_data::nuscenes::tables::TABLE_NAMES;
use calico_testkit::fuzz::{damaged_copies as damaged, replay_regressions};

#[allow(dead_code)]
#[path = "../../../fuzz/entries/data.rs"]
mod entries;

/// Replays the regression inputs of `target`, failing with the files that panic again.
fn replay(target: &str, entry: impl Fn(&[u8])) {
    if let Err(files) = replay_regressions(target, entry) {
        panic!("regression inputs of {target} panic again: {files:#?}");
    }
}

struct World {
    _dir: tempfile::TempDir,
    root: PathBuf,
    version_dir: PathBuf,
}

fn world() -> World {
    let dir = tempfile::tempdir().unwrap();
    let spec = FixtureSpec::tiny();
    write_fixture(dir.path(), &spec).unwrap();
    let root = dir.path().to_path_buf();
    let version_dir = root.join(&spec.version);
    World {
        _dir: dir,
        root,
        version_dir,
    }
}

fn find(dir: &Path, suffix: &str) -> PathBuf {
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.to_string_lossy().ends_with(suffix) {
                return p;
            }
        }
    }
    panic!("no {suffix} under {}", dir.display());
}

#[test]
fn nuscenes_table_inputs_replay() {
    replay("nuscenes_table", entries::nuscenes_table);
    let w = world();
    for (i, name) in TABLE_NAMES.iter().enumerate() {
        let json = std::fs::read(w.version_dir.join(format!("{name}.json"))).unwrap();
        for input in damaged(&json) {
            let mut data = vec![i as u8];
            data.extend(input);
            entries::nuscenes_table(&data);
        }
    }
}

#[test]
fn nuscenes_tables_inputs_replay() {
    let w = world();
    replay("nuscenes_tables", |d| entries::nuscenes_tables(d, &w.root));
    let mut object = serde_json::Map::new();
    for name in TABLE_NAMES {
        let json = std::fs::read(w.version_dir.join(format!("{name}.json"))).unwrap();
        object.insert(name.to_string(), serde_json::from_slice(&json).unwrap());
    }
    let genuine = serde_json::to_vec(&object).unwrap();
    for input in damaged(&genuine) {
        entries::nuscenes_tables(&input, &w.root);
    }
}

#[test]
fn pcd_inputs_replay() {
    replay("pcd", entries::pcd);
    let w = world();
    let bin = std::fs::read(find(&w.root.join("samples"), ".pcd.bin")).unwrap();
    let mut data: Vec<u8> = [1.5f64, -2.0, 0.3, 0.8, 0.0, 0.0, 0.6]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    data.extend(&bin);
    let mut with_nan = data.clone();
    with_nan[56..60].copy_from_slice(&f32::NAN.to_le_bytes());
    with_nan[76..80].copy_from_slice(&1e9f32.to_le_bytes());
    for input in damaged(&data).into_iter().chain([with_nan]) {
        entries::pcd(&input);
    }
}

#[test]
fn map_expansion_inputs_replay() {
    replay("map_expansion", entries::map_expansion);
    let w = world();
    let json = std::fs::read(find(&w.root.join("maps"), ".json")).unwrap();
    for input in damaged(&json) {
        entries::map_expansion(&input);
    }
}

#[test]
fn image_inputs_replay() {
    replay("image", entries::image);
    let w = world();
    let jpg = std::fs::read(find(&w.root.join("samples"), ".jpg")).unwrap();
    for input in damaged(&jpg) {
        for mode in [0u8, 1] {
            let mut data = vec![mode];
            data.extend(&input);
            entries::image(&data);
        }
    }
}

#[test]
fn waymo_inputs_replay() {
    replay("tfrecord", entries::tfrecord);
    replay("frame", entries::frame);
    replay("range_image", entries::range_image);
    let image: Vec<f32> = (0..2 * 3 * 4).map(|i| i as f32 * 0.5).collect();
    let compressed = calico_data::waymo::compress_matrix_float(&image, &[2, 3, 4]);
    for input in damaged(&compressed) {
        entries::range_image(&input);
    }
}
