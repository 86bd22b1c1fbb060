//! Deterministic mini-fuzz (always on): thousands of seeded random and mutated inputs through the TFRecord reader,
//! the record index, the `Frame` decoder and the range image conversion; nothing may panic, and what the reader
//! accepts must be consistent with the bytes it was given. The coverage-guided counterparts are the cargo-fuzz
//! targets `tfrecord`, `frame` and `range_image` (`fuzz/entries/data.rs`), whose crash inputs replay in
//! `fuzz_regressions.rs`; the regressions found before those existed are kept at the end of this file.

use calico_data::waymo::proto::{self, LaserName};
use calico_data::waymo::{
    PointConverter, PointOptions, TfRecordIndex, TfRecordReader, TfRecordWriter, WaymoFrame,
    compress_matrix_float, transform_from_matrix,
};
use nalgebra::Matrix4;
use prost::Message;

/// SplitMix64: a tiny seeded generator (the test needs no statistical quality, only reproducibility).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }

    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// Applies 1..=4 random edits: bit flips, byte overwrites, truncation, insertion, deletion, duplication.
fn mutate(rng: &mut Rng, input: &[u8]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        let len = v.len();
        match rng.below(6) {
            0 if len > 0 => {
                let i = rng.below(len);
                v[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                v[i] = rng.next() as u8;
            }
            2 => v.truncate(rng.below(len + 1)),
            3 => {
                let i = rng.below(len + 1);
                let n = 1 + rng.below(16);
                let extra = rng.bytes(n);
                v.splice(i..i, extra);
            }
            4 if len > 0 => {
                let i = rng.below(len);
                let j = (i + 1 + rng.below(16)).min(len);
                v.drain(i..j);
            }
            _ if len > 0 => {
                let i = rng.below(len);
                let j = (i + 1 + rng.below(32)).min(len);
                let chunk = v[i..j].to_vec();
                v.splice(j..j, chunk);
            }
            _ => v.push(rng.next() as u8),
        }
    }
    v
}

fn encode_records(records: &[Vec<u8>]) -> Vec<u8> {
    let mut bytes = Vec::new();
    let mut w = TfRecordWriter::new(&mut bytes);
    for r in records {
        w.write_record(r).unwrap();
    }
    bytes
}

/// Reads everything; checks that accepted records fit in the input.
fn read_records(bytes: &[u8]) {
    let mut reader = TfRecordReader::new(bytes, "fuzz.tfrecord").with_max_record_bytes(1 << 20);
    let mut framed = 0usize;
    loop {
        match reader.next_record() {
            Ok(Some(r)) => framed += r.len() + 16,
            Ok(None) => break,
            Err(e) => {
                assert!(e.to_string().contains("fuzz.tfrecord"), "{e}");
                break;
            }
        }
    }
    assert!(framed <= bytes.len());
}

#[test]
fn tfrecord_reader_survives_random_and_mutated_input() {
    let mut rng = Rng(0x7f_2024);
    let valid = encode_records(&[b"alpha".to_vec(), vec![0u8; 300], Vec::new(), rng.bytes(2000)]);
    for _ in 0..3000 {
        read_records(&mutate(&mut rng, &valid));
    }
    for _ in 0..2000 {
        let n = rng.below(64);
        read_records(&rng.bytes(n));
    }
    // Headers with valid CRCs and random lengths: truncations or cap errors, never an allocation of that size.
    for _ in 0..2000 {
        let len = rng.next() >> rng.below(64);
        let mut bytes = len.to_le_bytes().to_vec();
        bytes.extend(calico_data::waymo::tfrecord::masked_crc32c(&len.to_le_bytes()).to_le_bytes());
        let tail = rng.below(40);
        bytes.extend(rng.bytes(tail));
        read_records(&bytes);
    }
}

#[test]
fn tfrecord_index_survives_mutated_files() {
    let mut rng = Rng(99);
    let valid = encode_records(&[b"one".to_vec(), rng.bytes(500), b"three".to_vec()]);
    let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("waymo_fuzz_index.tfrecord");
    let mut buf = Vec::new();
    for _ in 0..300 {
        std::fs::write(&path, mutate(&mut rng, &valid)).unwrap();
        if let Ok(index) = TfRecordIndex::build(&path) {
            let total: u64 = index.spans().iter().map(|s| s.len + 16).sum();
            assert_eq!(total, std::fs::metadata(&path).unwrap().len());
            for i in 0..index.len() {
                let _ = index.read_into(i, &mut buf);
            }
        }
    }
}

