//! Opt-in parity test against nuscenes-devkit 1.2.0 (`CALICO_PYTHON_TESTS=1`).
//!
//! Uses calico-testkit's virtualenv `target/py/devkit` (`nuscenes-devkit==1.2.0`, created on first run),
//! writes a fixture dataset with multi-sweep chains, tracked boxes and a map expansion, dumps what calico-data
//! reads, and runs `tests/python/devkit_parity.py`, which checks that the devkit opens the dataset, that its
//! `from_file_multisweep` cloud and LiDAR-frame boxes equal ours to 1e-4, and that its BEV map masks (with the
//! Shapely-2 divider fix) match our rasterisation with IoU >= 0.99 per class.

use std::path::Path;
use std::process::Command;

use calico_data::nuscenes::NuScenes;
use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
use calico_geometry::BevGrid;
use calico_testkit::envs::NUSCENES_DEVKIT;
use calico_testkit::python_tests_enabled;

fn dump_ours(nusc: &NuScenes, out: &Path) {
    std::fs::create_dir_all(out).unwrap();
    let grid = BevGrid::new([-50.0, 50.0], [-50.0, 50.0], 0.5).unwrap();
    for sample in nusc.ordered_samples() {
        let token = &nusc.tables().sample[sample].token;
        let ms = nusc.multisweep(sample, 10, 1.0).unwrap();
        let bytes: Vec<u8> = ms.cloud.as_flat().iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(out.join(format!("{token}.points.f32")), bytes).unwrap();
        let boxes: Vec<serde_json::Value> = nusc
            .annotations(sample)
            .unwrap()
            .iter()
            .map(|a| {
                let b = &a.box_in_lidar;
                serde_json::json!({
                    "instance_token": a.instance_token,
                    "center": [b.center.x, b.center.y, b.center.z],
                    "wlh": b.size_wlh_m,
                    "yaw": b.yaw_rad,
                    "velocity": b.velocity_mps,
                })
            })
            .collect();
        std::fs::write(
            out.join(format!("{token}.boxes.json")),
            serde_json::to_vec(&boxes).unwrap(),
        )
        .unwrap();
        let summary = nusc.keyframe_summary(sample).unwrap();
        let info = serde_json::json!({
            "points": summary.points,
            "points_10_sweeps": summary.points_10_sweeps,
            "annotations": calico_data::DetectionClass::ALL
                .iter()
                .map(|c| (c.name().to_string(), serde_json::json!(summary.annotations[c.index()])))
                .collect::<serde_json::Map<_, _>>(),
        });
        std::fs::write(
            out.join(format!("{token}.info.json")),
            serde_json::to_vec(&info).unwrap(),
        )
        .unwrap();
        let map = nusc.map_target(sample, &grid).unwrap();
        std::fs::write(out.join(format!("{token}.map.u8")), &map.masks).unwrap();
    }
}

fn run_script(python: &Path, root: &Path, version: &str, ours: &Path) -> (serde_json::Value, bool) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/devkit_parity.py");
    let output = Command::new(python)
        .arg(&script)
        .arg(root)
        .arg(version)
        .arg(ours)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    eprintln!("devkit report: {stdout}");
    eprintln!("{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value =
        serde_json::from_str(stdout.trim()).expect("the script prints a json report");
    (report, output.status.success())
}

/// The same checks on any nuScenes-format dataset, e.g. one written by `cargo xtask synth`:
/// `CALICO_PYTHON_TESTS=1 CALICO_PARITY_ROOT=DIR CALICO_PARITY_VERSION=V cargo test -p calico-data --test devkit_parity`.
#[test]
fn devkit_agrees_on_an_external_dataset() {
    let (Ok(root), Ok(version)) = (
        std::env::var("CALICO_PARITY_ROOT"),
        std::env::var("CALICO_PARITY_VERSION"),
    ) else {
        eprintln!("skipped: set CALICO_PARITY_ROOT and CALICO_PARITY_VERSION to check an external dataset");
        return;
    };
    if !python_tests_enabled("run the nuscenes-devkit parity test") {
        return;
    }
    let python = NUSCENES_DEVKIT.python().unwrap();
    let nusc = NuScenes::open(&root, &version).unwrap();
    let ours = tempfile::tempdir().unwrap();
    dump_ours(&nusc, ours.path());
    let (report, ok) = run_script(&python, Path::new(&root), &version, ours.path());
    assert_eq!(
        report["samples"].as_u64().unwrap() as usize,
        nusc.tables().sample.len()
    );
    assert_eq!(
        report["failures"].as_array().unwrap().len(),
        0,
        "{}",
        report["failures"]
    );
    assert!(ok);
}

#[test]
fn devkit_agrees_with_calico_reader() {
    if !python_tests_enabled("run the nuscenes-devkit parity test") {
        return;
    }
    let python = NUSCENES_DEVKIT.python().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let spec = FixtureSpec {
        scenes: 3,
        samples_per_scene: 5,
        sweeps_per_interval: 5,
        lead_sweeps: 3,
        points_per_sweep: 3000,
        objects_per_scene: 25,
        seed: 11,
        ..FixtureSpec::tiny()
    };
    write_fixture(dir.path(), &spec).unwrap();
    let nusc = NuScenes::open(dir.path(), &spec.version).unwrap();
    let ours = dir.path().join("ours");
    dump_ours(&nusc, &ours);
    let (report, ok) = run_script(&python, dir.path(), &spec.version, &ours);
    assert_eq!(report["samples"], 15);
    assert!(report["points"].as_u64().unwrap() > 100_000);
    assert!(report["boxes"].as_u64().unwrap() > 100);
    assert_eq!(report["info_checked"], 15);
    for class in [
        "drivable_area",
        "ped_crossing",
        "walkway",
        "stop_line",
        "carpark_area",
        "divider",
    ] {
        assert!(
            report["map_pixels"][class].as_u64().unwrap() > 0,
            "{class} never appears in the devkit masks"
        );
    }
    assert_eq!(
        report["failures"].as_array().unwrap().len(),
        0,
        "{}",
        report["failures"]
    );
    assert!(ok);
}
