//! A hostile dataset stays inside its root and its numbers stay finite: symbolic links that resolve outside the
//! root are refused with an error naming the row, while links inside it (and a linked root) are followed; NaN,
//! infinite and absurd LiDAR points are dropped and counted (`Sample::invalid_points_dropped`,
//! `StoredKeyframe::invalid_points`); non-finite or absurd boxes and poses are named errors.

use std::os::unix::fs::symlink;
use std::path::{Path, PathBuf};

use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
use calico_data::nuscenes::{NuScenes, NuScenesSplit, Tables};
use calico_data::waymo::proto;
use calico_data::waymo::{PointConverter, PointOptions, WaymoFrame, transform_from_matrix, write_frames};
use calico_data::{AnyDataset, DatasetKind, DatasetSpec, Error, LoadOptions, SceneDataset, open_dataset};
use nalgebra::Matrix4;

mod common;

struct World {
    dir: tempfile::TempDir,
    version: String,
}

impl World {
    fn new() -> World {
        let dir = tempfile::tempdir().unwrap();
        let spec = FixtureSpec::tiny();
        write_fixture(dir.path().join("root").as_path(), &spec).unwrap();
        World {
            dir,
            version: spec.version,
        }
    }

    fn root(&self) -> PathBuf {
        self.dir.path().join("root")
    }

    fn open(&self) -> NuScenes {
        NuScenes::open(self.root(), &self.version).unwrap()
    }

    fn edit(&self, f: impl FnOnce(&mut Tables)) {
        let dir = self.root().join(&self.version);
        let mut t = Tables::read_dir(&dir).unwrap();
        f(&mut t);
        t.write_dir(&dir).unwrap();
    }

    /// The first sample, its keyframe LIDAR_TOP record token and file.
    fn keyframe_lidar(&self, nusc: &NuScenes) -> (usize, String, PathBuf) {
        let sample = nusc.scene_samples(0)[0];
        let sd = &nusc.tables().sample_data[nusc.keyframe(sample, "LIDAR_TOP").unwrap()];
        (sample, sd.token.clone(), self.root().join(&sd.filename))
    }

    /// A file outside the root.
    fn outside(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let p = self.dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }
}

fn lidar_only() -> LoadOptions {
    LoadOptions::keyframe_lidar_only()
}

