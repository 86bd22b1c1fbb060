//! Files for calico: an IO error that names the operation and the file, and atomic writes, so that a reader
//! (or a resumed run) sees the old file or the new one, never half of either.
//!
//! # Overview
//! - [`Error`] / [`io_err`]: every failed file operation becomes `Error::Io { op, path, source }`, whose
//!   message names both (`create folder failed for runs/a: permission denied`). Library crates wrap it in
//!   their own `Error` (`#[error(transparent)] Io(#[from] calico_io::Error)`).
//! - [`write_atomic`] / [`write_atomic_with`]: a file written to a temporary sibling, flushed to disk and
//!   renamed over the target.
//! - [`replace_atomic`]: the same for writers that take a path (plotting backends, whole folders such as a
//!   generated dataset): the closure writes the temporary path, which is then renamed.
//! - [`tfrecord`]: TFRecord framing ([`tfrecord::masked_crc32c`], [`tfrecord::TfRecordWriter`]), shared by
//!   Waymo segments (calico-data) and TensorBoard event files (calico-tensorboard).
//!
//! A key design decision: the temporary name is in the target's own folder (a rename never crosses file
//! systems) and carries the process id, so two processes never write one temporary file, and a temporary
//! left by a killed process is never mistaken for a finished file (its name starts with `.` and ends in
//! `.tmp-<pid>` plus the target's extension).
//!
//! # Example
//! ```
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("summary.json");
//! calico_io::write_atomic(&path, b"{}")?;
//! calico_io::write_atomic(&path, b"{\"done\": true}")?;
//! assert_eq!(std::fs::read(&path)?, b"{\"done\": true}");
//! assert_eq!(std::fs::read_dir(dir.path())?.count(), 1, "no temporary is left behind");
//! let err = calico_io::write_atomic(&dir.path().join("summary.json/x"), b"").unwrap_err();
//! assert!(err.to_string().contains("summary.json"), "{err}");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod error;
pub mod tfrecord;

pub use error::{Error, Result};

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Wraps an `io::Error` with the operation and the file: `fs::read(p).map_err(io_err("read", p))`.
pub fn io_err<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// The folder `path` lives in (`.` for a bare file name).
fn parent_of(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// The temporary sibling of `path`: `.<name>.tmp-<pid>`, plus `path`'s extension so that writers which pick
/// a format by extension (PNG) still do.
pub fn temporary_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ext = path
        .extension()
        .map(|e| format!(".{}", e.to_string_lossy()))
        .unwrap_or_default();
    parent_of(path).join(format!(".{name}.tmp-{}{ext}", std::process::id()))
}

/// Removes the temporary files and folders ([`temporary_path`]) that killed processes left in `dir` and,
/// `depth` levels down, in its sub-folders: a `.<name>.tmp-<pid>…` whose process no longer runs (on Linux, no
/// `/proc/<pid>`; elsewhere nothing is removed). A temporary of a process that still runs is kept, so a run
/// beside this one is not disturbed. Returns how many were removed; a folder that does not exist holds none.
pub fn remove_stale_temporaries(dir: &Path, depth: usize) -> Result<usize> {
    let proc = Path::new("/proc");
    if !proc.join("self").exists() {
        return Ok(0);
    }
    let Ok(entries) = fs::read_dir(dir) else {
        return Ok(0);
    };
    let mut removed = 0;
    for entry in entries {
        let entry = entry.map_err(io_err("list", dir))?;
        let path = entry.path();
        let kind = entry.file_type().map_err(io_err("inspect", &path))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let pid = name
            .strip_prefix('.')
            .and_then(|rest| rest.rsplit_once(".tmp-"))
            .map(|(_, tail)| tail.split('.').next().unwrap_or_default())
            .and_then(|pid| pid.parse::<u32>().ok());
        if let Some(pid) = pid
            && pid != std::process::id()
            && !proc.join(pid.to_string()).exists()
        {
            // A folder is the temporary of `replace_atomic` (a world being generated, say).
            if kind.is_dir() {
                fs::remove_dir_all(&path).map_err(io_err("remove", &path))?;
            } else {
                fs::remove_file(&path).map_err(io_err("remove", &path))?;
            }
            removed += 1;
        } else if kind.is_dir() && depth > 0 {
            removed += remove_stale_temporaries(&path, depth - 1)?;
        }
    }
    Ok(removed)
}

/// Writes `bytes` to `path` atomically (creating its folder): a temporary sibling is written, synced to disk
/// and renamed over `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Writes `path` atomically with `fill`, which writes the content into a buffered temporary file (creating
/// the folder first). On any error the temporary file is removed and `path` is untouched.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<()> {
    let dir = parent_of(path);
    fs::create_dir_all(dir).map_err(io_err("create folder", dir))?;
    let tmp = temporary_path(path);
    let written = (|| -> std::result::Result<(), (&'static str, std::io::Error)> {
        let file = File::create(&tmp).map_err(|e| ("create", e))?;
        let mut w = BufWriter::new(file);
        fill(&mut w).map_err(|e| ("write", e))?;
        w.flush().map_err(|e| ("write", e))?;
        let file = w.into_inner().map_err(|e| ("write", e.into_error()))?;
        file.sync_all().map_err(|e| ("sync", e))
    })();
    if let Err((op, source)) = written {
        let _ = fs::remove_file(&tmp);
        return Err(Error::Io {
            op,
            path: tmp,
            source,
        });
    }
    fs::rename(&tmp, path).map_err(|source| {
        let _ = fs::remove_file(&tmp);
        Error::Io {
            op: "rename",
            path: path.to_path_buf(),
            source,
        }
    })
}

