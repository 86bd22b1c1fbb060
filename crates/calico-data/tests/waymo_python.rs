//! Opt-in oracle test (`CALICO_PYTHON_TESTS=1`): frames written by the official Waymo protos (the pregenerated
//! `dataset_pb2` of the `waymo-open-dataset-tf-2-12-0==1.6.7` wheel, no TensorFlow) read back by our reader, with
//! points equal to a numpy port of the official `convert_range_image_to_point_cloud` within 1e-4 m, and boxes,
//! calibrations and camera poses equal.
//!
//! It uses calico-testkit's virtualenv `target/py/waymo` (`WAYMO_PROTOS`: protobuf, numpy, crc32c, pillow, and the
//! wheel's pure-Python modules unzipped there; created on first run, nothing is committed).

use std::path::{Path, PathBuf};
use std::process::Command;

use calico_data::SceneDataset;
use calico_data::waymo::{DifficultyLevel, LaserName, WaymoDataset, waymo_info};
use calico_testkit::envs::WAYMO_PROTOS;
use calico_testkit::{python_tests_enabled, run};
use nalgebra::{Matrix3, Matrix4};
use serde_json::Value;

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/waymo_write_frames.py")
}

/// The script writes doubles as their bit patterns so that they compare exactly.
fn f64_of(v: &Value) -> f64 {
    f64::from_bits(v.as_u64().unwrap())
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(f64_of).collect()
}

fn matrix(v: &Value) -> Matrix4<f64> {
    Matrix4::from_row_slice(&f64s(v))
}

fn read_points(path: &Path) -> Vec<[f64; 9]> {
    let bytes = std::fs::read(path).unwrap();
    bytes
        .chunks_exact(72)
        .map(|row| std::array::from_fn(|k| f64::from_le_bytes(row[k * 8..k * 8 + 8].try_into().unwrap())))
        .collect()
}

#[test]
fn official_protos_read_back_with_official_points() {
    if !python_tests_enabled("run the Waymo proto oracle test") {
        return;
    }
    let python = WAYMO_PROTOS.python().unwrap();
    let site = WAYMO_PROTOS.unzipped_dir();
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("waymo_python_oracle");
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    run(Command::new(&python)
        .arg(script())
        .arg(&out)
        .args(["--frames", "3", "--seed", "11"])
        .env("PYTHONPATH", &site))
    .unwrap();
    let expected: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("expected.json")).unwrap()).unwrap();
    let frames = expected["frames"].as_array().unwrap();
    let ds = WaymoDataset::open(&out).unwrap();
    assert_eq!(ds.len(), frames.len());
    let mut max_err = 0.0f64;
    for (i, exp) in frames.iter().enumerate() {
        let frame = ds.frame(i).unwrap();
        assert_eq!(frame.context_name, exp["context"].as_str().unwrap());
        assert_eq!(frame.timestamp_micros, exp["timestamp_micros"].as_i64().unwrap());
        assert!(
            (frame.global_from_vehicle.to_homogeneous() - matrix(&exp["pose"]))
                .abs()
                .max()
                < 1e-9
        );

        let reference = read_points(&out.join(format!("points_{i}.f64")));
        assert_eq!(reference.len(), exp["num_points"].as_u64().unwrap() as usize);
        assert_eq!(frame.points.len(), reference.len(), "frame {i}: point count");
        for (k, (p, r)) in frame.points.iter().zip(&reference).enumerate() {
            let err = (f64::from(p.x_m) - r[0])
                .abs()
                .max((f64::from(p.y_m) - r[1]).abs())
                .max((f64::from(p.z_m) - r[2]).abs());
            max_err = max_err.max(err);
            assert!(err < 1e-4, "frame {i} point {k}: {p:?} vs {r:?}");
            assert_eq!(f64::from(p.range_m), r[3]);
            assert_eq!(f64::from(p.intensity), r[4]);
            assert_eq!(f64::from(p.elongation), r[5]);
            assert_eq!(p.in_no_label_zone, r[6] > 0.5);
            assert_eq!(p.laser as i32 as f64, r[7]);
            assert_eq!(f64::from(p.return_index), r[8]);
        }
        assert!(
            frame
                .points
                .iter()
                .any(|p| p.laser == LaserName::Top && p.return_index == 1)
        );

        for (cal, e) in frame
            .laser_calibrations
            .iter()
            .zip(exp["laser_calibrations"].as_array().unwrap())
        {
            assert_eq!(cal.laser as i64, e["name"].as_i64().unwrap());
            assert_eq!(cal.beam_inclinations, f64s(&e["beam_inclinations"]));
            assert_eq!(cal.beam_inclination_min, f64_of(&e["min"]));
            assert_eq!(cal.beam_inclination_max, f64_of(&e["max"]));
            assert!(
                (cal.vehicle_from_laser.to_homogeneous() - matrix(&e["extrinsic"]))
                    .abs()
                    .max()
                    < 1e-9
            );
        }
        check_cameras_and_labels(&ds, i, &frame, exp);
    }
    eprintln!(
        "max |xyz - reference| = {max_err:.3e} m over {} frames",
        frames.len()
    );

    let info = waymo_info(&out).unwrap();
    for (f, e) in info.frames.iter().zip(frames) {
        assert_eq!(f.points_both_returns, e["num_points"].as_u64().unwrap() as usize);
        assert_eq!(
            f.points_first_return,
            e["points_first_return"].as_u64().unwrap() as usize
        );
        let n = |t: i64| {
            e["labels"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|l| l["type"].as_i64() == Some(t))
                .count()
        };
        assert_eq!(
            [
                f.labels.vehicle,
                f.labels.pedestrian,
                f.labels.sign,
                f.labels.cyclist
            ],
            [n(1), n(2), n(3), n(4)]
        );
    }
}

