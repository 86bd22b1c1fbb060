//! Frames written with our own prost structs and TFRecord writer, read back through `WaymoDataset`: point
//! geometry on hand-computed pixels, per-pixel pose, returns and no-label zones, labels, cameras, the dataset
//! (segments, label fractions, sweeps) and `waymo_info`, and errors that name the file and record.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use calico_data::waymo::proto::{self, LaserName};
use calico_data::waymo::{
    DifficultyLevel, PointConverter, PointOptions, ReturnSelection, WaymoConfig, WaymoDataset,
    compress_matrix_float, transform_from_matrix, waymo_info_json, write_frames,
};
use calico_data::{ClassLabel, Error, LoadOptions, SceneDataset, WaymoClass};
use nalgebra::{Matrix4, Rotation3, Translation3, Vector3};

fn dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("waymo_frames")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn pose(yaw: f64, t: [f64; 3]) -> Matrix4<f64> {
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
    (Translation3::new(t[0], t[1], t[2]) * r).to_homogeneous()
}

/// A `[H, W, 4]` range image with `range` at the listed pixels (intensity = 0.5, elongation = 0.25).
fn image(h: usize, w: usize, pixels: &[(usize, usize, f32, bool)]) -> Vec<f32> {
    let mut d = vec![0.0f32; h * w * 4];
    for px in d.chunks_exact_mut(4) {
        px[3] = -1.0;
    }
    for &(r, c, range, nlz) in pixels {
        let px = &mut d[(r * w + c) * 4..][..4];
        px.copy_from_slice(&[range, 0.5, 0.25, if nlz { 1.0 } else { -1.0 }]);
    }
    d
}

fn range_image(h: usize, w: usize, pixels: &[(usize, usize, f32, bool)]) -> proto::RangeImage {
    proto::RangeImage {
        range_image_compressed: Some(compress_matrix_float(
            &image(h, w, pixels),
            &[h as i32, w as i32, 4],
        )),
        ..Default::default()
    }
}

fn calibration(name: LaserName, inclinations: Vec<f64>, extrinsic: Matrix4<f64>) -> proto::LaserCalibration {
    proto::LaserCalibration {
        name: Some(name as i32),
        beam_inclinations: inclinations,
        beam_inclination_min: Some(-0.4),
        beam_inclination_max: Some(0.2),
        extrinsic: Some(transform_from_matrix(&extrinsic)),
    }
}

fn label(t: i32, level: i32, points: i32) -> proto::Label {
    proto::Label {
        r#box: Some(proto::LabelBox {
            center_x: Some(10.0),
            center_y: Some(-2.0),
            center_z: Some(0.9),
            width: Some(1.9),
            length: Some(4.6),
            height: Some(1.6),
            heading: Some(0.3),
        }),
        metadata: Some(proto::LabelMetadata {
            speed_x: Some(3.0),
            speed_y: Some(-1.0),
            ..Default::default()
        }),
        r#type: Some(t),
        id: Some(format!("id-{t}-{points}")),
        detection_difficulty_level: Some(level),
        num_lidar_points_in_box: Some(points),
        ..Default::default()
    }
}

/// FRONT: 2x4, explicit inclinations, identity extrinsic; SIDE_LEFT: 3x6 uniform, rotated and shifted.
fn frame(context: &str, t_us: i64, frame_pose: Matrix4<f64>) -> proto::Frame {
    let side = pose(PI / 2.0, [3.0, 1.0, 1.0]);
    let front_pixels = [(1, 1, 10.0, false), (0, 2, 20.0, true), (1, 3, 5.0, false)];
    proto::Frame {
        context: Some(proto::Context {
            name: Some(context.to_string()),
            laser_calibrations: vec![
                calibration(LaserName::SideLeft, vec![], side),
                calibration(LaserName::Front, vec![-0.1, 0.2], Matrix4::identity()),
            ],
            camera_calibrations: vec![],
        }),
        timestamp_micros: Some(t_us),
        pose: Some(transform_from_matrix(&frame_pose)),
        images: vec![],
        lasers: vec![
            proto::Laser {
                name: Some(LaserName::Front as i32),
                ri_return1: Some(range_image(2, 4, &front_pixels)),
                ri_return2: Some(range_image(2, 4, &[(0, 0, 7.0, false)])),
            },
            proto::Laser {
                name: Some(LaserName::SideLeft as i32),
                ri_return1: Some(range_image(3, 6, &[(2, 5, 8.0, false), (0, 0, -1.0, false)])),
                ri_return2: None,
            },
        ],
        laser_labels: vec![label(1, 0, 3), label(2, 1, 50), label(0, 0, 9), label(4, 0, 6)],
    }
}

