//! The one error type of calico-io.

use std::path::PathBuf;

/// The one error type of calico-io.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be created, read, written or renamed.
    #[error("{op} failed for {path}: {source}")]
    Io {
        /// What was being done (`write`, `rename`, `read`, ...).
        op: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// `Result` with calico-io's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
