//! One nuScenes table file (the first byte picks which of the 13) through its typed parser.
//! The body is the shared entry point in `fuzz/entries/data.rs`; errors are expected, panics are bugs.
#![no_main]

// Links the allocation bound (`calico_fuzz::CappedAllocator`, the global allocator).
use calico_fuzz as _;

#[allow(dead_code)]
#[path = "../entries/data.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    entries::nuscenes_table(data);
});