fn close(a: [f32; 3], b: [f64; 3]) -> bool {
    a.iter().zip(b).all(|(&x, y)| (f64::from(x) - y).abs() < 1e-4)
}

#[test]
fn pixels_land_where_the_official_formula_puts_them() {
    let f = frame("seg", 1, pose(0.4, [100.0, 50.0, 3.0]));
    let mut points = Vec::new();
    PointConverter::new()
        .convert(&f, &PointOptions::official(), &mut points)
        .unwrap();
    // Order: return 1 of FRONT (2), SIDE_LEFT (3), then return 2 of FRONT. Row-major within a laser.
    let order: Vec<_> = points
        .iter()
        .map(|p| (p.laser, p.return_index, p.row, p.col))
        .collect();
    use LaserName::{Front, SideLeft};
    assert_eq!(
        order,
        vec![
            (Front, 0, 0, 2),
            (Front, 0, 1, 1),
            (Front, 0, 1, 3),
            (SideLeft, 0, 2, 5),
            (Front, 1, 0, 0)
        ]
    );
    // FRONT, W = 4: column azimuths 3pi/4, pi/4, -pi/4, -3pi/4; rows (reversed) 0.2, -0.1.
    let sph = |r: f64, az: f64, inc: f64| [r * az.cos() * inc.cos(), r * az.sin() * inc.cos(), r * inc.sin()];
    let xyz = |i: usize| [points[i].x_m, points[i].y_m, points[i].z_m];
    assert!(close(xyz(0), sph(20.0, -PI / 4.0, 0.2)));
    assert!(close(xyz(1), sph(10.0, PI / 4.0, -0.1)));
    assert!(close(xyz(2), sph(5.0, -3.0 * PI / 4.0, -0.1)));
    assert!(close(xyz(4), sph(7.0, 3.0 * PI / 4.0, 0.2)));
    // SIDE_LEFT: uniform inclinations over [-0.4, 0.2] in 3 rows, reversed: row 2 is the lowest (-0.3).
    // The azimuth correction cancels the extrinsic yaw: column 5 of 6 has vehicle azimuth -5pi/6.
    let sensor = sph(8.0, -5.0 * PI / 6.0 - PI / 2.0, -0.3);
    let v = pose(PI / 2.0, [3.0, 1.0, 1.0]) * nalgebra::Vector4::new(sensor[0], sensor[1], sensor[2], 1.0);
    assert!(close(xyz(3), [v.x, v.y, v.z]), "{:?} vs {v:?}", xyz(3));
    let rel = [f64::from(points[3].x_m) - 3.0, f64::from(points[3].y_m) - 1.0];
    assert!((rel[1].atan2(rel[0]) + 5.0 * PI / 6.0).abs() < 1e-5);
    // Polar features and flags come through.
    assert_eq!(
        (points[0].range_m, points[0].intensity, points[0].elongation),
        (20.0, 0.5, 0.25)
    );
    assert!(points[0].in_no_label_zone && !points[1].in_no_label_zone);
}

#[test]
fn return_selection_and_no_label_zone_dropping() {
    let f = frame("seg", 1, Matrix4::identity());
    let mut conv = PointConverter::new();
    let mut pts = Vec::new();
    conv.convert(&f, &PointOptions::first_return(), &mut pts).unwrap();
    assert_eq!(pts.len(), 4);
    assert!(pts.iter().all(|p| p.return_index == 0));
    let opts = PointOptions {
        returns: ReturnSelection::Both,
        drop_no_label_zone: true,
    };
    conv.convert(&f, &opts, &mut pts).unwrap();
    assert_eq!(pts.len(), 4);
    assert!(pts.iter().all(|p| !p.in_no_label_zone));
    let counts = conv.count(&f).unwrap();
    assert_eq!((counts.first_return, counts.both_returns), (4, 5));
}

