//! A TOML run config (pre-training, fine-tuning or table) parsed and validated through calico-train's config module.
//! The body is the shared entry point in `fuzz/entries/config.rs`; errors are expected, panics are bugs.
#![no_main]

// Links the allocation bound (`calico_fuzz::CappedAllocator`, the global allocator).
use calico_fuzz as _;

#[allow(dead_code)]
#[path = "../entries/config.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(
    init: calico_fuzz::write_seeds("config", || entries::genuine_configs()),
    |data: &[u8]| {
    entries::config(data);
    }
);
