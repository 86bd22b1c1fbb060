//! `open_dataset` / `AnyDataset`: nuScenes and Waymo behind one type, label fractions by scene and by segment,
//! and `stored_keyframe` points that map onto the sample's keyframe points through `StoredKeyframe::kept`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
use calico_data::nuscenes::{NuScenes, NuScenesSplit};
use calico_data::waymo::proto;
use calico_data::waymo::write_frames;
use calico_data::{
    AnyDataset, DatasetKind, DatasetSpec, LoadOptions, SceneDataset, dataset_exists, open_dataset,
};

mod common;

fn dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("any_dataset")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A frame with one FRONT laser: a 2 x 8 range image with returns at `ranges` (row 0), uniform inclinations.
fn frame(context: &str, t_us: i64, ranges: &[f32]) -> proto::Frame {
    let calibration = proto::LaserCalibration {
        beam_inclination_min: Some(-0.2),
        beam_inclination_max: Some(0.2),
        ..Default::default()
    };
    common::one_laser_frame(context, t_us, calibration, (2, 8), ranges, "car")
}

fn waymo_spec(root: &Path, min_distance_m: f32) -> DatasetSpec {
    DatasetSpec {
        kind: DatasetKind::Waymo,
        root: root.to_path_buf(),
        version: String::new(),
        split: None,
        load: LoadOptions {
            sweeps: 1,
            min_distance_m,
            load_images: false,
        },
    }
}

#[test]
fn waymo_segments_label_fractions_and_stored_keyframes() {
    let root = dir("waymo");
    assert!(!dataset_exists(DatasetKind::Waymo, &root, ""));
    // Five segments of 2, 1, 3, 1, 2 frames (file names sort in segment order).
    let lengths = [2usize, 1, 3, 1, 2];
    for (s, &n) in lengths.iter().enumerate() {
        let ctx = format!("seg{s}");
        let frames: Vec<proto::Frame> = (0..n)
            .map(|f| frame(&ctx, 1_000_000 * (f as i64 + 1), &[0.5, 5.0, 12.0, 0.0, 30.0]))
            .collect();
        write_frames(root.join(format!("segment-{ctx}.tfrecord")), &frames).unwrap();
    }
    assert!(dataset_exists(DatasetKind::Waymo, &root, ""));
    let ds = open_dataset(&waymo_spec(&root, 1.0)).unwrap();
    assert_eq!(ds.kind(), DatasetKind::Waymo);
    assert_eq!(ds.len(), 9);
    let seqs: Vec<usize> = (0..ds.len()).map(|i| ds.sequence_of(i).unwrap()).collect();
    assert_eq!(seqs, vec![0, 0, 1, 2, 2, 2, 3, 4, 4]);
    // 0.5 keeps segments 0, 2, 4 (2 + 3 + 2 frames); 0.2 keeps segment 0 only; whole segments always.
    let half = ds.label_fraction(0.5).unwrap();
    assert_eq!(half.len(), 7);
    let names: Vec<String> = (0..half.len()).map(|i| half.get(i).unwrap().scene_name).collect();
    assert_eq!(names, ["seg0", "seg0", "seg2", "seg2", "seg2", "seg4", "seg4"]);
    let fifth = ds.label_fraction(0.2).unwrap();
    assert_eq!(fifth.len(), 2);
    assert_eq!(fifth.label_fraction(1.0).unwrap().len(), 2);
    assert!(ds.label_fraction(0.0).is_err() && ds.label_fraction(1.5).is_err());

    // Stored points: the 4 returns with range > 0; the sample drops the 0.5 m one (inside the 1 m square).
    let stored = ds.stored_keyframe(3).unwrap();
    assert_eq!(stored.key, "seg2_1000000");
    assert_eq!(stored.len(), 4);
    assert_eq!(stored.boxes.len(), 1);
    let sample = ds.get(3).unwrap();
    let kept: Vec<bool> = stored.kept(1.0).collect();
    assert_eq!(kept, vec![false, true, true, true]);
    assert_eq!(sample.keyframe_points, 3);
    let kept_xyz: Vec<[f32; 3]> = stored
        .floats
        .chunks_exact(5)
        .zip(&kept)
        .filter(|(_, k)| **k)
        .map(|(p, _)| [p[0], p[1], p[2]])
        .collect();
    let sample_xyz: Vec<[f32; 3]> = sample
        .lidar
        .points
        .iter()
        .map(|p| [p.x_m, p.y_m, p.z_m])
        .collect();
    assert_eq!(kept_xyz, sample_xyz);
    let (s2, st2) = ds.sample_and_stored(3, &waymo_spec(&root, 1.0).load).unwrap();
    assert_eq!(
        (s2.lidar, st2.key, st2.floats),
        (sample.lidar.clone(), stored.key.clone(), stored.floats.clone())
    );
    // Per-call options override the opened ones.
    let all = ds
        .sample(
            3,
            &LoadOptions {
                sweeps: 1,
                min_distance_m: 0.0,
                load_images: false,
            },
        )
        .unwrap();
    assert_eq!(all.keyframe_points, 4);

    // A split is a sub-folder; an absent one or a path-like one is an error.
    let nested = dir("waymo_nested");
    std::fs::create_dir_all(nested.join("training")).unwrap();
    write_frames(
        nested.join("training").join("a.tfrecord"),
        &[frame("a", 1, &[4.0])],
    )
    .unwrap();
    let mut spec = waymo_spec(&nested, 0.0);
    spec.split = Some("training".into());
    assert_eq!(open_dataset(&spec).unwrap().len(), 1);
    spec.split = Some("validation".into());
    assert!(open_dataset(&spec).is_err());
    spec.split = Some("../x".into());
    assert!(open_dataset(&spec).is_err());
}