fn check_cameras_and_labels(
    ds: &WaymoDataset,
    i: usize,
    frame: &calico_data::waymo::WaymoFrame,
    exp: &Value,
) {
    let sample = ds.get(i).unwrap();
    let cams = exp["camera_calibrations"].as_array().unwrap();
    assert_eq!(sample.cameras.len(), 5);
    let waymo_from_optical = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let vehicle_from_global = matrix(&exp["pose"]).try_inverse().unwrap();
    for ((cam, e), im) in sample
        .cameras
        .iter()
        .zip(cams)
        .zip(exp["images"].as_array().unwrap())
    {
        assert_eq!(cam.image.width() as u64, e["width"].as_u64().unwrap());
        assert_eq!(cam.image.height() as u64, e["height"].as_u64().unwrap());
        let k = f64s(&e["intrinsic"]);
        assert_eq!(
            cam.intrinsics,
            Matrix3::new(k[0], 0.0, k[2], 0.0, k[1], k[3], 0.0, 0.0, 1.0)
        );
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&waymo_from_optical);
        let ego_from_camera = matrix(&e["extrinsic"]) * m;
        assert!(
            (cam.ego_from_camera.to_homogeneous() - ego_from_camera)
                .abs()
                .max()
                < 1e-9
        );
        let lidar_from_camera = vehicle_from_global * matrix(&im["pose"]) * ego_from_camera;
        assert!(
            (cam.lidar_from_camera.to_homogeneous() - lidar_from_camera)
                .abs()
                .max()
                < 1e-6
        );
        // The synthetic JPEG has red = column ramp: the left edge is dark, the right edge bright.
        let (w, h) = (cam.image.width(), cam.image.height());
        assert!(cam.image.get_pixel(0, h / 2)[0] < 40 && cam.image.get_pixel(w - 1, h / 2)[0] > 215);
    }
    let labels = exp["labels"].as_array().unwrap();
    assert_eq!(frame.labels.len(), labels.len());
    for (l, e) in frame.labels.iter().zip(labels) {
        let c = f64s(&e["center"]);
        let b = &l.box_in_vehicle;
        assert_eq!(
            [b.center.x, b.center.y, b.center.z],
            [c[0] as f32, c[1] as f32, c[2] as f32]
        );
        let wlh = f64s(&e["wlh"]);
        assert_eq!(b.size_wlh_m, [wlh[0] as f32, wlh[1] as f32, wlh[2] as f32]);
        assert_eq!(b.yaw_rad, f64_of(&e["heading"]) as f32);
        let s = f64s(&e["speed"]);
        assert_eq!(b.velocity_mps, [s[0] as f32, s[1] as f32]);
        assert_eq!(l.id, e["id"].as_str().unwrap());
        assert_eq!(l.label_type as i64, e["type"].as_i64().unwrap());
        let level = e["detection_difficulty_level"].as_i64().unwrap();
        let pts = e["num_lidar_points_in_box"].as_i64().unwrap();
        let effective = match (level, pts) {
            (0, p) if p <= 5 => DifficultyLevel::Level2,
            (0, _) | (1, _) => DifficultyLevel::Level1,
            _ => DifficultyLevel::Level2,
        };
        assert_eq!(l.effective_detection_level(), effective);
    }
    let classified = labels.iter().filter(|e| e["type"].as_i64() != Some(0)).count();
    assert_eq!(sample.annotations.len(), classified);
    assert_eq!(sample.lidar.len(), frame.points.len());
    assert_eq!(sample.ego_from_lidar, nalgebra::Isometry3::identity());
}
