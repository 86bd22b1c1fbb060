//! A safetensors checkpoint through calico-train's restore path (`LoadedCheckpoint::from_bytes`, restore).
//! The body is the shared entry point in `fuzz/entries/checkpoint.rs`; errors are expected, panics are bugs.
#![no_main]

// Links the allocation bound (`calico_fuzz::CappedAllocator`, the global allocator).
use calico_fuzz as _;

#[allow(dead_code)]
#[path = "../entries/checkpoint.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(
    init: calico_fuzz::write_seeds("checkpoint", || {
        let dir = std::env::temp_dir().join(format!("calico-fuzz-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        vec![entries::genuine_checkpoint(&dir)]
    }),
    |data: &[u8]| {
    entries::checkpoint(data);
    }
);
