//! Synthetic world -> Waymo TFRecords -> calico-data's Waymo reader: points (all five lasers, with the TOP
//! per-pixel pose and the extrinsics' azimuth correction), laser labels, poses, camera calibrations and images
//! read back equal what the simulator produced; the bytes are deterministic.

mod common;

use calico_data::LoadOptions;
use calico_data::waymo::{DifficultyLevel, LabelType, LaserName, PointOptions, WaymoDataset};
use calico_sim::SimConfig;
use calico_sim::waymo::{WaymoOptions, WaymoSummary, generate_waymo};

fn small() -> SimConfig {
    let mut cfg = common::small_config(11);
    cfg.keyframes_per_scene = 2;
    cfg.lidar.azimuth_steps = 360;
    cfg.cameras.image_scale = 0.06;
    cfg
}

fn generate(cfg: &SimConfig) -> (tempfile::TempDir, WaymoSummary) {
    let dir = tempfile::tempdir().unwrap();
    let summary = generate_waymo(cfg, dir.path(), &WaymoOptions { keep_points: true }, &|_| {}).unwrap();
    (dir, summary)
}

#[test]
fn reader_returns_what_the_simulator_wrote() {
    let cfg = small();
    let (dir, summary) = generate(&cfg);
    assert_eq!(summary.files.len(), cfg.scenes);
    assert_eq!(summary.frames, cfg.scenes * cfg.keyframes_per_scene);
    let ds = WaymoDataset::open(dir.path()).unwrap();
    assert_eq!(ds.len(), summary.frames);
    let mut max_err = 0.0f32;
    let mut labels_checked = 0;
    let mut short_range_points = 0;
    for (i, truth) in summary.frame_truth.iter().enumerate() {
        let frame = ds.frame(i).unwrap();
        assert_eq!(frame.context_name, truth.context_name);
        assert_eq!(frame.timestamp_micros, truth.timestamp_micros);
        let dpose = frame.global_from_vehicle.to_homogeneous() - truth.global_from_vehicle.to_homogeneous();
        assert!(dpose.abs().max() < 1e-12);
        // Points: same pixels in the same order, same positions (TOP goes through its per-pixel pose).
        assert_eq!(frame.points.len(), truth.points.len(), "frame {i}");
        for (p, t) in frame.points.iter().zip(&truth.points) {
            assert_eq!(
                (p.laser, p.row, p.col, p.return_index),
                (t.laser, t.row, t.col, 0)
            );
            assert_eq!(p.range_m, t.range_m);
            assert_eq!(p.intensity, t.intensity);
            let e = (p.x_m - t.xyz_m[0])
                .abs()
                .max((p.y_m - t.xyz_m[1]).abs())
                .max((p.z_m - t.xyz_m[2]).abs());
            max_err = max_err.max(e);
        }
        short_range_points += frame.points.iter().filter(|p| p.laser != LaserName::Top).count();
        for laser in [LaserName::Top, LaserName::Front, LaserName::Rear] {
            let n = frame.points.iter().filter(|p| p.laser == laser).count();
            assert!(n > 20, "{laser:?} has {n} points in frame {i}");
        }
        // Labels: boxes, types, counts and difficulty as written.
        assert_eq!(frame.labels.len(), truth.labels.len());
        for (l, t) in frame.labels.iter().zip(&truth.labels) {
            assert_eq!(l.id, t.id);
            assert_eq!(l.label_type, t.label_type);
            assert_eq!(l.box_in_vehicle, t.box_in_vehicle);
            assert_eq!(l.num_lidar_points_in_box, t.num_lidar_points_in_box);
            assert_eq!(l.detection_difficulty, t.difficulty);
            // The count holds on the points the reader returns, too.
            let n = frame
                .points
                .iter()
                .filter(|p| {
                    l.box_in_vehicle
                        .contains(&nalgebra::Point3::new(p.x_m, p.y_m, p.z_m))
                })
                .count();
            assert_eq!(n as i32, l.num_lidar_points_in_box, "label {}", l.id);
            let expected = if n <= 5 {
                DifficultyLevel::Level2
            } else {
                DifficultyLevel::Level1
            };
            assert_eq!(l.effective_detection_level(), expected);
            labels_checked += 1;
        }
        // Calibrations.
        assert_eq!(frame.laser_calibrations.len(), 5);
        for (c, spec) in frame.laser_calibrations.iter().zip(&summary.lasers) {
            assert_eq!(c.laser, spec.name);
            let d = c.vehicle_from_laser.to_homogeneous() - spec.vehicle_from_laser.to_homogeneous();
            assert!(d.abs().max() < 1e-12);
        }
        assert!(frame.laser_calibrations[0].beam_inclinations.len() == cfg.lidar.beams);
        assert!(frame.laser_calibrations[1].beam_inclinations.is_empty());
        assert_eq!(frame.camera_calibrations.len(), 5);
        assert_eq!(frame.images.len(), 5);
        for (c, cam) in frame.camera_calibrations.iter().zip(&summary.cameras) {
            assert_eq!(c.camera, cam.name);
            assert_eq!((c.width_px, c.height_px), (cam.model.width, cam.model.height));
            assert!((c.intrinsic_matrix() - cam.model.intrinsic).abs().max() < 1e-12);
            let d =
                c.vehicle_from_optical_camera().to_homogeneous() - cam.model.ego_from_camera.to_homogeneous();
            assert!(d.abs().max() < 1e-12, "{:?}: {d}", cam.name);
        }
    }
    assert!(max_err < 1e-3, "largest point difference {max_err} m");
    assert!(labels_checked > 10, "{labels_checked}");
    assert!(short_range_points > 100);
    let vehicles = summary.labels_per_type.get("TYPE_VEHICLE").copied().unwrap_or(0);
    let pedestrians = summary
        .labels_per_type
        .get("TYPE_PEDESTRIAN")
        .copied()
        .unwrap_or(0);
    assert!(vehicles > 0 && pedestrians > 0, "{:?}", summary.labels_per_type);
    assert!(
        !summary
            .frame_truth
            .iter()
            .flat_map(|f| &f.labels)
            .any(|l| l.label_type == LabelType::Sign)
    );

    // As calico samples: cameras decode at the calibrated size, the optical frame projects the box centres of
    // labels in front of the FRONT camera into the image, and the sample keeps every point (no close removal).
    let s = ds
        .sample(
            0,
            &LoadOptions {
                sweeps: 1,
                min_distance_m: 0.0,
                load_images: true,
            },
        )
        .unwrap();
    assert_eq!(s.keyframe_points, summary.frame_truth[0].points.len());
    assert_eq!(s.cameras.len(), 5);
    for (c, cam) in s.cameras.iter().zip(&summary.cameras) {
        assert_eq!(c.image.dimensions(), (cam.model.width, cam.model.height));
        let d = c.lidar_from_camera.to_homogeneous() - cam.model.ego_from_camera.to_homogeneous();
        assert!(d.abs().max() < 1e-9);
    }
    // Second returns exist and are empty: both-return conversion gives the same points.
    let mut both = Vec::new();
    calico_data::waymo::PointConverter::new()
        .convert(&ds.frame_proto(0).unwrap(), &PointOptions::official(), &mut both)
        .unwrap();
    assert_eq!(both.len(), summary.frame_truth[0].points.len());
    assert!(
        ds.frame_proto(0)
            .unwrap()
            .lasers
            .iter()
            .all(|l| l.ri_return2.is_some())
    );
    eprintln!("largest point difference after the round trip: {max_err:e} m");
}

#[test]
fn same_seed_same_bytes() {
    let mut cfg = small();
    cfg.scenes = 1;
    cfg.keyframes_per_scene = 1;
    cfg.cameras.enabled = false;
    let (a, sa) = generate(&cfg);
    let (b, _) = generate(&cfg);
    let name = sa.files[0].file_name().unwrap();
    let bytes_a = std::fs::read(a.path().join(name)).unwrap();
    let bytes_b = std::fs::read(b.path().join(name)).unwrap();
    assert_eq!(bytes_a, bytes_b);
    assert!(name.to_string_lossy().starts_with("segment-"));
    // A non-empty output folder is refused.
    assert!(generate_waymo(&cfg, a.path(), &WaymoOptions::default(), &|_| {}).is_err());
}
