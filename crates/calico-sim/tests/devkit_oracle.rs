//! Opt-in (`CALICO_PYTHON_TESTS=1`): nuscenes-devkit 1.2.0 opens a generated dataset; its `points_in_box` on
//! the keyframe cloud equals every `num_lidar_pts`, its `box_velocity` equals the simulated velocity, its
//! multisweep reads 10 sweeps with the expected time lags, the custom splits resolve and every map layer
//! rasterises. The test uses calico-testkit's virtualenv `target/py/devkit` (created on first run;
//! `CALICO_DEVKIT_PYTHON` may point at an existing interpreter with the devkit instead).

mod common;

use std::path::PathBuf;
use std::process::Command;

use calico_testkit::envs::NUSCENES_DEVKIT;
use calico_testkit::python_tests_enabled;

fn python() -> PathBuf {
    match std::env::var("CALICO_DEVKIT_PYTHON") {
        Ok(p) => PathBuf::from(p),
        Err(_) => NUSCENES_DEVKIT.python().unwrap(),
    }
}

#[test]
fn devkit_agrees_with_the_simulator() {
    if !python_tests_enabled("run the nuscenes-devkit oracle") {
        return;
    }
    let mut cfg = common::small_config(21);
    cfg.lidar.sweeps_per_keyframe = 10;
    cfg.lidar.lead_in_sweeps = 9;
    let dir = tempfile::tempdir().unwrap();
    let summary = calico_sim::generate(&cfg, dir.path(), &|_| {}).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/py/devkit_check.py");
    let out = Command::new(python())
        .arg(script)
        .arg(dir.path())
        .arg(&cfg.version)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "devkit script failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let anns = v["annotations"].as_object().unwrap();
    let mut compared = 0;
    let mut velocities = 0;
    for kf in &summary.keyframes {
        let ms = &v["multisweep"][&kf.sample_token];
        assert!(
            ms[0].as_u64().unwrap() > 5 * kf.lidar_points as u64 / 2,
            "10 sweeps aggregated"
        );
        assert_eq!(
            ms[1].as_array().unwrap().len(),
            10,
            "ten distinct time lags: {ms}"
        );
        for b in &kf.boxes {
            let a = &anns[&b.annotation_token];
            assert_eq!(
                a["devkit_points_in_box"].as_u64(),
                Some(u64::from(b.num_lidar_pts)),
                "{}",
                b.category
            );
            if let (Some(vx), Some(vy)) = (a["velocity"][0].as_f64(), a["velocity"][1].as_f64()) {
                let dv = (vx - b.velocity_mps[0]).hypot(vy - b.velocity_mps[1]);
                assert!(dv < 1e-2, "velocity off by {dv}");
                velocities += 1;
            }
            compared += 1;
        }
    }
    assert_eq!(compared, anns.len());
    assert!(compared > 50 && velocities > 20, "{compared} {velocities}");
    let splits = &v["splits"];
    let n = splits["synth_train"].as_array().unwrap().len() + splits["synth_val"].as_array().unwrap().len();
    assert_eq!(n, cfg.scenes);
    for (loc, masks) in v["map_masks"].as_object().unwrap() {
        for layer in ["drivable_area", "walkway"] {
            assert!(masks[layer].as_u64().unwrap() > 1000, "{loc} {layer}: {masks}");
        }
    }
}
