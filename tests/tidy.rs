//! Tidy checks over the whole workspace, run by `cargo test` (rust-analyzer's convention).

use std::fs;
use std::path::{Path, PathBuf};

/// The most lines a source file may have before it must be split.
const MAX_LINES: usize = 800;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the workspace root")
        .to_path_buf()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if path.is_dir() {
            if name != "target" && !name.starts_with('.') && !name.starts_with("target-") {
                rust_files(&path, out);
            }
        } else if name.ends_with(".rs") {
            out.push(path);
        }
    }
}

fn workspace_sources() -> Vec<PathBuf> {
    let root = workspace_root();
    let mut files = Vec::new();
    for dir in ["crates", "xtask", "tests", "fuzz"] {
        rust_files(&root.join(dir), &mut files);
    }
    files.sort();
    files
}

#[test]
fn every_source_file_opens_with_module_docs() {
    let offenders: Vec<_> = workspace_sources()
        .into_iter()
        .filter(|path| {
            let text = fs::read_to_string(path).unwrap_or_default();
            !text.trim_start().starts_with("//!")
        })
        .collect();
    assert!(
        offenders.is_empty(),
        "files without a leading `//!` doc comment: {offenders:#?}"
    );
}

#[test]
fn source_files_stay_under_the_size_limit() {
    let offenders: Vec<_> = workspace_sources()
        .into_iter()
        .filter_map(|path| {
            let text = fs::read_to_string(&path).unwrap_or_default();
            // Generated tables (e.g. the devkit's split lists) say so in their header and are exempt.
            let generated = text
                .lines()
                .take(5)
                .any(|line| line.contains("@generated") || line.contains("do not edit by hand"));
            let lines = text.lines().count();
            (lines > MAX_LINES && !generated).then_some((path, lines))
        })
        .collect();
    assert!(
        offenders.is_empty(),
        "files over {MAX_LINES} lines (split them): {offenders:#?}"
    );
}

#[test]
fn ci_runs_the_readme_test_command() {
    let root = workspace_root();
    let readme = fs::read_to_string(root.join("README.md")).expect("README.md exists");
    let ci = fs::read_to_string(root.join(".ci/run")).expect(".ci/run exists");
    let command = readme
        .lines()
        .map(str::trim)
        .find(|line| line.starts_with("cargo test"))
        .expect("the README names a `cargo test` command");
    assert!(
        ci.contains(command),
        ".ci/run does not run the README's test command `{command}`"
    );
}

#[test]
fn every_library_crate_has_one_error_type() {
    let root = workspace_root();
    let crates = fs::read_dir(root.join("crates")).expect("crates/ exists");
    for entry in crates.flatten() {
        let error_rs = entry.path().join("src/error.rs");
        let text = fs::read_to_string(&error_rs).unwrap_or_default();
        assert!(
            text.contains("thiserror::Error") && text.contains("pub enum Error"),
            "{} must define `pub enum Error` with thiserror",
            error_rs.display()
        );
    }
}

#[test]
fn library_code_denies_unwrap_expect_and_panic() {
    let root = workspace_root();
    let crates = fs::read_dir(root.join("crates")).expect("crates/ exists");
    for entry in crates.flatten() {
        let lib_rs = entry.path().join("src/lib.rs");
        let text = fs::read_to_string(&lib_rs).unwrap_or_default();
        assert!(
            text.contains("deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)"),
            "{} must deny unwrap, expect and panic outside tests",
            lib_rs.display()
        );
    }
}
