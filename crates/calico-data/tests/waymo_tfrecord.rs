//! TFRecord framing: round trip, CRC mismatches, truncation and absurd lengths, each reported with the file and
//! the byte offset of the bad record; the offset index agrees with the streaming reader.

use std::path::{Path, PathBuf};

use calico_data::Error;
use calico_data::waymo::{RecordFault, TfRecordIndex, TfRecordReader, TfRecordWriter, write_tfrecord_file};
use proptest::prelude::*;

fn tmp(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("waymo_tfrecord");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn encode(records: &[Vec<u8>]) -> Vec<u8> {
    let mut bytes = Vec::new();
    let mut w = TfRecordWriter::new(&mut bytes);
    for r in records {
        w.write_record(r).unwrap();
    }
    bytes
}

fn read_all(bytes: &[u8]) -> Result<Vec<Vec<u8>>, Error> {
    let mut reader = TfRecordReader::new(bytes, "mem.tfrecord");
    let mut out = Vec::new();
    while let Some(r) = reader.next_record()? {
        out.push(r.to_vec());
    }
    Ok(out)
}

fn fault_of(e: Error) -> (u64, RecordFault) {
    match e {
        Error::TfRecord { offset, fault, .. } => (offset, fault),
        other => panic!("expected a tfrecord error, got {other}"),
    }
}

fn records() -> Vec<Vec<u8>> {
    vec![
        b"first".to_vec(),
        Vec::new(),
        (0..=255u8).cycle().take(70_000).collect(),
        b"last".to_vec(),
    ]
}

#[test]
fn round_trip_through_a_file_and_the_index() {
    let path = tmp("round_trip.tfrecord");
    let recs = records();
    write_tfrecord_file(&path, recs.iter().map(Vec::as_slice)).unwrap();
    let mut reader = TfRecordReader::open(&path).unwrap();
    let mut offsets = Vec::new();
    let mut got = Vec::new();
    loop {
        offsets.push(reader.offset());
        let Some(r) = reader.next_record().unwrap() else {
            break;
        };
        got.push(r.to_vec());
    }
    assert_eq!(got, recs);
    let index = TfRecordIndex::build(&path).unwrap();
    assert_eq!(index.len(), recs.len());
    let spans: Vec<u64> = index.spans().iter().map(|s| s.offset).collect();
    assert_eq!(spans, offsets[..recs.len()]);
    let mut buf = Vec::new();
    for i in (0..recs.len()).rev() {
        index.read_into(i, &mut buf).unwrap();
        assert_eq!(buf, recs[i]);
    }
    assert!(matches!(
        index.read_into(9, &mut buf),
        Err(Error::IndexOutOfRange { index: 9, len: 4 })
    ));
    // No temporary file is left next to the output.
    let leftovers = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().contains(".tmp"))
        .count();
    assert_eq!(leftovers, 0);
}

#[test]
fn data_crc_mismatch_names_the_record_offset() {
    let recs = records();
    let mut bytes = encode(&recs);
    let second_offset = 12 + 5 + 4;
    let third_offset = second_offset + 16;
    bytes[third_offset + 12 + 100] ^= 0x40; // flip a bit in the third record's data
    let err = read_all(&bytes).unwrap_err();
    let msg = err.to_string();
    let (offset, fault) = fault_of(err);
    assert_eq!(offset, third_offset as u64);
    assert!(matches!(fault, RecordFault::DataCrc { .. }), "{fault:?}");
    assert!(
        msg.contains("mem.tfrecord") && msg.contains(&format!("byte {third_offset}")),
        "{msg}"
    );
}

#[test]
fn length_crc_mismatch_is_caught_before_the_length_is_used() {
    let mut bytes = encode(&records());
    bytes[3] ^= 0x10; // corrupt the first length: now about 1 MiB, but its CRC no longer matches
    let (offset, fault) = fault_of(read_all(&bytes).unwrap_err());
    assert_eq!(offset, 0);
    assert!(matches!(fault, RecordFault::LengthCrc { .. }), "{fault:?}");
}

/// A header whose length field has a valid CRC.
fn header(len: u64) -> Vec<u8> {
    let mut h = len.to_le_bytes().to_vec();
    h.extend_from_slice(&calico_data::waymo::tfrecord::masked_crc32c(&len.to_le_bytes()).to_le_bytes());
    h
}

