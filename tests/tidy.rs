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

// ---------------------------------------------------------------------------------------------------------------
// Documents: every path, section citation and environment a file names is inside the repository.

/// Files another change is rewriting right now, each exempt from one check until it lands. Each entry must still
/// break its check (so the entry goes as soon as the file is fixed): `(check, file)`.
const PENDING: &[(&str, &str)] = &[];

/// The section sign (written as an escape, so that this file cites no section itself).
const SECTION: char = '\u{a7}';

/// Extensions of the repository files a reference is checked for.
const REFERENCED_EXTENSIONS: [&str; 7] = ["md", "txt", "sh", "py", "rs", "toml", "json"];

/// The tracked text files (`git ls-files`; the tree without `target*`, hidden and ignored data folders when git
/// is not available), as workspace-relative paths with their text. Binary files are left out.
fn tracked_text_files() -> Vec<(String, String)> {
    let root = workspace_root();
    let listed = std::process::Command::new("git")
        .args(["ls-files", "-z"])
        .current_dir(&root)
        .output()
        .ok()
        .filter(|o| o.status.success() && !o.stdout.is_empty())
        .map(|o| {
            String::from_utf8_lossy(&o.stdout)
                .split('\0')
                .filter(|p| !p.is_empty())
                .map(str::to_owned)
                .collect::<Vec<_>>()
        });
    let paths = listed.unwrap_or_else(|| {
        let mut all = Vec::new();
        walk_files(&root, &root, &mut all);
        all
    });
    let mut files: Vec<(String, String)> = paths
        .into_iter()
        .filter_map(|p| fs::read_to_string(root.join(&p)).ok().map(|text| (p, text)))
        .collect();
    files.sort();
    files
}

fn walk_files(root: &Path, dir: &Path, out: &mut Vec<String>) {
    let Ok(entries) = fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name != ".ci" {
            continue; // .git (a file in a worktree), editor and tool state
        }
        if path.is_dir() {
            if !(name.starts_with("target") || (dir == root && ["data", "runs"].contains(&name.as_str()))) {
                walk_files(root, &path, out);
            }
        } else if let Ok(rel) = path.strip_prefix(root) {
            out.push(rel.to_string_lossy().into_owned());
        }
    }
}

fn is_path_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || "_./-".contains(c)
}

/// The path-like words of `line` (maximal runs of `[A-Za-z0-9_./-]`, trailing dots trimmed), with their byte
/// offsets.
fn path_words(line: &str) -> Vec<(usize, &str)> {
    let mut words = Vec::new();
    let mut start = None;
    for (i, c) in line.char_indices().chain(std::iter::once((line.len(), ' '))) {
        match (start, is_path_char(c)) {
            (None, true) => start = Some(i),
            (Some(s), false) => {
                let word = line[s..i].trim_end_matches('.');
                if !word.is_empty() {
                    words.push((s, word));
                }
                start = None;
            }
            _ => {}
        }
    }
    words
}

/// The top-level folders of the repository (the first component of every tracked path that has one).
fn top_level_folders(files: &[(String, String)]) -> Vec<String> {
    let mut tops: Vec<String> = files
        .iter()
        .filter_map(|(p, _)| p.split_once('/').map(|(top, _)| top.to_owned()))
        .collect();
    tops.sort();
    tops.dedup();
    tops
}

/// Whether `word` names a file of the repository: a path under a top-level folder with one of
/// [`REFERENCED_EXTENSIONS`].
fn is_repository_path(word: &str, tops: &[String]) -> bool {
    let (Some((top, _)), Some((_, ext))) = (word.split_once('/'), word.rsplit_once('.')) else {
        return false;
    };
    tops.iter().any(|t| t == top) && REFERENCED_EXTENSIONS.contains(&ext)
}

/// `word` resolved from the workspace root, the citing file's folder or the citing file's package root, if it
/// names an existing file.
fn resolve(citing: &str, word: &str) -> Option<PathBuf> {
    let root = workspace_root();
    let mut bases = vec![root.clone()];
    let mut dir = root.join(citing);
    while dir.pop() && dir.starts_with(&root) {
        bases.push(dir.clone());
    }
    bases.into_iter().map(|b| b.join(word)).find(|p| p.is_file())
}

/// Asserts that `offenders` holds exactly the violations of check `check` that [`PENDING`] does not excuse, and
/// that every pending entry of the check still has a violation.
fn assert_clean(check: &str, offenders: Vec<(String, String)>) {
    let pending: Vec<&str> = PENDING
        .iter()
        .filter(|(c, _)| *c == check)
        .map(|(_, f)| *f)
        .collect();
    let stale: Vec<&&str> = pending
        .iter()
        .filter(|f| !offenders.iter().any(|(file, _)| file == **f))
        .collect();
    let left: Vec<String> = offenders
        .into_iter()
        .filter(|(file, _)| !pending.contains(&file.as_str()))
        .map(|(file, what)| format!("{file}: {what}"))
        .collect();
    assert!(left.is_empty(), "{check}: {left:#?}");
    assert!(
        stale.is_empty(),
        "{check}: remove these fixed files from PENDING: {stale:?}"
    );
}

#[test]
fn every_repository_path_a_file_names_exists() {
    let files = tracked_text_files();
    let tops = top_level_folders(&files);
    let mut offenders = Vec::new();
    for (file, text) in &files {
        for (n, line) in text.lines().enumerate() {
            for (_, word) in path_words(line) {
                if is_repository_path(word, &tops) && resolve(file, word).is_none() {
                    offenders.push((file.clone(), format!("line {}: `{word}` does not exist", n + 1)));
                }
            }
        }
    }
    assert_clean("document paths", offenders);
}

