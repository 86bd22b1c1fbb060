//! The one error type of calico-train.

use std::path::PathBuf;

/// Everything that can go wrong while running, saving or resuming a training run.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file of the run folder could not be read or written.
    #[error("{op} failed for {path}: {source}")]
    Io {
        /// What was being done (`write`, `rename`, `read`, ...).
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A checkpoint file is malformed or does not match the model it is loaded into.
    #[error("bad checkpoint {path}: {reason}")]
    BadCheckpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A config could not be serialised or parsed (unknown key, wrong type).
    #[error("bad config {path}: {reason}")]
    BadConfig {
        /// The config file (or `<memory>`, `<overrides>`).
        path: PathBuf,
        /// The parser's message.
        reason: String,
    },
    /// A `key=value` config override could not be applied.
    #[error("bad override `{text}`: {reason}")]
    BadOverride {
        /// The override as given.
        text: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The loss became NaN or infinite; the last good checkpoint is kept.
    #[error("loss is not finite ({value}) at step {step}; the last good checkpoint is kept")]
    NonFiniteLoss {
        /// The optimizer step at which it happened.
        step: u64,
        /// The offending value.
        value: f64,
    },
    /// An argument is out of its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Another process holds the run folder's `run.lock`.
    #[error(
        "run folder {path} is in use by another {what} process (run.lock is held); wait for it or pick another folder"
    )]
    RunLocked {
        /// The run folder.
        path: PathBuf,
        /// The kind of run (`pre-training`, `fine-tuning`).
        what: &'static str,
    },
    /// The loss plot could not be drawn.
    #[error("plot {path}: {reason}")]
    Plot {
        /// The PNG file.
        path: PathBuf,
        /// The drawing backend's message.
        reason: String,
    },
}

/// `Result` with calico-train's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Wraps an `io::Error` with the operation and the file.
pub(crate) fn io_err<'a>(
    op: &'static str,
    path: &'a std::path::Path,
) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}