#[test]
fn absurd_lengths_are_refused_without_allocating() {
    let mut bytes = encode(&[b"ok".to_vec()]);
    let at = bytes.len() as u64;
    bytes.extend(header(u64::MAX - 3));
    let mut reader = TfRecordReader::new(&bytes[..], "big.tfrecord");
    assert_eq!(reader.next_record().unwrap().unwrap(), b"ok");
    let (offset, fault) = fault_of(reader.next_record().unwrap_err());
    assert_eq!(offset, at);
    assert_eq!(
        fault,
        RecordFault::TooLong {
            len: u64::MAX - 3,
            max: 256 << 20
        }
    );
    // After an error the reader stays stopped.
    assert!(reader.next_record().unwrap().is_none());
    // A custom cap applies too, and so does the index.
    let small = encode(&[vec![1u8; 100]]);
    let mut reader = TfRecordReader::new(&small[..], "cap.tfrecord").with_max_record_bytes(99);
    assert!(matches!(
        fault_of(reader.next_record().unwrap_err()).1,
        RecordFault::TooLong { len: 100, max: 99 }
    ));
    let path = tmp("absurd.tfrecord");
    std::fs::write(&path, &bytes).unwrap();
    assert!(
        matches!(fault_of(TfRecordIndex::build(&path).unwrap_err()), (o, RecordFault::TooLong { .. }) if o == at)
    );
}

#[test]
fn a_valid_length_larger_than_the_file_is_a_truncation_not_an_allocation() {
    // 200 MiB claimed (under the cap, CRC valid), 10 bytes present: the reader must not reserve 200 MiB.
    let mut bytes = header(200 << 20);
    bytes.extend_from_slice(&[0u8; 10]);
    let mut reader = TfRecordReader::new(&bytes[..], "short.tfrecord");
    let (offset, fault) = fault_of(reader.next_record().unwrap_err());
    assert_eq!(offset, 0);
    assert_eq!(
        fault,
        RecordFault::Truncated {
            part: "data",
            needed: 200 << 20,
            got: 10
        }
    );
}

#[test]
fn every_truncation_point_is_reported() {
    let recs = vec![b"abcdefgh".to_vec(), b"xyz".to_vec()];
    let bytes = encode(&recs);
    let first_len = 12 + 8 + 4;
    for cut in 0..bytes.len() {
        let result = read_all(&bytes[..cut]);
        if cut == 0 || cut == first_len {
            assert_eq!(result.unwrap().len(), if cut == 0 { 0 } else { 1 });
            continue;
        }
        let (offset, fault) = fault_of(result.unwrap_err());
        let expected_offset = if cut < first_len { 0 } else { first_len as u64 };
        assert_eq!(offset, expected_offset, "cut at {cut}");
        assert!(
            matches!(fault, RecordFault::Truncated { .. }),
            "cut at {cut}: {fault:?}"
        );
        let path = tmp("truncated.tfrecord");
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let (o, f) = fault_of(TfRecordIndex::build(&path).unwrap_err());
        assert_eq!(
            (o, matches!(f, RecordFault::Truncated { .. })),
            (expected_offset, true),
            "index, cut at {cut}"
        );
    }
}

#[test]
fn file_errors_name_the_path() {
    let path = tmp("crc.tfrecord");
    let mut bytes = encode(&records());
    let last = bytes.len() - 1;
    bytes[last] ^= 1; // the last record's data CRC
    std::fs::write(&path, &bytes).unwrap();
    let mut reader = TfRecordReader::open(&path).unwrap();
    let msg = loop {
        match reader.next_record() {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("corruption not detected"),
            Err(e) => break e.to_string(),
        }
    };
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    let index = TfRecordIndex::build(&path).unwrap(); // headers are fine
    let mut buf = Vec::new();
    let err = index.read_into(3, &mut buf).unwrap_err().to_string();
    assert!(
        err.contains("data crc mismatch") && err.contains(&path.display().to_string()),
        "{err}"
    );
}

proptest! {
    #[test]
    fn any_records_round_trip(recs in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..300), 0..12)) {
        prop_assert_eq!(read_all(&encode(&recs)).unwrap(), recs);
    }

    #[test]
    fn any_single_bit_flip_is_detected(recs in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 1..64), 1..5), pos in any::<prop::sample::Index>(), bit in 0u8..8) {
        let mut bytes = encode(&recs);
        let i = pos.index(bytes.len());
        bytes[i] ^= 1 << bit;
        prop_assert!(read_all(&bytes).is_err());
    }
}
