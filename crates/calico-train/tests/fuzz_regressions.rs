//! The checkpoint restore path on hostile input: the inputs the fuzzer found (`fuzz/regressions/checkpoint/`)
//! replayed through the target's own entry point (`fuzz/entries/checkpoint.rs`), a genuine checkpoint and
//! damaged copies of it, and absurd sizes (a header length past the file, tensor shapes whose byte count
//! overflows) refused by name without allocating for them (a counting global allocator measures the peak).

use std::path::Path;

use calico_testkit::alloc::{CountingAllocator, peak_bytes_during};
use calico_testkit::fuzz::{damaged_copies, replay_regressions};
use calico_train::LoadedCheckpoint;
use candle_core::Device;

#[allow(dead_code)]
#[path = "../../../fuzz/entries/checkpoint.rs"]
mod entries;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

const MIB: usize = 1 << 20;

#[test]
fn checkpoint_inputs_replay() {
    if let Err(files) = replay_regressions("checkpoint", entries::checkpoint) {
        panic!("regression inputs panic again: {files:#?}");
    }
    let dir = tempfile::tempdir().unwrap();
    let genuine = entries::genuine_checkpoint(dir.path());
    let loaded = LoadedCheckpoint::from_bytes(&genuine, Path::new("seed.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(loaded.meta.step, 3);
    for input in damaged_copies(&genuine) {
        entries::checkpoint(&input);
    }
}

/// A safetensors file: the 8-byte header length, the JSON header, then `data_bytes` zero bytes.
fn safetensors_file(header_len: Option<u64>, header: &str, data_bytes: usize) -> Vec<u8> {
    let mut out = header_len.unwrap_or(header.len() as u64).to_le_bytes().to_vec();
    out.extend(header.as_bytes());
    out.extend(vec![0u8; data_bytes]);
    out
}

fn refused(bytes: &[u8], what: &str) {
    let (result, peak) = peak_bytes_during(|| {
        LoadedCheckpoint::from_bytes(bytes, Path::new("hostile.safetensors"), &Device::Cpu).map(|_| ())
    });
    let err = result.expect_err(what).to_string();
    assert!(err.contains("hostile.safetensors"), "{what}: {err}");
    assert!(peak < MIB, "{what}: allocated {peak} bytes");
}

#[test]
fn absurd_header_lengths_and_tensor_shapes_are_refused_without_allocating() {
    let meta =
        r#""__metadata__":{"calico.epoch":"0","calico.extra":"{}","calico.rng":"00:0:0","calico.step":"0"}"#;
    refused(
        &safetensors_file(Some(u64::MAX), "{}", 0),
        "a header length of 2^64 - 1",
    );
    refused(
        &safetensors_file(Some(1 << 40), "{}", 0),
        "a header length past the file",
    );
    let overflow = format!(
        r#"{{{meta},"w":{{"dtype":"F32","shape":[4294967296,4294967296,16],"data_offsets":[0,16]}}}}"#
    );
    refused(
        &safetensors_file(None, &overflow, 16),
        "a shape whose byte count overflows",
    );
    let huge = format!(r#"{{{meta},"w":{{"dtype":"F32","shape":[1073741824,64],"data_offsets":[0,16]}}}}"#);
    refused(
        &safetensors_file(None, &huge, 16),
        "a shape of 256 GiB over 16 bytes",
    );
    let past = format!(r#"{{{meta},"w":{{"dtype":"F32","shape":[4],"data_offsets":[0,1099511627776]}}}}"#);
    refused(&safetensors_file(None, &past, 16), "offsets past the file");
    let deep = format!(
        r#"{{"__metadata__":{{"calico.extra":"{}"}}}}"#,
        "[".repeat(100_000)
    );
    refused(
        &safetensors_file(None, &deep, 0),
        "calico.extra nested 100 000 deep",
    );
}

#[test]
fn non_finite_weights_are_refused_by_tensor_name() {
    let dir = tempfile::tempdir().unwrap();
    let mut bytes = entries::genuine_checkpoint(dir.path());
    // The first tensor's data starts right after the header: make its first f32 a NaN.
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    bytes[8 + n..8 + n + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    // The checksum would refuse the file first; blank it out (a checkpoint without one, as older calico wrote,
    // or a NaN written by something else) so that the finiteness check is what refuses it.
    let header = String::from_utf8(bytes[8..8 + n].to_vec()).unwrap();
    let start = header.find(r#""calico.crc32c""#).unwrap();
    let end = start + header[start..].find(',').unwrap() + 1;
    bytes[8 + start..8 + end].fill(b' ');
    let err = LoadedCheckpoint::from_bytes(&bytes, Path::new("nan.safetensors"), &Device::Cpu).unwrap_err();
    assert!(
        err.to_string().contains("nan.safetensors") && err.to_string().contains("NaN"),
        "{err}"
    );
}

#[test]
fn a_flipped_bit_or_a_cut_in_the_weights_is_a_named_error_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let genuine = entries::genuine_checkpoint(dir.path());
    let path = Path::new("last.safetensors");
    let data_start = 8 + usize::try_from(u64::from_le_bytes(genuine[..8].try_into().unwrap())).unwrap();
    assert!(
        genuine.len() > data_start + 4,
        "the genuine checkpoint holds weights"
    );
    for at in [data_start, (data_start + genuine.len()) / 2, genuine.len() - 1] {
        let mut flipped = genuine.clone();
        flipped[at] ^= 0x10;
        let err = LoadedCheckpoint::from_bytes(&flipped, path, &Device::Cpu)
            .expect_err("a flipped bit in the weights")
            .to_string();
        assert!(
            err.contains("last.safetensors") && err.contains("CRC-32C"),
            "byte {at}: {err}"
        );
    }
    let text = String::from_utf8_lossy(&genuine[8..data_start]).into_owned();
    let at = text.find(r#""calico.step":"3""#).expect("the step in the header") + 15;
    let mut stepped = genuine.clone();
    stepped[8 + at] = b'4';
    let err = LoadedCheckpoint::from_bytes(&stepped, path, &Device::Cpu)
        .expect_err("another step in the header")
        .to_string();
    assert!(err.contains("CRC-32C"), "{err}");
    let err = LoadedCheckpoint::from_bytes(&genuine[..genuine.len() - 4], path, &Device::Cpu)
        .expect_err("a cut file")
        .to_string();
    assert!(err.contains("last.safetensors"), "{err}");
}
