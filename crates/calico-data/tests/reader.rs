//! Round trip fixture writer -> files -> reader: multisweep, boxes, cameras, splits and map targets.

use std::sync::Arc;

use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
use calico_data::nuscenes::lidar::read_pcd_bin_floats;
use calico_data::nuscenes::{MapClass, NuScenes, NuScenesSplit, Split};
use calico_data::{ClassLabel, DetectionClass, LoadOptions, SceneDataset};
use calico_geometry::BevGrid;
use calico_geometry::frames::isometry_from_wxyz;
use nalgebra::{Point3, Vector3};

fn fixture() -> (tempfile::TempDir, Arc<NuScenes>, FixtureSpec) {
    let dir = tempfile::tempdir().unwrap();
    let spec = FixtureSpec::tiny();
    write_fixture(dir.path(), &spec).unwrap();
    let nusc = NuScenes::open(dir.path(), &spec.version).unwrap();
    (dir, Arc::new(nusc), spec)
}

#[test]
fn multisweep_matches_an_independent_isometry_computation() {
    let (_dir, nusc, spec) = fixture();
    let t = nusc.tables();
    for sample in nusc.ordered_samples() {
        let ms = nusc.multisweep(sample, 10, 1.0).unwrap();
        // Walk the chain independently with nalgebra isometries.
        let key = nusc.keyframe(sample, "LIDAR_TOP").unwrap();
        let global_from_ref = nusc.global_from_ego(key) * nusc.ego_from_sensor(key);
        let mut sd = key;
        let mut offset = 0;
        let mut sweeps = 0;
        loop {
            let rec = &t.sample_data[sd];
            let floats = read_pcd_bin_floats(&nusc.root().join(&rec.filename)).unwrap();
            let ref_from_sd = global_from_ref.inverse() * nusc.global_from_ego(sd) * nusc.ego_from_sensor(sd);
            let lag = (t.sample_data[key].timestamp - rec.timestamp) as f64 * 1e-6;
            for p in floats.chunks_exact(5) {
                if p[0].abs() < 1.0 && p[1].abs() < 1.0 {
                    continue;
                }
                let q = ref_from_sd * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let got = ms.cloud.points[offset];
                assert!((got.x_m as f64 - q.x).abs() < 1e-4 && (got.y_m as f64 - q.y).abs() < 1e-4);
                assert!((got.z_m as f64 - q.z).abs() < 1e-4);
                assert_eq!(got.intensity, p[3]);
                assert!((got.time_lag_s as f64 - lag).abs() < 1e-6);
                offset += 1;
            }
            if sweeps == 0 {
                assert_eq!(offset, ms.keyframe_points);
            }
            sweeps += 1;
            match t.sample_data.iter().position(|r| r.token == rec.prev) {
                Some(prev) if sweeps < 10 => sd = prev,
                _ => break,
            }
        }
        assert_eq!(offset, ms.cloud.len());
        assert_eq!(sweeps, ms.sweeps_read);
        assert!(
            ms.stats.close_dropped > 0,
            "the fixture writes self-returns within 1 m"
        );
        assert!(ms.cloud.points.iter().all(|p| p.time_lag_s >= 0.0));
    }
    // The first keyframe of a scene only has the lead sweeps before it.
    let first = nusc.scene_samples(0)[0];
    assert_eq!(
        nusc.multisweep(first, 10, 1.0).unwrap().sweeps_read,
        1 + spec.lead_sweeps
    );
    let third = nusc.scene_samples(0)[2];
    assert_eq!(nusc.multisweep(third, 10, 1.0).unwrap().sweeps_read, 10);
    assert_eq!(nusc.multisweep(third, 1, 1.0).unwrap().sweeps_read, 1);
}

