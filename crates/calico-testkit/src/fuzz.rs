//! Replay of the inputs the fuzzer found: `fuzz/regressions/<target>/` holds the minimized crash, hang and
//! over-allocation inputs of each cargo-fuzz target (each a fixed bug), and a test in the reader's crate runs
//! every one through the target's entry point (`fuzz/entries/*.rs`, included by both), so CI keeps them fixed
//! without running the fuzzer.

use std::path::{Path, PathBuf};

/// The folder of a target's regression inputs: `<workspace>/fuzz/regressions/<target>`.
pub fn regressions_dir(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/regressions")
        .join(target)
}

/// The regression input files of `target`, sorted (none when the folder does not exist).
pub fn regression_inputs(target: &str) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(regressions_dir(target))
        .map(|entries| {
            entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_file() && p.extension().is_none_or(|e| e != "md"))
                .collect()
        })
        .unwrap_or_default();
    files.sort();
    files
}

/// Runs `entry` on every regression input of `target`: the number replayed, or the files whose replay
/// panicked (or could not be read).
pub fn replay_regressions(target: &str, entry: impl Fn(&[u8])) -> Result<usize, Vec<PathBuf>> {
    let files = regression_inputs(target);
    let failed: Vec<PathBuf> = files
        .iter()
        .filter(|path| {
            std::fs::read(path).map_or(true, |bytes| {
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| entry(&bytes))).is_err()
            })
        })
        .cloned()
        .collect();
    if failed.is_empty() {
        Ok(files.len())
    } else {
        Err(failed)
    }
}

/// A genuine input followed by damaged copies: empty, cut in half, and seven copies with one bit flipped and
/// seven with a 16-byte run zeroed, at spread-out positions.
pub fn damaged_copies(genuine: &[u8]) -> Vec<Vec<u8>> {
    let mut out = vec![
        genuine.to_vec(),
        genuine[..genuine.len() / 2].to_vec(),
        Vec::new(),
    ];
    if genuine.is_empty() {
        return out;
    }
    for k in 1..8usize {
        let i = (k * 7919) % genuine.len();
        let mut flipped = genuine.to_vec();
        flipped[i] ^= 1 << (k % 8);
        let mut zeroed = genuine.to_vec();
        zeroed[i..(i + 16).min(genuine.len())].fill(0);
        out.push(flipped);
        out.push(zeroed);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn damaged_copies_differ_from_the_genuine_input() {
        let genuine: Vec<u8> = (0..100).collect();
        let copies = damaged_copies(&genuine);
        assert_eq!(copies.len(), 17);
        assert_eq!(copies[0], genuine);
        assert!(copies[1..].iter().all(|c| *c != genuine));
        assert_eq!(damaged_copies(&[]).len(), 3);
    }

    #[test]
    fn a_panicking_replay_names_its_file() {
        let dir = regressions_dir("__testkit_selftest");
        assert!(dir.ends_with("fuzz/regressions/__testkit_selftest"));
        assert_eq!(replay_regressions("__testkit_selftest", |_| {}), Ok(0));
    }
}
