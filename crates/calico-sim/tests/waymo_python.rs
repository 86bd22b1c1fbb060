//! Opt-in (`CALICO_PYTHON_TESTS=1`): a Waymo TFRecord written by calico-sim, parsed by the official protos (the
//! pregenerated `dataset_pb2` of `waymo-open-dataset-tf-2-12-0==1.6.7`, no TensorFlow) and converted with the
//! numpy port of the official `convert_range_image_to_point_cloud` (calico-data's
//! `crates/calico-data/tests/python/waymo_write_frames.py`): the points equal the simulator's within 1e-4 m,
//! and boxes, types, point counts, difficulty and camera calibrations equal what it wrote. The test shares
//! calico-data's virtualenv `target/py/waymo` (calico-testkit's `WAYMO_PROTOS`: protobuf, numpy, crc32c,
//! pillow and the unzipped wheel), creating it on first use.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use calico_sim::waymo::{WaymoOptions, generate_waymo};
use calico_testkit::envs::WAYMO_PROTOS;
use calico_testkit::{python_tests_enabled, run};
use serde_json::Value;

fn bits(v: &Value) -> f64 {
    f64::from_bits(v.as_u64().unwrap())
}

fn read_points(path: &Path) -> Vec<[f64; 9]> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(72)
        .map(|row| std::array::from_fn(|k| f64::from_le_bytes(row[k * 8..k * 8 + 8].try_into().unwrap())))
        .collect()
}

#[test]
fn official_protos_read_the_simulated_segment() {
    if !python_tests_enabled("run the Waymo proto oracle on a simulated segment") {
        return;
    }
    let mut cfg = common::small_config(5);
    cfg.scenes = 1;
    cfg.keyframes_per_scene = 2;
    cfg.lidar.azimuth_steps = 360;
    cfg.cameras.image_scale = 0.06;
    let dir = tempfile::tempdir().unwrap();
    let summary = generate_waymo(
        &cfg,
        &dir.path().join("w"),
        &WaymoOptions { keep_points: true },
        &|_| {},
    )
    .unwrap();
    let out = dir.path().join("check");
    std::fs::create_dir_all(&out).unwrap();
    let python = WAYMO_PROTOS.python().unwrap();
    let site = WAYMO_PROTOS.unzipped_dir();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/py/waymo_check.py");
    run(Command::new(&python)
        .arg(script)
        .arg(&summary.files[0])
        .arg(&out)
        .env("PYTHONPATH", &site))
    .unwrap();
    let v: Value = serde_json::from_str(&std::fs::read_to_string(out.join("frames.json")).unwrap()).unwrap();
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), summary.frame_truth.len());
    let mut max_err = 0.0f64;
    for (i, (f, truth)) in frames.iter().zip(&summary.frame_truth).enumerate() {
        assert_eq!(f["context"].as_str().unwrap(), truth.context_name);
        assert_eq!(f["timestamp_micros"].as_i64().unwrap(), truth.timestamp_micros);
        let reference = read_points(&out.join(format!("points_{i}.f64")));
        assert_eq!(reference.len(), truth.points.len(), "frame {i}");
        // The reference lists first returns sorted by laser name in row-major order, as the truth is sorted.
        for (r, t) in reference.iter().zip(&truth.points) {
            assert_eq!(r[7] as i32, t.laser as i32);
            assert_eq!(r[8], 0.0);
            assert_eq!(r[3], f64::from(t.range_m));
            assert_eq!(r[4], f64::from(t.intensity));
            for (r_k, t_k) in r[..3].iter().zip(t.xyz_m) {
                max_err = max_err.max((r_k - f64::from(t_k)).abs());
            }
        }
        let labels = f["labels"].as_array().unwrap();
        assert_eq!(labels.len(), truth.labels.len());
        for (l, t) in labels.iter().zip(&truth.labels) {
            let b = &t.box_in_vehicle;
            assert_eq!(l["id"].as_str().unwrap(), t.id);
            assert_eq!(l["type"].as_i64().unwrap(), t.label_type as i64);
            let c: Vec<f64> = l["center"].as_array().unwrap().iter().map(bits).collect();
            assert_eq!(c, [b.center.x, b.center.y, b.center.z].map(f64::from));
            // Waymo stores width (tag 4) before length (tag 5): [w, l, h] is calico's order too.
            let wlh: Vec<f64> = l["wlh"].as_array().unwrap().iter().map(bits).collect();
            assert_eq!(wlh, b.size_wlh_m.map(f64::from));
            assert_eq!(bits(&l["heading"]), f64::from(b.yaw_rad));
            assert_eq!(
                l["num_lidar_points_in_box"].as_i64().unwrap(),
                i64::from(t.num_lidar_points_in_box)
            );
            assert_eq!(
                l["detection_difficulty_level"].as_i64().unwrap(),
                t.difficulty as i64
            );
        }
        let cams = f["cameras"].as_array().unwrap();
        assert_eq!(cams.len(), summary.cameras.len());
        for (c, cam) in cams.iter().zip(&summary.cameras) {
            assert_eq!(c["name"].as_i64().unwrap(), cam.name as i64);
            assert_eq!(c["width"].as_u64().unwrap(), u64::from(cam.model.width));
            let k: Vec<f64> = c["intrinsic"].as_array().unwrap().iter().map(bits).collect();
            assert_eq!(
                &k[..4],
                &[
                    cam.model.intrinsic[(0, 0)],
                    cam.model.intrinsic[(1, 1)],
                    cam.model.intrinsic[(0, 2)],
                    cam.model.intrinsic[(1, 2)]
                ]
            );
        }
        assert!(
            f["images"]
                .as_array()
                .unwrap()
                .iter()
                .all(|im| im["jpeg_len"].as_u64().unwrap() > 100)
        );
    }
    assert!(
        max_err < 1e-4,
        "largest difference to the official-conversion port: {max_err} m"
    );
    eprintln!("largest difference to the official-conversion port: {max_err:e} m");
}