#[test]
fn top_per_pixel_pose_compensates_the_rolling_shutter() {
    let frame_pose = pose(0.3, [1000.0, -200.0, 10.0]);
    let mut f = frame("seg", 1, frame_pose);
    let (h, w) = (2usize, 4usize);
    let top = calibration(LaserName::Top, vec![-0.2, 0.05], pose(0.1, [1.0, 0.0, 2.0]));
    f.context.as_mut().unwrap().laser_calibrations.push(top);
    let pixels = [(0, 0, 12.0, false), (1, 2, 30.0, false)];
    let with_pose = |shift: [f32; 3]| {
        let mut p = vec![0.0f32; h * w * 6];
        for px in p.chunks_exact_mut(6) {
            px.copy_from_slice(&[
                0.0,
                0.0,
                0.3,
                1000.0 + shift[0],
                -200.0 + shift[1],
                10.0 + shift[2],
            ]);
        }
        proto::RangeImage {
            range_image_pose_compressed: Some(compress_matrix_float(&p, &[h as i32, w as i32, 6])),
            ..range_image(h, w, &pixels)
        }
    };
    let run = |ri: proto::RangeImage| {
        let mut g = f.clone();
        g.lasers.push(proto::Laser {
            name: Some(LaserName::Top as i32),
            ri_return1: Some(ri),
            ri_return2: None,
        });
        let mut pts = Vec::new();
        PointConverter::new()
            .convert(&g, &PointOptions::official(), &mut pts)
            .unwrap();
        pts.retain(|p| p.laser == LaserName::Top);
        pts.iter()
            .map(|p| Vector3::new(p.x_m, p.y_m, p.z_m).cast::<f64>())
            .collect::<Vec<_>>()
    };
    let plain = run(range_image(h, w, &pixels));
    let identity = run(with_pose([0.0; 3]));
    let shifted = run(with_pose([2.0, -1.0, 0.5]));
    assert_eq!(plain.len(), 2);
    for k in 0..2 {
        // A pixel pose equal to the frame pose changes nothing (up to f32 rounding of the pose).
        assert!(
            (plain[k] - identity[k]).norm() < 1e-3,
            "{k}: {:?} vs {:?}",
            plain[k],
            identity[k]
        );
        // A global shift d of the pixel pose moves the point by R_frame^T d in the vehicle frame.
        let d = frame_pose.fixed_view::<3, 3>(0, 0).transpose() * Vector3::new(2.0, -1.0, 0.5);
        assert!((shifted[k] - identity[k] - d).norm() < 1e-3);
    }
}

