//! The fuzz entry points of calico-data's readers: arbitrary bytes in, `Ok` or a named `Err` out, a panic only
//! for a bug (a reader panic, or an invariant asserted here). The cargo-fuzz targets (`fuzz/fuzz_targets/`) and
//! the replay test (`crates/calico-data/tests/fuzz_regressions.rs`) include this one file, so a crash input
//! replays through exactly the code the fuzzer ran.

use std::path::Path;

use calico_data::camera_image::{MAX_IMAGE_SIDE_PX, decode_image_bytes};
use calico_data::limits::{check_box, check_translation, plausible_point};
use calico_data::nuscenes::lidar::{SweepStats, pcd_bin_floats, transform_matrix, transform_sweep};
use calico_data::nuscenes::tables::{self as t, parse_table};
use calico_data::nuscenes::{MapExpansion, NuScenes};
use calico_data::waymo::matrix::{FloatMatrix, MatrixDecoder, decode_matrix_float};
use calico_data::waymo::proto::Frame;
use calico_data::waymo::{PointConverter, PointOptions, TfRecordReader, WaymoFrame};
use calico_data::{Error, LoadOptions, Tables};
use calico_geometry::BevGrid;
use calico_geometry::frames::try_isometry_from_wxyz;
use nalgebra::Isometry3;
use prost::Message;

/// The name errors must carry.
const ORIGIN: &str = "fuzz-input";

/// A reader error must name the input it came from.
fn named<T>(r: Result<T, Error>) -> Option<T> {
    match r {
        Ok(v) => Some(v),
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains(ORIGIN), "error does not name the input: {msg}");
            None
        }
    }
}

/// One nuScenes table file: the first byte picks the table, the rest is its JSON.
pub fn nuscenes_table(data: &[u8]) {
    let Some((&which, json)) = data.split_first() else {
        return;
    };
    let origin = Path::new(ORIGIN);
    match which % 13 {
        0 => drop(named(parse_table::<t::Attribute>(json, origin))),
        1 => drop(named(parse_table::<t::CalibratedSensor>(json, origin))),
        2 => drop(named(parse_table::<t::Category>(json, origin))),
        3 => drop(named(parse_table::<t::EgoPose>(json, origin))),
        4 => drop(named(parse_table::<t::Instance>(json, origin))),
        5 => drop(named(parse_table::<t::Log>(json, origin))),
        6 => drop(named(parse_table::<t::MapRecord>(json, origin))),
        7 => drop(named(parse_table::<t::NuSample>(json, origin))),
        8 => drop(named(parse_table::<t::SampleAnnotation>(json, origin))),
        9 => drop(named(parse_table::<t::SampleData>(json, origin))),
        10 => drop(named(parse_table::<t::Scene>(json, origin))),
        11 => drop(named(parse_table::<t::Sensor>(json, origin))),
        _ => drop(named(parse_table::<t::Visibility>(json, origin))),
    }
}

/// The whole `Tables` load: a JSON object of the 13 tables, opened over the dataset at `root` (every token link,
/// pose and filename checked), then up to 4 keyframes loaded from the blobs there (points, boxes, a map target,
/// the cameras of the first one), each checked finite.
pub fn nuscenes_tables(data: &[u8], root: &Path) {
    let Ok(tables) = serde_json::from_slice::<Tables>(data) else {
        return;
    };
    let version = calico_data::nuscenes::fixture::FixtureSpec::tiny().version;
    let Ok(nusc) = NuScenes::from_tables(root, &version, tables) else {
        return;
    };
    let options = LoadOptions {
        sweeps: 3,
        min_distance_m: 1.0,
        load_images: false,
    };
    let grid = BevGrid::new([-8.0, 8.0], [-8.0, 8.0], 0.5);
    let samples: Vec<usize> = nusc.ordered_samples().take(4).collect();
    for (k, &i) in samples.iter().enumerate() {
        if let Ok(s) = nusc.load(i, &options) {
            assert!(s.keyframe_points <= s.lidar.len());
            for p in &s.lidar.points {
                assert!(
                    p.x_m.is_finite() && p.y_m.is_finite() && p.z_m.is_finite(),
                    "{p:?}"
                );
                assert!(p.intensity.is_finite() && p.time_lag_s.is_finite(), "{p:?}");
            }
            for a in &s.annotations {
                assert!(check_box(&a.box_in_lidar).is_ok(), "{:?}", a.box_in_lidar);
            }
        }
        let _ = nusc.keyframe_summary(i);
        if let Ok(grid) = &grid {
            let _ = nusc.map_target(i, grid);
        }
        if k == 0 {
            let _ = nusc.cameras(i);
        }
    }
}

fn f64s<const N: usize>(bytes: &[u8]) -> [f64; N] {
    std::array::from_fn(|i| {
        bytes
            .get(8 * i..8 * i + 8)
            .and_then(|b| <[u8; 8]>::try_from(b).ok())
            .map_or(0.0, f64::from_le_bytes)
    })
}