#[test]
fn nuscenes_through_the_same_type() {
    let root = dir("nuscenes");
    let fixture = FixtureSpec::tiny();
    write_fixture(&root, &fixture).unwrap();
    let load = LoadOptions::keyframe_lidar_only();
    let spec = DatasetSpec {
        kind: DatasetKind::NuScenes,
        root: root.clone(),
        version: fixture.version.clone(),
        split: None,
        load: load.clone(),
    };
    assert!(dataset_exists(DatasetKind::NuScenes, &root, &fixture.version));
    let ds = open_dataset(&spec).unwrap();
    let nusc = Arc::new(NuScenes::open(&root, &fixture.version).unwrap());
    let direct = NuScenesSplit::all(nusc.clone(), load.clone()).unwrap();
    assert_eq!(ds.len(), direct.len());
    let order: Vec<usize> = nusc.ordered_samples().collect();
    assert_eq!(
        direct.sample_indices(),
        &order[..],
        "split order is the dataset order"
    );
    for i in 0..ds.len() {
        let (a, b) = (ds.get(i).unwrap(), direct.get(i).unwrap());
        assert_eq!(a.token, b.token);
        assert_eq!(a.lidar, b.lidar);
        let stored = ds.stored_keyframe(i).unwrap();
        assert_eq!(stored.boxes.len(), a.annotations.len());
        let (s2, st2) = ds.sample_and_stored(i, &load).unwrap();
        assert_eq!(
            (&s2.lidar, &st2.key, &st2.floats),
            (&a.lidar, &stored.key, &stored.floats)
        );
        assert_eq!(
            stored.kept(load.min_distance_m).filter(|&k| k).count(),
            a.keyframe_points
        );
    }
    let scenes = direct.scenes().len();
    let half = ds.label_fraction(0.5).unwrap();
    match &half {
        AnyDataset::NuScenes(s) => assert_eq!(s.scenes().len(), scenes.div_ceil(2)),
        AnyDataset::Waymo(_) => panic!("kind changed"),
    }
    let last = ds.len() - 1;
    assert_eq!(ds.sequence_of(last).unwrap(), scenes - 1);
}
