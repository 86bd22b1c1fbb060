//! A `.pcd.bin` sweep and its transform (a 56-byte pose prefix, then the file).
//! The body is the shared entry point in `fuzz/entries/data.rs`; errors are expected, panics are bugs.
#![no_main]

// Links the allocation bound (`calico_fuzz::CappedAllocator`, the global allocator).
use calico_fuzz as _;

#[allow(dead_code)]
#[path = "../entries/data.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    entries::pcd(data);
});