#[test]
fn boxes_go_back_to_their_global_records() {
    let (_dir, nusc, _spec) = fixture();
    let t = nusc.tables();
    let mut seen_nan_velocity = false;
    let mut total = 0;
    for sample in nusc.ordered_samples() {
        let key = nusc.keyframe(sample, "LIDAR_TOP").unwrap();
        let global_from_lidar = nusc.global_from_ego(key) * nusc.ego_from_sensor(key);
        let anns = nusc.annotations(sample).unwrap();
        let expected: Vec<_> = t
            .sample_annotation
            .iter()
            .filter(|a| a.sample_token == t.sample[sample].token)
            .filter(|a| {
                let inst = t.instance.iter().find(|i| i.token == a.instance_token).unwrap();
                let cat = t
                    .category
                    .iter()
                    .find(|c| c.token == inst.category_token)
                    .unwrap();
                DetectionClass::from_category(&cat.name).is_some()
            })
            .collect();
        assert_eq!(anns.len(), expected.len());
        for (ann, rec) in anns.iter().zip(&expected) {
            let c = ann.box_in_lidar.center;
            let g = global_from_lidar * Point3::new(c.x as f64, c.y as f64, c.z as f64);
            for k in 0..3 {
                assert!(
                    (g[k] - rec.translation[k]).abs() < 1e-3,
                    "{g:?} vs {:?}",
                    rec.translation
                );
            }
            let yaw_global = calico_geometry::frames::yaw_from_rotation(
                &isometry_from_wxyz(rec.translation, rec.rotation).rotation,
            );
            let heading = global_from_lidar.rotation
                * Vector3::new(
                    (ann.box_in_lidar.yaw_rad as f64).cos(),
                    (ann.box_in_lidar.yaw_rad as f64).sin(),
                    0.0,
                );
            let d = calico_geometry::frames::wrap_angle(heading.y.atan2(heading.x) - yaw_global);
            assert!(d.abs() < 0.05, "yaw differs by {d} (pitch of ego and box only)");
            assert_eq!(ann.box_in_lidar.size_wlh_m, rec.size.map(|s| s as f32));
            assert!(matches!(ann.label, ClassLabel::Detection(_)));
            seen_nan_velocity |= ann.box_in_lidar.velocity_mps[0].is_nan();
            total += 1;
        }
    }
    assert!(total > 10);
    assert!(seen_nan_velocity, "single-annotation instances have NaN velocity");
}

#[test]
fn samples_cameras_splits_and_fractions() {
    let (_dir, nusc, spec) = fixture();
    let all = NuScenesSplit::all(nusc.clone(), LoadOptions::nuscenes()).unwrap();
    assert_eq!(all.len(), spec.scenes * spec.samples_per_scene);
    let s = all.get(1).unwrap();
    assert_eq!(s.cameras.len(), 6);
    assert_eq!(s.lidar.len(), s.lidar.as_flat().len() / 5);
    for cam in &s.cameras {
        assert_eq!(cam.image.dimensions(), (64, 36));
        assert!((cam.intrinsics[(2, 2)] - 1.0).abs() < 1e-12);
        // lidar_from_camera maps the camera origin close to ego_from_camera's origin seen from the lidar.
        let via_ego = s.ego_from_lidar.inverse() * cam.ego_from_camera * Point3::origin();
        let direct = cam.lidar_from_camera * Point3::origin();
        assert!(
            (via_ego - direct).norm() < 0.5,
            "ego moves < 0.5 m between camera and lidar"
        );
    }
    assert!(all.get(all.len()).is_err());
    let train = NuScenesSplit::new(
        nusc.clone(),
        &Split::parse("fixture_train"),
        LoadOptions::keyframe_lidar_only(),
    )
    .unwrap();
    let val = NuScenesSplit::new(
        nusc.clone(),
        &Split::parse("fixture_val"),
        LoadOptions::keyframe_lidar_only(),
    )
    .unwrap();
    assert_eq!(train.len() + val.len(), all.len());
    assert!(train.get(0).unwrap().cameras.is_empty());
    let half = all.label_fraction(0.5).unwrap();
    assert_eq!(half.scenes(), &[0]);
    assert_eq!(all.label_fraction(1.0).unwrap().scenes(), all.scenes());
    assert!(all.label_fraction(0.0).is_err());
    assert!(
        NuScenesSplit::new(nusc, &Split::MiniVal, LoadOptions::nuscenes()).is_err(),
        "version check"
    );
}

#[test]
fn map_targets_have_every_class() {
    let (_dir, nusc, _spec) = fixture();
    let grid = BevGrid::new([-50.0, 50.0], [-50.0, 50.0], 0.5).unwrap();
    let target = nusc.map_target(nusc.scene_samples(0)[1], &grid).unwrap();
    assert_eq!(target.masks.len(), 6 * 200 * 200);
    for class in MapClass::ALL {
        let n = target.class_mask(class).iter().filter(|&&v| v == 1).count();
        assert!(n > 0, "{} is empty", class.name());
    }
}