/// A `.pcd.bin` sweep: the first 56 bytes are the sweep's pose (translation, quaternion `[w, x, y, z]` as f64),
/// the rest the file. Every point is kept, dropped as invalid, or dropped as close; with a pose the reader
/// accepts, every kept point is finite.
pub fn pcd(data: &[u8]) {
    let (pose, bin) = data.split_at(data.len().min(56));
    let Some(floats) = named(pcd_bin_floats(bin, Path::new(ORIGIN))) else {
        return;
    };
    let (translation, rotation) = (f64s::<3>(pose), f64s::<4>(pose.get(24..).unwrap_or(&[])));
    let admissible =
        try_isometry_from_wxyz(translation, rotation).is_ok() && check_translation(&translation).is_ok();
    let m = transform_matrix(translation, rotation, false);
    let mut stats = SweepStats::default();
    let points = transform_sweep(&floats, &m, 1.0, 0.05, &mut stats);
    assert_eq!(stats.raw_points, floats.len() / 5);
    assert_eq!(
        points.len() + stats.invalid_dropped + stats.close_dropped,
        stats.raw_points
    );
    let kept = floats.chunks_exact(5).filter(|p| plausible_point(p)).count();
    assert_eq!(kept, points.len() + stats.close_dropped);
    if admissible {
        assert!(
            points
                .iter()
                .all(|p| p.x_m.is_finite() && p.y_m.is_finite() && p.z_m.is_finite())
        );
    }
}

/// A map expansion file: parsed, its geometry resolved, and the 6 BEV masks rasterised around its first node.
pub fn map_expansion(data: &[u8]) {
    let origin = Path::new(ORIGIN);
    let Some(map) = named(MapExpansion::from_slice(data, origin)) else {
        return;
    };
    let Some(geometry) = named(map.geometry(origin)) else {
        return;
    };
    let centre = map.node.first().map_or([0.0, 0.0], |n| [n.x, n.y]);
    let centre = if check_translation(&centre).is_ok() {
        centre
    } else {
        [0.0, 0.0]
    };
    let pose = Isometry3::translation(centre[0], centre[1], 0.0)
        * Isometry3::rotation(nalgebra::Vector3::z() * f64::from(data.len() as u8) * 0.1);
    for grid in [
        BevGrid::new([-50.0, 50.0], [-50.0, 50.0], 0.5),
        BevGrid::new([-4.0, 4.0], [-6.0, 6.0], 0.25),
    ] {
        let Ok(grid) = grid else { continue };
        if let Ok(target) = geometry.rasterize(&pose, &grid) {
            assert!(target.masks.iter().all(|&v| v <= 1));
        }
    }
}

/// A camera image (JPEG or PNG by content; the first byte's low bit forces JPEG, as the Waymo reader does).
pub fn image(data: &[u8]) {
    let Some((&mode, bytes)) = data.split_first() else {
        return;
    };
    let format = (mode & 1 == 1).then_some(image::ImageFormat::Jpeg);
    if let Some(img) = named(decode_image_bytes(bytes, format, Path::new(ORIGIN))) {
        assert!(img.width() <= MAX_IMAGE_SIDE_PX && img.height() <= MAX_IMAGE_SIDE_PX);
    }
}

/// TFRecord framing: records or an error naming the source, never more framed bytes than the input holds.
pub fn tfrecord(data: &[u8]) {
    let mut reader = TfRecordReader::new(data, ORIGIN).with_max_record_bytes(1 << 20);
    let mut framed = 0usize;
    loop {
        match reader.next_record() {
            Ok(Some(record)) => framed += record.len() + 16,
            Ok(None) => break,
            Err(e) => {
                assert!(e.to_string().contains(ORIGIN), "{e}");
                break;
            }
        }
    }
    assert!(framed <= data.len());
}

/// A Waymo `Frame` proto: decoded, its points counted and converted, typed (calibrations, labels, images);
/// whatever is accepted is finite, and the camera images decode under the limits.
pub fn frame(data: &[u8]) {
    let Ok(frame) = Frame::decode(data) else {
        return;
    };
    let mut converter = PointConverter::new();
    let _ = converter.count(&frame);
    let Ok(typed) = WaymoFrame::from_proto(&frame, &PointOptions::official(), &mut converter) else {
        return;
    };
    for p in &typed.points {
        assert!(plausible_point(&[p.x_m, p.y_m, p.z_m, p.intensity]), "{p:?}");
    }
    for l in &typed.labels {
        assert!(check_box(&l.box_in_vehicle).is_ok(), "{:?}", l.box_in_vehicle);
    }
    for im in typed.images.iter().take(2) {
        let _ = decode_image_bytes(&im.jpeg, Some(image::ImageFormat::Jpeg), Path::new(ORIGIN));
    }
}

/// A range image payload: as zlib-compressed `MatrixFloat` and as a raw one; an accepted matrix holds exactly
/// the values its shape declares.
pub fn range_image(data: &[u8]) {
    let mut out = FloatMatrix::default();
    let mut decoder = MatrixDecoder::default();
    let consistent = |m: &FloatMatrix| {
        let n = m.dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        assert_eq!(n, Some(m.data.len()), "shape {:?}", m.dims);
    };
    if decoder.decode_compressed(data, &mut out).is_ok() {
        consistent(&out);
    }
    if decode_matrix_float(data, &mut out).is_ok() {
        consistent(&out);
    }
}
