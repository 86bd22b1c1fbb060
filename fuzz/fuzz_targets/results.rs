//! A nuScenes `results.json`: parsed, validated and evaluated against the tiny fixture's ground truth.
//! The body is the shared entry point in `fuzz/entries/eval.rs`; errors are expected, panics are bugs.
#![no_main]

// Links the allocation bound (`calico_fuzz::CappedAllocator`, the global allocator).
use calico_fuzz as _;

#[allow(dead_code)]
#[path = "../entries/eval.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(
    init: calico_fuzz::write_seeds("results", || vec![entries::genuine_results(calico_fuzz::fixture_root())]),
    |data: &[u8]| {
    entries::results(data, calico_fuzz::fixture_root());
    }
);