#[test]
fn dataset_reads_segments_labels_and_sweeps() {
    let root = dir("dataset");
    std::fs::create_dir_all(root.join("b")).unwrap();
    let p0 = pose(0.0, [0.0, 0.0, 0.0]);
    let p1 = pose(0.0, [1.0, 0.0, 0.0]);
    write_frames(root.join("b/segment-2.tfrecord"), &[frame("s2", 10, p0)]).unwrap();
    write_frames(
        root.join("segment-1.tfrecord"),
        &[frame("s1", 1_000_000, p0), frame("s1", 1_100_000, p1)],
    )
    .unwrap();
    std::fs::write(root.join("notes.txt"), "not a record").unwrap();
    let ds = WaymoDataset::open(&root).unwrap();
    assert_eq!(SceneDataset::len(&ds), 3);
    let names: Vec<_> = ds
        .segment_files()
        .map(|p| p.strip_prefix(&root).unwrap().to_path_buf())
        .collect();
    assert_eq!(
        names,
        vec![
            PathBuf::from("b/segment-2.tfrecord"),
            PathBuf::from("segment-1.tfrecord")
        ]
    );
    let s = ds.get(2).unwrap();
    assert_eq!(s.token, "s1_1100000");
    assert_eq!(s.scene_name, "s1");
    assert_eq!(s.keyframe_points, s.lidar.len());
    assert_eq!(s.ego_from_lidar, nalgebra::Isometry3::identity());
    // Labels: TYPE_UNKNOWN dropped from the annotations; w/l order; velocity from speed_x/y.
    assert_eq!(s.annotations.len(), 3);
    let a = &s.annotations[0];
    assert_eq!(a.label, ClassLabel::Waymo(WaymoClass::Vehicle));
    assert_eq!(a.category, "TYPE_VEHICLE");
    assert_eq!(a.box_in_lidar.size_wlh_m, [1.9, 4.6, 1.6]);
    assert_eq!(a.box_in_lidar.velocity_mps, [3.0, -1.0]);
    let f = ds.frame(2).unwrap();
    let levels: Vec<_> = f.labels.iter().map(|l| l.effective_detection_level()).collect();
    use DifficultyLevel::{Level1, Level2};
    assert_eq!(levels, vec![Level2, Level1, Level1, Level1]);
    assert_eq!(f.label_counts(), [1, 1, 0, 1]);
    // Two sweeps: the previous frame of the same segment, moved by the ego motion (+1 m in x), 0.1 s old.
    let two = ds
        .sample(
            2,
            &LoadOptions {
                sweeps: 2,
                min_distance_m: 0.0,
                load_images: false,
            },
        )
        .unwrap();
    assert_eq!(two.lidar.len(), 2 * s.lidar.len());
    let (key, old) = two.lidar.points.split_at(s.lidar.len());
    assert!(old.iter().all(|p| (p.time_lag_s - 0.1).abs() < 1e-6));
    assert!(
        key.iter()
            .zip(old)
            .all(|(k, o)| (k.x_m - 1.0 - o.x_m).abs() < 1e-4 && (k.y_m - o.y_m).abs() < 1e-4)
    );
    // The first frame of a segment has no previous sweep in another segment.
    assert_eq!(
        ds.sample(
            1,
            &LoadOptions {
                sweeps: 3,
                ..two_opts()
            }
        )
        .unwrap()
        .lidar
        .len(),
        s.lidar.len()
    );
    // Close-point removal is square in the vehicle frame.
    let near = ds
        .sample(
            2,
            &LoadOptions {
                sweeps: 1,
                min_distance_m: 9.0,
                load_images: false,
            },
        )
        .unwrap();
    assert!(
        near.lidar
            .points
            .iter()
            .all(|p| p.x_m.abs() >= 9.0 || p.y_m.abs() >= 9.0)
    );
    assert!(near.lidar.len() < s.lidar.len());
    assert!(matches!(
        ds.get(3),
        Err(Error::IndexOutOfRange { index: 3, len: 3 })
    ));
    // Label fraction 0.5: every 2nd segment, starting with the first.
    let half = WaymoDataset::open_with(&root, WaymoConfig::label_fraction(0.5).unwrap()).unwrap();
    assert_eq!(half.len(), 1);
    assert!(WaymoConfig::label_fraction(0.0).is_err());
}

fn two_opts() -> LoadOptions {
    LoadOptions {
        sweeps: 2,
        min_distance_m: 0.0,
        load_images: false,
    }
}

