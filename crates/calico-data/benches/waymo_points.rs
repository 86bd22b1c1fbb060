//! Waymo frames read and converted to points (all five lasers, both returns) per second.
//!
//! Seeded synthetic frames at realistic sizes (TOP 64x2650 with a per-pixel pose, the others 200x600, both
//! returns) are written with our TFRecord writer. `read_convert` streams a 4-frame file (TFRecord CRCs, prost
//! decode, zlib, conversion); `convert` converts one already-decoded frame. With `WAYMO_BENCH_FILE=path` the file
//! benchmark also runs on that file (e.g. genuine frames from `tests/python/waymo_write_frames.py --size real`).

use std::hint::black_box;
use std::path::{Path, PathBuf};

use calico_data::waymo::proto::{self, LaserName};
use calico_data::waymo::{
    PointConverter, PointOptions, TfRecordReader, compress_matrix_float, decode_frame, transform_from_matrix,
    write_frames,
};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::{Matrix4, Rotation3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SIZES: [(LaserName, usize, usize); 5] = [
    (LaserName::Top, 64, 2650),
    (LaserName::Front, 200, 600),
    (LaserName::SideLeft, 200, 600),
    (LaserName::SideRight, 200, 600),
    (LaserName::Rear, 200, 600),
];

fn pose(yaw: f64, t: [f64; 3]) -> Matrix4<f64> {
    (Translation3::new(t[0], t[1], t[2]) * Rotation3::from_axis_angle(&Vector3::z_axis(), yaw))
        .to_homogeneous()
}

fn range_image(rng: &mut ChaCha8Rng, h: usize, w: usize) -> Vec<u8> {
    let mut d = vec![0.0f32; h * w * 4];
    for px in d.chunks_exact_mut(4) {
        let u: f32 = rng.random();
        let range = if u < 0.08 {
            0.0
        } else if u < 0.15 {
            -1.0
        } else {
            rng.random_range(0.5..75.0)
        };
        px.copy_from_slice(&[
            range,
            rng.random_range(0.0..1.5),
            rng.random(),
            if u > 0.95 { 1.0 } else { -1.0 },
        ]);
    }
    compress_matrix_float(&d, &[h as i32, w as i32, 4])
}

fn frame(rng: &mut ChaCha8Rng, index: i64) -> proto::Frame {
    let mut calibrations = Vec::new();
    let mut lasers = Vec::new();
    for (k, &(name, h, w)) in SIZES.iter().enumerate() {
        let inc = if name == LaserName::Top {
            (0..h).map(|i| -0.31 + 0.35 * i as f64 / h as f64).collect()
        } else {
            vec![]
        };
        calibrations.push(proto::LaserCalibration {
            name: Some(name as i32),
            beam_inclinations: inc,
            beam_inclination_min: Some(-1.5),
            beam_inclination_max: Some(0.5),
            extrinsic: Some(transform_from_matrix(&pose(k as f64 * 1.3, [1.0, 0.5, 2.0]))),
        });
        let mut ri1 = proto::RangeImage {
            range_image_compressed: Some(range_image(rng, h, w)),
            ..Default::default()
        };
        if name == LaserName::Top {
            let mut p = vec![0.0f32; h * w * 6];
            for (i, px) in p.chunks_exact_mut(6).enumerate() {
                let dt = ((i % w) as f32 / w as f32 - 0.5) * 0.1;
                px.copy_from_slice(&[
                    0.01,
                    -0.02,
                    0.3 + 0.35 * dt,
                    1200.0 + 12.0 * dt,
                    -340.0 + 3.0 * dt,
                    12.0,
                ]);
            }
            ri1.range_image_pose_compressed = Some(compress_matrix_float(&p, &[h as i32, w as i32, 6]));
        }
        let ri2 = proto::RangeImage {
            range_image_compressed: Some(range_image(rng, h, w)),
            ..Default::default()
        };
        lasers.push(proto::Laser {
            name: Some(name as i32),
            ri_return1: Some(ri1),
            ri_return2: Some(ri2),
        });
    }
    proto::Frame {
        context: Some(proto::Context {
            name: Some("bench".into()),
            laser_calibrations: calibrations,
            camera_calibrations: vec![],
        }),
        timestamp_micros: Some(index * 100_000),
        pose: Some(transform_from_matrix(&pose(0.3, [1200.0, -340.0, 12.0]))),
        images: vec![],
        lasers,
        laser_labels: vec![],
    }
}

fn read_convert_file(
    path: &Path,
    converter: &mut PointConverter,
    points: &mut Vec<calico_data::waymo::WaymoPoint>,
) -> usize {
    let mut reader = TfRecordReader::open(path).expect("open");
    let mut n = 0;
    loop {
        let offset = reader.offset();
        let Some(bytes) = reader.next_record().expect("record") else {
            break;
        };
        let f = decode_frame(bytes, path, offset).expect("decode");
        converter
            .convert(&f, &PointOptions::official(), points)
            .expect("convert");
        n += points.len();
    }
    n
}

fn bench(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    let frames: Vec<proto::Frame> = (0..4).map(|i| frame(&mut rng, i)).collect();
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("waymo_bench");
    std::fs::create_dir_all(&dir).expect("bench dir");
    let path = dir.join("synthetic.tfrecord");
    write_frames(&path, &frames).expect("write");

    let mut converter = PointConverter::new();
    let mut points = Vec::new();
    let mut group = c.benchmark_group("waymo");
    group.sample_size(10);
    group.throughput(Throughput::Elements(1));
    group.bench_function("convert_both_returns_per_frame", |b| {
        b.iter(|| {
            converter
                .convert(black_box(&frames[0]), &PointOptions::official(), &mut points)
                .expect("convert");
            points.len()
        })
    });
    group.throughput(Throughput::Elements(frames.len() as u64));
    group.bench_function("read_convert_synthetic_file_4_frames", |b| {
        b.iter(|| read_convert_file(&path, &mut converter, &mut points))
    });
    if let Ok(file) = std::env::var("WAYMO_BENCH_FILE") {
        let file = PathBuf::from(file);
        let n = calico_data::waymo::TfRecordIndex::build(&file)
            .expect("index")
            .len();
        let total = read_convert_file(&file, &mut converter, &mut points);
        println!(
            "WAYMO_BENCH_FILE: {n} frames, {:.1} points per frame (both returns, all lasers)",
            total as f64 / n.max(1) as f64
        );
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(format!("read_convert_env_file_{n}_frames"), |b| {
            b.iter(|| read_convert_file(&file, &mut converter, &mut points))
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
