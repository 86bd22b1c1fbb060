//! Dataset-root containment through symbolic links.
//!
//! A `filename` field is checked lexically at open (relative, no `..`, see `nuscenes::index`); a file that
//! passes can still be a symbolic link (or sit under one) that resolves outside the root. Before a blob is read
//! its path is resolved ([`std::fs::canonicalize`]) and refused with [`Error::LinkEscapesRoot`] when the result
//! is not under the resolved root; the reader then opens the **resolved** path, so a link swapped after the
//! check is not followed. The root itself may be a link (`data/nuscenes -> /mnt/datasets/nuscenes` is fine):
//! link the whole dataset folder, not its sub-folders.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A dataset root, resolved once.
#[derive(Debug, Clone)]
pub(crate) struct DatasetRoot {
    /// The root as given.
    given: PathBuf,
    /// The root with every link resolved (the given path when it cannot be resolved, e.g. it does not exist).
    resolved: PathBuf,
}

impl DatasetRoot {
    /// Resolves `root`.
    pub fn new(root: &Path) -> Self {
        Self {
            given: root.to_path_buf(),
            resolved: std::fs::canonicalize(root).unwrap_or_else(|_| root.to_path_buf()),
        }
    }

    /// The root as given.
    pub fn given(&self) -> &Path {
        &self.given
    }

    /// `path` (a file under the root) resolved, or refused when it resolves outside the root (`row` names what
    /// pointed at it). A path that does not resolve (a missing file) comes back as is: the read that follows
    /// fails with an error naming it.
    pub fn contain(&self, path: PathBuf, row: impl FnOnce() -> String) -> Result<PathBuf> {
        match std::fs::canonicalize(&path) {
            Ok(resolved) if resolved.starts_with(&self.resolved) => Ok(resolved),
            Ok(resolved) => Err(Error::LinkEscapesRoot {
                row: row(),
                path,
                resolved,
                root: self.resolved.clone(),
            }),
            Err(_) => Ok(path),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn links_inside_pass_and_links_outside_are_refused() {
        let outside = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("secret"), b"x").unwrap();
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("samples")).unwrap();
        std::fs::write(dir.path().join("samples/a.bin"), b"x").unwrap();
        std::os::unix::fs::symlink(dir.path().join("samples/a.bin"), dir.path().join("inside")).unwrap();
        std::os::unix::fs::symlink(outside.path().join("secret"), dir.path().join("escape")).unwrap();
        std::os::unix::fs::symlink(outside.path(), dir.path().join("linked_dir")).unwrap();
        let root = DatasetRoot::new(dir.path());
        let ok = root.contain(dir.path().join("inside"), || "row".into()).unwrap();
        assert!(ok.ends_with("samples/a.bin"));
        for name in ["escape", "linked_dir/secret"] {
            let err = root
                .contain(dir.path().join(name), || {
                    format!("sample_data t filename {name:?}")
                })
                .unwrap_err();
            assert!(matches!(err, Error::LinkEscapesRoot { .. }), "{err}");
            assert!(
                err.to_string().contains(name) && err.to_string().contains("secret"),
                "{err}"
            );
        }
        let missing = dir.path().join("missing.bin");
        assert_eq!(root.contain(missing.clone(), || "row".into()).unwrap(), missing);
    }
}