#[test]
fn a_blob_linked_outside_the_root_is_refused_naming_the_row() {
    let w = World::new();
    let nusc = w.open();
    let (sample, token, file) = w.keyframe_lidar(&nusc);
    let secret = w.outside("secret.pcd.bin", &std::fs::read(&file).unwrap());
    std::fs::remove_file(&file).unwrap();
    symlink(&secret, &file).unwrap();
    let err = nusc.load(sample, &lidar_only()).map(|_| ()).unwrap_err();
    eprintln!("refused: {err}");
    assert!(matches!(err, Error::LinkEscapesRoot { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains(&token) && msg.contains("sample_data") && msg.contains("secret.pcd.bin"),
        "{msg}"
    );
}

#[test]
fn a_sub_folder_linked_outside_the_root_is_refused() {
    let w = World::new();
    let nusc = w.open();
    let (sample, _, file) = w.keyframe_lidar(&nusc);
    // Move the LIDAR_TOP folder out of the root and link it back in.
    let folder = file.parent().unwrap().to_path_buf();
    let moved = w.dir.path().join("LIDAR_TOP_elsewhere");
    std::fs::rename(&folder, &moved).unwrap();
    symlink(&moved, &folder).unwrap();
    let err = nusc.load(sample, &lidar_only()).map(|_| ()).unwrap_err();
    eprintln!("refused: {err}");
    assert!(matches!(err, Error::LinkEscapesRoot { .. }), "{err}");
    assert!(err.to_string().contains("LIDAR_TOP_elsewhere"), "{err}");
}

#[test]
fn links_inside_the_root_and_a_linked_root_are_followed() {
    let w = World::new();
    let nusc = w.open();
    let (sample, _, file) = w.keyframe_lidar(&nusc);
    let before = nusc.load(sample, &lidar_only()).unwrap();
    let copy = w.root().join("samples/moved.pcd.bin");
    std::fs::rename(&file, &copy).unwrap();
    symlink(&copy, &file).unwrap();
    assert_eq!(nusc.load(sample, &lidar_only()).unwrap().lidar, before.lidar);
    let linked_root = w.dir.path().join("linked_root");
    symlink(w.root(), &linked_root).unwrap();
    let via_link = NuScenes::open(&linked_root, &w.version).unwrap();
    assert_eq!(via_link.load(sample, &lidar_only()).unwrap().lidar, before.lidar);
}

#[test]
fn a_map_expansion_linked_outside_the_root_is_refused() {
    let w = World::new();
    let nusc = w.open();
    let sample = nusc.scene_samples(0)[0];
    let map = nusc
        .map_expansion_path(nusc.location_of(sample).unwrap())
        .unwrap();
    let secret = w.outside("map.json", &std::fs::read(&map).unwrap());
    std::fs::remove_file(&map).unwrap();
    symlink(&secret, &map).unwrap();
    let grid = calico_geometry::BevGrid::new([-8.0, 8.0], [-8.0, 8.0], 0.5).unwrap();
    let err = nusc.map_target(sample, &grid).unwrap_err();
    eprintln!("refused: {err}");
    assert!(matches!(err, Error::LinkEscapesRoot { .. }), "{err}");
}

/// Rewrites the keyframe LiDAR file of the first sample with `edit` applied to its floats.
fn edit_points(w: &World, edit: impl FnOnce(&mut [f32])) -> (NuScenes, usize) {
    let nusc = w.open();
    let (sample, _, file) = w.keyframe_lidar(&nusc);
    let mut floats: Vec<f32> = std::fs::read(&file)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    edit(&mut floats);
    std::fs::write(
        &file,
        floats.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>(),
    )
    .unwrap();
    (nusc, sample)
}

#[test]
fn sixty_nan_and_infinite_points_are_dropped_and_counted_where_training_reads_them() {
    let w = World::new();
    let clean = {
        let nusc = w.open();
        let (sample, _, _) = w.keyframe_lidar(&nusc);
        nusc.load(sample, &lidar_only()).unwrap()
    };
    assert_eq!(clean.invalid_points_dropped, 0);
    // The keyframe: 60 points with a NaN or infinite value, plus 5 absurdly far ones.
    let (nusc, sample) = edit_points(&w, |f| {
        for k in 0..60 {
            f[5 * (3 * k + 1) + k % 4] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][k % 3];
        }
        for k in 0..5 {
            f[5 * (3 * k + 2)] = 3e7;
        }
    });
    let s = nusc.load(sample, &lidar_only()).unwrap();
    assert_eq!(s.invalid_points_dropped, 65);
    assert!(s.lidar.as_flat().iter().all(|v| v.is_finite()));
    assert!(s.lidar.len() < clean.lidar.len());
    let split = NuScenesSplit::all(std::sync::Arc::new(nusc), lidar_only()).unwrap();
    let ds = AnyDataset::NuScenes(split);
    let index = 0;
    assert_eq!(
        ds.sample(index, &lidar_only()).unwrap().token,
        s.token,
        "index 0 is the edited keyframe"
    );
    let stored = ds.stored_keyframe(index).unwrap();
    assert_eq!(stored.invalid_points(), 65);
    let kept = stored.kept(lidar_only().min_distance_m).filter(|&k| k).count();
    assert_eq!(kept, ds.sample(index, &lidar_only()).unwrap().keyframe_points);
}

#[test]
fn absurd_poses_and_boxes_are_named_errors() {
    let w = World::new();
    w.edit(|t| t.ego_pose[3].translation[0] = 1e9);
    let token = Tables::read_dir(&w.root().join(&w.version)).unwrap().ego_pose[3]
        .token
        .clone();
    let err = NuScenes::open(w.root(), &w.version).unwrap_err();
    eprintln!("refused: {err}");
    assert!(
        matches!(
            err,
            Error::BadRecord {
                table: "ego_pose",
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string().contains(&token) && err.to_string().contains("1e8"),
        "{err}"
    );

    let w = World::new();
    let nusc = w.open();
    let sample = nusc.scene_samples(0)[0];
    let token = nusc.tables().sample[sample].token.clone();
    w.edit(|t| {
        for a in t.sample_annotation.iter_mut().filter(|a| a.sample_token == token) {
            a.size[1] = 1e300;
        }
    });
    let nusc = w.open();
    let err = nusc.load(sample, &lidar_only()).map(|_| ()).unwrap_err();
    eprintln!("refused: {err}");
    assert!(
        matches!(
            err,
            Error::BadRecord {
                table: "sample_annotation",
                ..
            }
        ),
        "{err}"
    );
    let named = nusc
        .tables()
        .sample_annotation
        .iter()
        .any(|a| a.sample_token == token && err.to_string().contains(&a.token));
    assert!(named && err.to_string().contains("not finite"), "{err}");
}

/// A one-laser frame (FRONT, 1 x 4 range image) with a label.
fn waymo_frame(ranges: [f32; 4]) -> proto::Frame {
    let calibration = proto::LaserCalibration {
        beam_inclinations: vec![0.0],
        ..Default::default()
    };
    common::one_laser_frame("hostile", 1, calibration, (1, 4), &ranges, "car-7")
}

fn typed(frame: &proto::Frame) -> Result<WaymoFrame, String> {
    WaymoFrame::from_proto(frame, &PointOptions::official(), &mut PointConverter::new())
}

#[test]
fn waymo_nan_ranges_are_dropped_and_counted_and_nan_labels_and_calibrations_are_errors() {
    let f = typed(&waymo_frame([10.0, f32::NAN, f32::INFINITY, 12.0])).unwrap();
    assert_eq!((f.points.len(), f.invalid_points_dropped), (2, 2));
    let mut bad = waymo_frame([10.0; 4]);
    bad.laser_labels[0].r#box.as_mut().unwrap().heading = Some(f64::NAN);
    let err = typed(&bad).unwrap_err();
    eprintln!("refused: {err}");
    assert!(err.contains("car-7") && err.contains("not finite"), "{err}");
    let mut bad = waymo_frame([10.0; 4]);
    bad.context
        .as_mut()
        .unwrap()
        .camera_calibrations
        .push(proto::CameraCalibration {
            name: Some(1),
            intrinsic: vec![f64::INFINITY, 1.0, 0.5, 0.5],
            extrinsic: Some(transform_from_matrix(&Matrix4::identity())),
            width: Some(4),
            height: Some(4),
            rolling_shutter_direction: None,
        });
    assert!(typed(&bad).unwrap_err().contains("intrinsic"));
    let mut far = Matrix4::identity();
    far[(0, 3)] = 1e12;
    let mut bad = waymo_frame([10.0; 4]);
    bad.pose = Some(transform_from_matrix(&far));
    assert!(typed(&bad).unwrap_err().contains("frame pose"));
}

#[test]
fn a_tfrecord_linked_outside_the_root_is_refused_and_one_inside_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("waymo");
    std::fs::create_dir_all(root.join("training")).unwrap();
    let elsewhere = dir.path().join("elsewhere.tfrecord");
    write_frames(&elsewhere, &[waymo_frame([10.0; 4])]).unwrap();
    let inside = root.join("training/seg.tfrecord");
    std::fs::copy(&elsewhere, &inside).unwrap();
    symlink(&inside, root.join("alias.tfrecord")).unwrap();
    let spec = |root: &Path| DatasetSpec {
        kind: DatasetKind::Waymo,
        root: root.to_path_buf(),
        version: String::new(),
        split: None,
        load: lidar_only(),
    };
    assert_eq!(
        open_dataset(&spec(&root)).unwrap().len(),
        2,
        "a link inside the root is followed"
    );
    symlink(&elsewhere, root.join("training/escape.tfrecord")).unwrap();
    let err = open_dataset(&spec(&root)).unwrap_err();
    eprintln!("refused: {err}");
    assert!(matches!(err, Error::LinkEscapesRoot { .. }), "{err}");
    assert!(
        err.to_string().contains("escape.tfrecord") && err.to_string().contains("elsewhere"),
        "{err}"
    );
}
