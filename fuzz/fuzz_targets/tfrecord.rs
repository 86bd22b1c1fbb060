//! Fuzzes the TFRecord framing: the streaming reader over arbitrary bytes must return records or an error
//! (naming the source), never panic, never allocate past what the input holds, and accepted records must fit.
#![no_main]

use calico_data::waymo::TfRecordReader;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut reader = TfRecordReader::new(data, "fuzz.tfrecord").with_max_record_bytes(1 << 20);
    let mut framed = 0usize;
    loop {
        match reader.next_record() {
            Ok(Some(record)) => framed += record.len() + 16,
            Ok(None) => break,
            Err(e) => {
                assert!(e.to_string().contains("fuzz.tfrecord"));
                break;
            }
        }
    }
    assert!(framed <= data.len());
});
