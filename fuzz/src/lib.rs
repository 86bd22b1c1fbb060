//! Support shared by the calico fuzz targets: an allocation bound that turns any single allocation over
//! [`MAX_ALLOCATION_BYTES`] into a crash libFuzzer records (with `--sanitizer none` libFuzzer's own
//! `-malloc_limit_mb` cannot see allocations), and the small nuScenes world the dataset targets read blobs from.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The largest single allocation a target may make: above every documented reader limit that sizes one buffer
/// (a 256 MiB TFRecord record or image decode, a 32 MiB inflated range image), far below an unchecked length.
pub const MAX_ALLOCATION_BYTES: usize = 320 << 20;

/// The system allocator, aborting on an allocation over [`MAX_ALLOCATION_BYTES`].
pub struct CappedAllocator;

fn over_bound() -> ! {
    // Unbuffered stderr: no allocation on the way out.
    let _ = std::io::Write::write_all(
        &mut std::io::stderr(),
        b"calico-fuzz: allocation over the bound\n",
    );
    std::process::abort()
}

// SAFETY: every call forwards to `System` with the caller's layout; the bound only adds an abort.
unsafe impl GlobalAlloc for CappedAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION_BYTES {
            over_bound();
        }
        // SAFETY: forwarded as is.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION_BYTES {
            over_bound();
        }
        // SAFETY: forwarded as is.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded as is.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > MAX_ALLOCATION_BYTES {
            over_bound();
        }
        // SAFETY: forwarded as is.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: CappedAllocator = CappedAllocator;

/// The tiny nuScenes fixture (`FixtureSpec::tiny`, deterministic), written once per machine under `/dev/shm`
/// (or `$CALICO_FUZZ_WORLD`): the root the table targets open their tables over.
pub fn fixture_root() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let root = std::env::var_os("CALICO_FUZZ_WORLD")
            .map_or_else(|| PathBuf::from("/dev/shm/calico-fuzz-fixture"), PathBuf::from);
        let spec = calico_data::nuscenes::fixture::FixtureSpec::tiny();
        if !root.join(&spec.version).join("sample.json").is_file() {
            let tmp = root.with_extension(format!("tmp{}", std::process::id()));
            if calico_data::nuscenes::fixture::write_fixture(&tmp, &spec).is_ok()
                && std::fs::rename(&tmp, &root).is_err()
            {
                let _ = std::fs::remove_dir_all(&tmp);
            }
        }
        root
    })
}

/// With `CALICO_FUZZ_SEEDS=<dir>` set, writes the genuine inputs `make` returns as `<dir>/<target>/genuine-<i>`
/// (for targets whose genuine files come from a calico writer rather than from a dataset on disk).
pub fn write_seeds(target: &str, make: impl FnOnce() -> Vec<Vec<u8>>) {
    let Some(dir) = std::env::var_os("CALICO_FUZZ_SEEDS") else {
        return;
    };
    let dir = Path::new(&dir).join(target);
    if std::fs::create_dir_all(&dir).is_ok() {
        for (i, seed) in make().iter().enumerate() {
            let _ = std::fs::write(dir.join(format!("genuine-{i}")), seed);
        }
    }
}
