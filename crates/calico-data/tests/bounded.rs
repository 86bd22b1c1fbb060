//! Bounded resources from untrusted sizes: every length, count or dimension a file states is checked against
//! the bytes really there or a documented limit (`calico_data::limits`) before it sizes an allocation. Each test
//! feeds one absurd value and asserts a named error while a counting global allocator (this test binary only)
//! measures the peak memory the reader allocated on the way.

use std::io::Write;
use std::path::Path;

use calico_data::Error;
use calico_data::waymo::matrix::{FloatMatrix, MAX_INFLATED_BYTES, MatrixDecoder, decode_matrix_float};
use calico_data::waymo::proto;
use calico_data::waymo::tfrecord::masked_crc32c;
use calico_data::waymo::{RecordFault, TfRecordReader};
use prost::Message;

#[global_allocator]
static ALLOCATOR: calico_testkit::alloc::CountingAllocator = calico_testkit::alloc::CountingAllocator;

use calico_testkit::alloc::peak_bytes_during as peak_during;

const MIB: usize = 1 << 20;

fn header(len: u64) -> Vec<u8> {
    let mut bytes = len.to_le_bytes().to_vec();
    bytes.extend(masked_crc32c(&len.to_le_bytes()).to_le_bytes());
    bytes
}

#[test]
fn an_absurd_tfrecord_length_is_refused_and_a_large_one_grows_only_with_the_bytes() {
    for (len, tail) in [(1u64 << 50, 100usize), (200 << 20, 10)] {
        let mut bytes = header(len);
        bytes.extend(vec![7u8; tail]);
        let (err, peak) = peak_during(|| {
            TfRecordReader::new(&bytes[..], "absurd.tfrecord")
                .next_record()
                .map(|r| r.map(<[u8]>::len))
        });
        let err = err.unwrap_err();
        eprintln!("refused: {err}");
        match &err {
            Error::TfRecord { fault, .. } if len == 1 << 50 => {
                assert!(matches!(fault, RecordFault::TooLong { .. }), "{err}")
            }
            Error::TfRecord { fault, .. } => assert!(matches!(fault, RecordFault::Truncated { .. }), "{err}"),
            other => panic!("unexpected {other}"),
        }
        assert!(err.to_string().contains("absurd.tfrecord"), "{err}");
        assert!(peak < MIB, "a {len}-byte record length allocated {peak} bytes");
    }
}

#[test]
fn protobuf_lengths_and_repeated_fields_are_bounded_by_the_record() {
    // A length-delimited Frame field claiming 2 GiB, then 16 bytes.
    let mut claim = vec![(5 << 3) | 2];
    prost::encoding::encode_varint(2 << 30, &mut claim);
    claim.extend([0u8; 16]);
    let (result, peak) = peak_during(|| proto::Frame::decode(&claim[..]).map(|_| ()));
    assert!(result.is_err(), "a length past the record end must not decode");
    assert!(peak < MIB, "a claimed message length allocated {peak} bytes");
    // Repeated doubles and floats, packed, claiming a billion values.
    let mut packed = vec![(2 << 3) | 2];
    prost::encoding::encode_varint(8_000_000_000, &mut packed);
    packed.extend([0u8; 64]);
    let (result, peak) = peak_during(|| proto::LaserCalibration::decode(&packed[..]).map(|_| ()));
    assert!(result.is_err() && peak < MIB, "repeated doubles: {peak} bytes");
    packed[0] = (1 << 3) | 2;
    let (result, peak) = peak_during(|| proto::MatrixFloat::decode(&packed[..]).map(|_| ()));
    assert!(result.is_err() && peak < MIB, "repeated floats: {peak} bytes");
}

#[test]
fn a_range_image_shape_is_checked_against_its_values_before_anything_is_sized() {
    let m = proto::MatrixFloat {
        data: vec![1.0; 4],
        shape: Some(proto::MatrixShape {
            dims: vec![i32::MAX, i32::MAX, 4],
        }),
    };
    let bytes = m.encode_to_vec();
    let mut out = FloatMatrix::default();
    let (err, peak) = peak_during(|| decode_matrix_float(&bytes, &mut out));
    assert!(err.unwrap_err().contains("needs"), "the shape must be refused");
    assert!(peak < MIB, "an absurd shape allocated {peak} bytes");
}

#[test]
fn a_decompression_bomb_stops_at_the_inflate_cap() {
    // 4x the cap of zeros, about 130 KiB compressed.
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
    let zeros = vec![0u8; MIB];
    for _ in 0..4 * MAX_INFLATED_BYTES / MIB {
        z.write_all(&zeros).unwrap();
    }
    let bomb = z.finish().unwrap();
    drop(zeros);
    assert!(bomb.len() < MAX_INFLATED_BYTES / 64, "{} bytes", bomb.len());
    let mut out = FloatMatrix::default();
    let mut decoder = MatrixDecoder::default();
    let (err, peak) = peak_during(|| decoder.decode_compressed(&bomb, &mut out));
    assert!(err.unwrap_err().contains("cap"), "the bomb must stop at the cap");
    // The output buffer doubles up to the cap; a moving realloc briefly holds the old half beside it.
    let bound = MAX_INFLATED_BYTES + MAX_INFLATED_BYTES / 2 + MIB;
    assert!(
        peak <= bound,
        "inflating allocated {peak} bytes, cap {MAX_INFLATED_BYTES}"
    );
}