/// A small frame with two lasers (TOP with a pixel pose), a label and a camera calibration.
fn seed_frame() -> proto::Frame {
    let (h, w) = (3usize, 5usize);
    let mut ri = vec![0.0f32; h * w * 4];
    for (k, px) in ri.chunks_exact_mut(4).enumerate() {
        px.copy_from_slice(&[k as f32 * 0.7, 0.1, 0.2, if k % 4 == 0 { 1.0 } else { -1.0 }]);
    }
    let mut pose = vec![0.0f32; h * w * 6];
    for px in pose.chunks_exact_mut(6) {
        px.copy_from_slice(&[0.01, 0.0, 0.2, 5.0, 1.0, 0.0]);
    }
    let ri_proto = |pose: Option<Vec<u8>>| proto::RangeImage {
        range_image_compressed: Some(compress_matrix_float(&ri, &[h as i32, w as i32, 4])),
        range_image_pose_compressed: pose,
        ..Default::default()
    };
    let cal = |name: LaserName, inc: Vec<f64>| proto::LaserCalibration {
        name: Some(name as i32),
        beam_inclinations: inc,
        beam_inclination_min: Some(-0.3),
        beam_inclination_max: Some(0.1),
        extrinsic: Some(transform_from_matrix(&Matrix4::identity())),
    };
    proto::Frame {
        context: Some(proto::Context {
            name: Some("fuzz".into()),
            laser_calibrations: vec![
                cal(LaserName::Top, vec![-0.2, 0.0, 0.1]),
                cal(LaserName::Front, vec![]),
            ],
            camera_calibrations: vec![proto::CameraCalibration {
                name: Some(1),
                intrinsic: vec![1.0, 1.0, 0.5, 0.5],
                extrinsic: Some(transform_from_matrix(&Matrix4::identity())),
                width: Some(4),
                height: Some(4),
                rolling_shutter_direction: None,
            }],
        }),
        timestamp_micros: Some(7),
        pose: Some(transform_from_matrix(&Matrix4::identity())),
        images: vec![],
        lasers: vec![
            proto::Laser {
                name: Some(LaserName::Top as i32),
                ri_return1: Some(ri_proto(Some(compress_matrix_float(
                    &pose,
                    &[h as i32, w as i32, 6],
                )))),
                ri_return2: Some(ri_proto(None)),
            },
            proto::Laser {
                name: Some(LaserName::Front as i32),
                ri_return1: Some(ri_proto(None)),
                ri_return2: None,
            },
        ],
        laser_labels: vec![proto::Label {
            r#type: Some(1),
            num_lidar_points_in_box: Some(3),
            r#box: Some(proto::LabelBox {
                width: Some(1.0),
                length: Some(2.0),
                height: Some(1.5),
                ..Default::default()
            }),
            ..Default::default()
        }],
    }
}

/// Decodes and converts; errors are fine, panics are not.
fn decode_and_convert(bytes: &[u8], converter: &mut PointConverter) -> bool {
    let Ok(frame) = proto::Frame::decode(bytes) else {
        return false;
    };
    let _ = converter.count(&frame);
    WaymoFrame::from_proto(&frame, &PointOptions::official(), converter).is_ok()
}

#[test]
fn frame_decoder_survives_mutated_frames() {
    let mut rng = Rng(2026);
    let seed = seed_frame().encode_to_vec();
    let mut converter = PointConverter::new();
    assert!(decode_and_convert(&seed, &mut converter));
    let mut accepted = 0;
    for _ in 0..4000 {
        accepted += usize::from(decode_and_convert(&mutate(&mut rng, &seed), &mut converter));
    }
    assert!(
        accepted > 0,
        "no mutated frame decoded: the mutations are too destructive to test the converter"
    );
}

#[test]
fn matrix_payloads_survive_structure_aware_mutation() {
    let mut rng = Rng(5);
    let mut converter = PointConverter::new();
    let base = seed_frame();
    let inner = proto::MatrixFloat {
        data: vec![1.0; 60],
        shape: Some(proto::MatrixShape { dims: vec![3, 5, 4] }),
    }
    .encode_to_vec();
    for _ in 0..3000 {
        let mut f = base.clone();
        let which = rng.below(3);
        let laser = &mut f.lasers[rng.below(2)];
        let ri = laser.ri_return1.as_mut().unwrap();
        let payload = match which {
            // Mutate the compressed stream itself.
            0 => mutate(&mut rng, ri.range_image_compressed.as_deref().unwrap()),
            // Mutate the serialized MatrixFloat, then compress it validly.
            1 => zlib(&mutate(&mut rng, &inner)),
            // Random shapes with consistent or inconsistent data.
            _ => {
                let dims: Vec<i32> = (0..rng.below(4)).map(|_| rng.below(8) as i32 - 1).collect();
                let n = rng.below(80);
                compress_matrix_float(&vec![2.0; n], &dims)
            }
        };
        if rng.below(2) == 0 {
            ri.range_image_compressed = Some(payload);
        } else {
            ri.range_image_pose_compressed = Some(payload);
        }
        let _ = decode_and_convert(&f.encode_to_vec(), &mut converter);
    }
}

fn zlib(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

// Regressions found by fuzzing are kept below, one test each, with the input that triggered them.