/// Makes `path` (a file or a folder) atomically with `make`, which writes the temporary path it is given
/// ([`temporary_path`]; removed first if a killed process left it). On success the temporary is renamed over
/// `path` (a folder only where `path` does not exist or is an empty folder); on failure it is removed.
pub fn replace_atomic<E: From<Error>>(
    path: &Path,
    make: impl FnOnce(&Path) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let dir = parent_of(path);
    fs::create_dir_all(dir).map_err(io_err("create folder", dir))?;
    let tmp = temporary_path(path);
    remove_any(&tmp)?;
    if let Err(e) = make(&tmp) {
        let _ = remove_any(&tmp);
        return Err(e);
    }
    // `rename` replaces an empty folder on Linux but not everywhere: remove it explicitly (a folder with
    // content is refused, never overwritten).
    let emptied = if tmp.is_dir() && path.is_dir() {
        fs::remove_dir(path).map_err(|source| ("remove empty folder", source))
    } else {
        Ok(())
    };
    emptied
        .and_then(|()| fs::rename(&tmp, path).map_err(|source| ("rename", source)))
        .map_err(|(op, source)| {
            let _ = remove_any(&tmp);
            E::from(Error::Io {
                op,
                path: path.to_path_buf(),
                source,
            })
        })
}

/// Removes a file or a folder tree, if there is one.
fn remove_any(path: &Path) -> Result<()> {
    match fs::symlink_metadata(path) {
        Err(_) => Ok(()),
        Ok(m) if m.is_dir() => fs::remove_dir_all(path).map_err(io_err("remove", path)),
        Ok(_) => fs::remove_file(path).map_err(io_err("remove", path)),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn temporaries_of_dead_processes_are_removed_and_others_kept() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("checkpoints");
        std::fs::create_dir_all(&sub).unwrap();
        // pid 4194304 is above Linux's pid_max (2^22), so no process has it.
        let dead = [
            dir.path().join(".config.toml.tmp-4194304.toml"),
            sub.join(".last.safetensors.tmp-4194304.safetensors"),
        ];
        let world = dir.path().join(".world-train.tmp-4194304");
        std::fs::create_dir_all(world.join("samples")).unwrap();
        std::fs::write(world.join("samples/a.jpg"), b"x").unwrap();
        let mine = super::temporary_path(&sub.join("final.safetensors"));
        let kept = [
            mine.clone(),
            dir.path().join("config.toml"),
            dir.path().join(".hidden"),
            dir.path().join("x.tmp-4194304"),
        ];
        for p in dead.iter().chain(&kept) {
            std::fs::write(p, b"x").unwrap();
        }
        assert_eq!(super::remove_stale_temporaries(dir.path(), 1).unwrap(), 3);
        assert!(dead.iter().all(|p| !p.exists()) && !world.exists());
        assert!(kept.iter().all(|p| p.exists()));
        assert_eq!(
            super::remove_stale_temporaries(&dir.path().join("none"), 1).unwrap(),
            0
        );
    }

    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_failed_fill_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.json");
        write_atomic(&path, b"old").unwrap();
        let err = write_atomic_with(&path, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("disk full"), "{err}");
        assert_eq!(fs::read(&path).unwrap(), b"old");
        assert_eq!(names(dir.path()), vec!["a.json"]);
    }

    #[test]
    fn the_temporary_keeps_the_extension_and_hides() {
        let t = temporary_path(Path::new("runs/x/loss.png"));
        let name = t.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            name.starts_with(".loss.png.tmp-") && name.ends_with(".png"),
            "{name}"
        );
        assert_eq!(t.parent(), Some(Path::new("runs/x")));
    }

    #[test]
    fn a_folder_is_published_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("world");
        let failed: std::result::Result<(), Error> = replace_atomic(&root, |tmp| {
            fs::create_dir_all(tmp.join("samples")).map_err(io_err("create folder", tmp))?;
            Err(io_err("write", tmp)(std::io::Error::other("killed")))
        });
        assert!(failed.is_err());
        assert!(names(dir.path()).is_empty(), "nothing half-written is left");
        fs::create_dir(&root).unwrap();
        replace_atomic::<Error>(&root, |tmp| {
            fs::create_dir_all(tmp.join("samples")).map_err(io_err("create folder", tmp))
        })
        .unwrap();
        assert_eq!(names(&root), vec!["samples"]);
        let full = replace_atomic::<Error>(&root, |tmp| fs::create_dir(tmp).map_err(io_err("create", tmp)));
        assert!(full.is_err(), "a folder with content is never replaced");
        assert_eq!(names(&root), vec!["samples"]);
    }
}