#[test]
fn cameras_are_decoded_with_optical_axes() {
    let root = dir("cameras");
    let mut f = frame("cam", 5, pose(0.2, [10.0, 0.0, 0.0]));
    let mut jpeg = Vec::new();
    let img = image::RgbImage::from_fn(32, 16, |x, _| image::Rgb([(x * 8) as u8, 100, 50]));
    img.write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
        .unwrap();
    let extrinsic = pose(0.5, [1.5, 0.0, 2.0]);
    f.context
        .as_mut()
        .unwrap()
        .camera_calibrations
        .push(proto::CameraCalibration {
            name: Some(proto::CameraName::FrontLeft as i32),
            intrinsic: vec![100.0, 101.0, 16.0, 8.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            extrinsic: Some(transform_from_matrix(&extrinsic)),
            width: Some(32),
            height: Some(16),
            rolling_shutter_direction: Some(2),
        });
    f.images.push(proto::CameraImage {
        name: Some(proto::CameraName::FrontLeft as i32),
        image: Some(jpeg),
        pose: Some(transform_from_matrix(&pose(0.2, [10.5, 0.0, 0.0]))),
        ..Default::default()
    });
    write_frames(root.join("c.tfrecord"), &[f]).unwrap();
    let s = WaymoDataset::open(&root).unwrap().get(0).unwrap();
    assert_eq!(s.cameras.len(), 1);
    let cam = &s.cameras[0];
    assert_eq!(cam.camera, calico_data::CameraId::WaymoFrontLeft);
    assert_eq!(cam.image.dimensions(), (32, 16));
    // A point 10 m along the Waymo camera's x axis projects to the principal point, and one 1 m to its left
    // (Waymo +y) lands left of it (smaller u): the optical frame has z forward and x right.
    let project = |p_cam_waymo: Vector3<f64>| {
        let p_vehicle = extrinsic.transform_point(&p_cam_waymo.into());
        let p_opt = cam.ego_from_camera.inverse_transform_point(&p_vehicle);
        let uvw = cam.intrinsics * p_opt.coords;
        (uvw.x / uvw.z, uvw.y / uvw.z, p_opt.z)
    };
    let (u, v, z) = project(Vector3::new(10.0, 0.0, 0.0));
    assert!((u - 16.0).abs() < 1e-9 && (v - 8.0).abs() < 1e-9 && (z - 10.0).abs() < 1e-9);
    assert!(project(Vector3::new(10.0, 1.0, 0.0)).0 < 16.0);
    assert!(project(Vector3::new(10.0, 0.0, 1.0)).1 < 8.0); // up is smaller v
    // lidar_from_camera includes the 0.5 m of ego motion (in global x, rotated into the frame's vehicle axes).
    let delta = cam.lidar_from_camera.translation.vector - cam.ego_from_camera.translation.vector;
    assert!(
        (delta - Rotation3::from_axis_angle(&Vector3::z_axis(), -0.2) * Vector3::new(0.5, 0.0, 0.0)).norm()
            < 1e-9
    );
}

#[test]
fn info_json_has_the_documented_shape() {
    let root = dir("info");
    write_frames(root.join("a.tfrecord"), &[frame("ctx", 42, Matrix4::identity())]).unwrap();
    let v = waymo_info_json(&root).unwrap();
    let expected = serde_json::json!({"frames": [{
        "context": "ctx", "timestamp_micros": 42, "points_first_return": 4, "points_both_returns": 5,
        "labels": {"vehicle": 1, "pedestrian": 1, "sign": 0, "cyclist": 1}
    }]});
    assert_eq!(v, expected);
    assert!(matches!(
        waymo_info_json(dir("empty")),
        Err(Error::BadFile { .. })
    ));
}

#[test]
fn bad_frames_name_the_file_and_record() {
    let root = dir("bad");
    let good = frame("ok", 1, Matrix4::identity());
    let mut bad = good.clone();
    bad.context.as_mut().unwrap().laser_calibrations[1].beam_inclinations = vec![0.1, 0.2, 0.3];
    write_frames(root.join("x.tfrecord"), &[good.clone(), bad]).unwrap();
    let ds = WaymoDataset::open(&root).unwrap();
    ds.frame(0).unwrap();
    let msg = ds.frame(1).unwrap_err().to_string();
    let offset = ds.record_location(1).unwrap().1;
    assert!(
        msg.contains("x.tfrecord")
            && msg.contains(&format!("byte {offset}"))
            && msg.contains("3 beam inclinations"),
        "{msg}"
    );
    // A record that is not a Frame proto.
    calico_data::waymo::write_tfrecord_file(root.join("x.tfrecord"), [&[0xffu8, 0xff, 0xff][..]]).unwrap();
    let msg = WaymoDataset::open(&root)
        .unwrap()
        .frame(0)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("does not decode") && msg.contains("byte 0"), "{msg}");
    // A non-rigid frame pose.
    let mut skew = good;
    skew.pose = Some(proto::Transform {
        transform: vec![2.0; 16],
    });
    write_frames(root.join("x.tfrecord"), &[skew]).unwrap();
    assert!(WaymoDataset::open(&root).unwrap().frame(0).is_err());
}
