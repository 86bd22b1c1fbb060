//! Synthetic world -> files -> calico-data reader: boxes, calibrations, point counts, attributes and maps
//! read back equal what the simulator generated; `num_lidar_pts` equals an independent points-in-box count
//! (calico-geometry) on the written keyframe cloud.

mod common;

use std::collections::HashMap;

use calico_data::nuscenes::{LIDAR_CHANNEL, NuScenes, Split};
use calico_geometry::BevGrid;
use calico_geometry::frames::yaw_from_rotation;
use calico_sim::camera::CameraModel;
use calico_sim::{LIDAR_ROTATION_WXYZ, LIDAR_TRANSLATION_M, Summary};
use nalgebra::{Point3, UnitQuaternion, Vector3};

fn generate() -> (tempfile::TempDir, Summary, calico_sim::SimConfig) {
    let cfg = common::small_config(5);
    let dir = tempfile::tempdir().unwrap();
    let summary = calico_sim::generate(&cfg, dir.path(), &|_| {}).unwrap();
    (dir, summary, cfg)
}

fn angle_diff(a: f64, b: f64) -> f64 {
    (a - b + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

#[test]
fn reader_returns_what_the_simulator_generated() {
    let (dir, summary, cfg) = generate();
    let nusc = NuScenes::open(dir.path(), &cfg.version).unwrap();
    assert_eq!(nusc.tables().sample.len(), summary.samples);
    assert_eq!(summary.keyframes.len(), cfg.scenes * cfg.keyframes_per_scene);
    let cams = CameraModel::rig(cfg.cameras.image_scale);
    let mut checked_boxes = 0;
    let mut checked_velocities = 0;
    for kf in &summary.keyframes {
        let s = nusc.sample_index(&kf.sample_token).unwrap();
        assert_eq!(nusc.keyframe_point_count(s).unwrap(), kf.lidar_points);
        let sd = nusc.keyframe(s, LIDAR_CHANNEL).unwrap();
        // Calibrations.
        let ego_from_lidar = nusc.ego_from_sensor(sd);
        let expected = calico_geometry::frames::isometry_from_wxyz(LIDAR_TRANSLATION_M, LIDAR_ROTATION_WXYZ);
        assert!(
            (ego_from_lidar.to_homogeneous() - expected.to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        let global_from_lidar = nusc.global_from_ego(sd) * ego_from_lidar;
        let d = global_from_lidar.to_homogeneous() - kf.global_from_lidar.to_homogeneous();
        assert!(
            d.abs().max() < 1e-9,
            "global_from_lidar differs by {}",
            d.abs().max()
        );
        let frames = nusc.cameras(s).unwrap();
        assert_eq!(frames.len(), 6);
        for (f, cam) in frames.iter().zip(&cams) {
            assert_eq!(f.camera.channel(), cam.spec.channel);
            assert!((f.intrinsics - cam.intrinsic).abs().max() < 1e-9);
            let d = f.ego_from_camera.to_homogeneous() - cam.ego_from_camera.to_homogeneous();
            assert!(d.abs().max() < 1e-12);
            assert_eq!((f.image.width(), f.image.height()), (cam.width, cam.height));
        }
        // Boxes, in the LiDAR frame.
        let lidar_from_global = kf.global_from_lidar.inverse();
        let truth: HashMap<&str, &calico_sim::annotate::TruthBox> =
            kf.boxes.iter().map(|b| (b.instance_token.as_str(), b)).collect();
        let anns = nusc.annotations(s).unwrap();
        let detection = kf
            .boxes
            .iter()
            .filter(|b| b.category != "static_object.bicycle_rack")
            .count();
        assert_eq!(anns.len(), detection);
        for a in &anns {
            let t = truth[a.instance_token.as_str()];
            let c = lidar_from_global * Point3::from(t.center_m);
            let b = &a.box_in_lidar;
            let dc =
                (Vector3::new(b.center.x as f64, b.center.y as f64, b.center.z as f64) - c.coords).norm();
            assert!(dc < 1e-3, "centre off by {dc}");
            for k in 0..3 {
                assert!((b.size_wlh_m[k] as f64 - t.size_wlh_m[k]).abs() < 1e-5);
            }
            let yaw_global = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), t.yaw_rad);
            let yaw = yaw_from_rotation(&(lidar_from_global.rotation * yaw_global));
            assert!(angle_diff(b.yaw_rad as f64, yaw).abs() < 1e-5);
            assert_eq!(a.num_lidar_pts, t.num_lidar_pts);
            assert_eq!(a.attribute.as_deref(), t.attribute);
            assert_eq!(a.category, t.category);
            assert_eq!(a.visibility, Some(t.visibility));
            // Objects move on straight lines at constant speed: the devkit's finite-difference velocity
            // equals the simulated one wherever it is defined.
            if b.velocity_mps[0].is_finite() {
                let v = lidar_from_global.rotation * Vector3::new(t.velocity_mps[0], t.velocity_mps[1], 0.0);
                let dv = (b.velocity_mps[0] as f64 - v.x).hypot(b.velocity_mps[1] as f64 - v.y);
                assert!(dv < 1e-2, "velocity off by {dv}");
                checked_velocities += 1;
            }
            checked_boxes += 1;
        }
    }
    assert!(checked_boxes > 50, "{checked_boxes}");
    assert!(checked_velocities > 20, "{checked_velocities}");
    // The custom splits resolve through the reader; the map expansion rasterises with non-empty layers.
    let val = Split::parse("synth_val")
        .scene_names(dir.path(), &cfg.version)
        .unwrap();
    let train = Split::parse("synth_train")
        .scene_names(dir.path(), &cfg.version)
        .unwrap();
    assert_eq!(val.len() + train.len(), cfg.scenes);
    let target = nusc.map_target(0, &BevGrid::bevfusion_map()).unwrap();
    for class in calico_data::nuscenes::MapClass::ALL {
        let set = target.class_mask(class).iter().filter(|&&v| v > 0).count();
        if matches!(
            class,
            calico_data::nuscenes::MapClass::DrivableArea | calico_data::nuscenes::MapClass::Walkway
        ) {
            assert!(set > 1000, "{class:?} has {set} cells");
        }
    }
}

#[test]
fn num_lidar_pts_equals_points_in_box_of_the_written_cloud() {
    let (dir, summary, cfg) = generate();
    let nusc = NuScenes::open(dir.path(), &cfg.version).unwrap();
    let mut nonzero = 0;
    for kf in &summary.keyframes {
        let s = nusc.sample_index(&kf.sample_token).unwrap();
        // The keyframe sweep alone, no close-point removal: exactly the written file, in its LiDAR frame.
        let cloud = nusc.multisweep(s, 1, 0.0).unwrap();
        assert_eq!(cloud.cloud.len(), kf.lidar_points);
        for a in nusc.annotations(s).unwrap() {
            let n = cloud
                .cloud
                .points
                .iter()
                .filter(|p| a.box_in_lidar.contains(&Point3::new(p.x_m, p.y_m, p.z_m)))
                .count();
            assert_eq!(n as u32, a.num_lidar_pts, "{} {}", a.category, a.instance_token);
            nonzero += usize::from(n > 0);
        }
    }
    assert!(nonzero > 30, "{nonzero}");
}