/// The section numbers of a Markdown document's headings (`## 4.`, `### 4.3 ...` give `4`, `4.3`).
fn section_numbers(text: &str) -> Vec<String> {
    text.lines()
        .filter(|l| l.starts_with('#'))
        .filter_map(|l| {
            let number = l
                .trim_start_matches('#')
                .trim_start()
                .split(' ')
                .next()?
                .trim_end_matches('.');
            let ok = !number.is_empty()
                && number
                    .split('.')
                    .all(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit()));
            ok.then(|| number.to_owned())
        })
        .collect()
}

/// The section citations of one line: `(offset of the section sign, number, the document it cites)`. A section
/// sign cites the nearest `.md` path before it on the line unless a `;`, `)` or `. ` lies between them; `None`
/// when there is none.
fn section_citations(line: &str) -> Vec<(usize, String, Option<String>)> {
    let words = path_words(line);
    let mut out = Vec::new();
    for (at, _) in line.match_indices(SECTION) {
        let number: String = line[at + SECTION.len_utf8()..]
            .chars()
            .take_while(|c| c.is_ascii_digit() || *c == '.')
            .collect();
        let number = number.trim_end_matches('.').to_owned();
        let doc = words
            .iter()
            .rev()
            .find(|(w_at, w)| *w_at < at && w.ends_with(".md"))
            .filter(|(w_at, w)| {
                let between = &line[w_at + w.len()..at];
                !(between.contains(';') || between.contains(')') || between.contains(". "))
            })
            .map(|(_, w)| (*w).to_owned());
        out.push((at, number, doc));
    }
    out
}

#[test]
fn every_section_citation_names_a_repository_document_and_an_existing_section() {
    let files = tracked_text_files();
    let spec_word = format!("spec {SECTION}");
    let mut offenders = Vec::new();
    for (file, text) in &files {
        let own_doc = file.starts_with("docs/") && file.ends_with(".md");
        for (n, line) in text.lines().enumerate() {
            if line.contains(&spec_word) {
                offenders.push((
                    file.clone(),
                    format!("line {}: cites `{spec_word}`: name docs/method.md", n + 1),
                ));
            }
            for (_, number, doc) in section_citations(line) {
                let target = match (&doc, own_doc) {
                    (Some(doc), _) => resolve(file, doc),
                    (None, true) => Some(workspace_root().join(file)),
                    (None, false) => {
                        offenders.push((
                            file.clone(),
                            format!("line {}: `{SECTION}{number}` names no document", n + 1),
                        ));
                        continue;
                    }
                };
                let Some(target) = target else {
                    offenders.push((
                        file.clone(),
                        format!("line {}: `{doc:?}` is not in the repository", n + 1),
                    ));
                    continue;
                };
                let sections = section_numbers(&fs::read_to_string(&target).unwrap_or_default());
                if number.is_empty() || !sections.contains(&number) {
                    let shown = target
                        .strip_prefix(workspace_root())
                        .unwrap_or(&target)
                        .display()
                        .to_string();
                    offenders.push((
                        file.clone(),
                        format!("line {}: {shown} has no section {SECTION}{number}", n + 1),
                    ));
                }
            }
        }
    }
    assert_clean("section citations", offenders);
}

#[test]
fn no_file_names_a_path_outside_the_repository() {
    // Built from pieces so that this file does not name them itself.
    let outside = [concat!("/wo", "rk/"), concat!("ven", "vs/")];
    let mut offenders = Vec::new();
    for (file, text) in tracked_text_files() {
        for (n, line) in text.lines().enumerate() {
            for word in outside.iter().filter(|w| line.contains(**w)) {
                offenders.push((file.clone(), format!("line {}: names `{word}`", n + 1)));
            }
        }
    }
    assert_clean("outside paths", offenders);
}

/// The pinned lines of a requirements file (comments and blank lines left out).
fn pins(text: &str) -> Vec<&str> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect()
}

#[test]
fn reference_environments_are_pinned_and_shared_names_pin_the_same() {
    let files = tracked_text_files();
    let mut envs: Vec<(String, String, String)> = Vec::new(); // (name, requirements, citing file)
    for (file, text) in &files {
        for (at, _) in text.match_indices("ref-venv.sh ") {
            let mut args = text[at + "ref-venv.sh ".len()..].split_whitespace();
            let (Some(name), Some(req)) = (args.next(), args.next()) else {
                continue;
            };
            let req = req.trim_end_matches([')', '`', '"', ';']);
            if name.chars().all(|c| c.is_ascii_lowercase() || c == '-') && req.ends_with(".txt") {
                envs.push((name.to_owned(), req.to_owned(), file.clone()));
            }
        }
    }
    assert!(
        envs.len() >= 3,
        "no `scripts/ref-venv.sh NAME REQUIREMENTS` command found: {envs:?}"
    );
    let root = workspace_root();
    for (name, req, file) in &envs {
        let text = fs::read_to_string(root.join(req))
            .unwrap_or_else(|_| panic!("{file}: `{req}` (environment {name}) does not exist"));
        let unpinned: Vec<&str> = pins(&text).into_iter().filter(|p| !p.contains("==")).collect();
        assert!(
            unpinned.is_empty(),
            "{req}: not pinned as name==version: {unpinned:?}"
        );
        for (other_name, other_req, _) in &envs {
            if other_name == name && other_req != req {
                let other = fs::read_to_string(root.join(other_req)).unwrap_or_default();
                assert_eq!(
                    pins(&text),
                    pins(&other),
                    "{req} and {other_req} share environment {name}"
                );
            }
        }
    }
}
