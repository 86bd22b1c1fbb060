//! A map expansion JSON file: parse, geometry resolution and the six BEV masks.
//! The body is the shared entry point in `fuzz/entries/data.rs`; errors are expected, panics are bugs.
#![no_main]

// Links the allocation bound (`calico_fuzz::CappedAllocator`, the global allocator).
use calico_fuzz as _;

#[allow(dead_code)]
#[path = "../entries/data.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    entries::map_expansion(data);
});