fn png_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(width.to_be_bytes());
    ihdr.extend(height.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    png.extend(13u32.to_be_bytes());
    png.extend(&ihdr);
    png.extend(crc32(&ihdr).to_be_bytes());
    png
}

/// CRC-32 (ISO-HDLC), for the PNG chunk.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn jpeg_claiming(width: u16, height: u16) -> Vec<u8> {
    let mut j = vec![0xff, 0xd8, 0xff, 0xc0, 0, 17, 8];
    j.extend(height.to_be_bytes());
    j.extend(width.to_be_bytes());
    j.extend([3, 1, 0x11, 0, 2, 0x11, 0, 3, 0x11, 0]);
    j.extend([0xff, 0xd9]);
    j
}

#[test]
fn image_dimensions_are_limited_before_the_pixels_are_allocated() {
    use calico_data::camera_image::decode_image_bytes;
    for (bytes, format) in [
        (png_claiming(100_000, 100_000), None),
        (png_claiming(9_000, 10), None),
        (jpeg_claiming(65_000, 65_000), Some(image::ImageFormat::Jpeg)),
    ] {
        let (err, peak) =
            peak_during(|| decode_image_bytes(&bytes, format, Path::new("huge.png")).map(|_| ()));
        let err = err.unwrap_err();
        eprintln!("refused: {err}");
        assert!(matches!(err, Error::ImageDecode { .. }), "{err}");
        assert!(err.to_string().contains("huge.png"), "{err}");
        assert!(peak < 4 * MIB, "a claimed image size allocated {peak} bytes");
    }
}

#[test]
fn oversized_files_are_refused_before_they_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let bin = dir.path().join("huge.pcd.bin");
    // Sparse files: the sizes are claimed, no disk is used.
    std::fs::File::create(&bin).unwrap().set_len(1 << 40).unwrap();
    let (err, peak) = peak_during(|| calico_data::nuscenes::lidar::read_pcd_bin_floats(&bin).map(|_| ()));
    let err = err.unwrap_err();
    eprintln!("refused: {err}");
    assert!(
        matches!(err, Error::TooLarge { .. }) && err.to_string().contains("huge.pcd.bin"),
        "{err}"
    );
    assert!(peak < MIB, "{peak}");
    let version = dir.path().join("v1.0-huge");
    std::fs::create_dir(&version).unwrap();
    std::fs::File::create(version.join("attribute.json"))
        .unwrap()
        .set_len(5 << 30)
        .unwrap();
    let (err, peak) = peak_during(|| calico_data::Tables::read_dir(&version).map(|_| ()));
    let err = err.unwrap_err();
    eprintln!("refused: {err}");
    assert!(
        matches!(err, Error::TooLarge { .. }) && err.to_string().contains("attribute.json"),
        "{err}"
    );
    assert!(peak < MIB, "{peak}");
}

#[test]
fn json_nesting_is_refused_or_skipped_without_overflowing_the_stack() {
    // The typed records refuse a second level at once (a table is an array of flat records); unknown fields of
    // the map expansion (its unused layers) and of a `Tables` object are skipped by serde_json without
    // recursion, so a 100 000-deep one ends in the next error (here: the fields that are missing).
    let deep = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
    use calico_data::nuscenes::tables::{Attribute, parse_table};
    let err = parse_table::<Attribute>(deep.as_bytes(), Path::new("deep.json")).unwrap_err();
    eprintln!("refused: {err}");
    assert!(err.to_string().contains("deep.json"), "{err}");
    let map = format!(r#"{{"version":"1.3","unused_layer":{deep}}}"#);
    let err = calico_data::nuscenes::MapExpansion::from_slice(map.as_bytes(), Path::new("deep_map.json"))
        .unwrap_err();
    eprintln!("refused: {err}");
    assert!(
        err.to_string().contains("deep_map.json") && err.to_string().contains("missing field"),
        "{err}"
    );
    let tables = format!(r#"{{"attribute":[],"unused":{deep}}}"#);
    let err = serde_json::from_str::<calico_data::Tables>(&tables).unwrap_err();
    eprintln!("refused: {err}");
    assert!(err.to_string().contains("missing field"), "{err}");
    // Where a document may nest freely (a `serde_json::Value`), the recursion limit refuses it.
    let err = serde_json::from_str::<serde_json::Value>(&deep).unwrap_err();
    eprintln!("refused: {err}");
    assert!(err.to_string().contains("recursion limit"), "{err}");
}
