//! The whole `Tables` load: 13 tables as one JSON object, every token link, pose and filename checked, then
//! keyframes loaded from the blobs of the tiny fixture (points, sweeps, boxes, map target, cameras).
//! The body is the shared entry point in `fuzz/entries/data.rs`; errors are expected, panics are bugs.
#![no_main]

// Links the allocation bound (`calico_fuzz::CappedAllocator`, the global allocator).
use calico_fuzz as _;

#[allow(dead_code)]
#[path = "../entries/data.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    entries::nuscenes_tables(data, calico_fuzz::fixture_root());
});
