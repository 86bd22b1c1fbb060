//! The one error type of calico-train.

use std::path::PathBuf;

/// Everything that can go wrong while running, saving or resuming a training run.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file of the run folder could not be read or written.
    #[error(transparent)]
    Io(#[from] calico_io::Error),
    /// A TensorBoard event file could not be written or read.
    #[error(transparent)]
    Events(#[from] calico_tensorboard::Error),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A collective of the data-parallel group failed.
    #[error(transparent)]
    Dist(#[from] calico_dist::Error),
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
    /// The loss (or the gradient norm) became NaN or infinite: the run stops before any weight changes, and
    /// the last good checkpoint (never a NaN one) is kept for a resume.
    #[error(
        "{} loss is not finite ({value}) at step {step}; the run stopped and kept the last good checkpoint ({})",
        phase.as_deref().unwrap_or("training"),
        checkpoint.as_deref().map_or_else(|| "none written yet".to_string(), |p| p.display().to_string())
    )]
    NonFiniteLoss {
        /// The phase (a pre-training stage such as `prc`, or a fine-tune task such as `det`), once known.
        phase: Option<String>,
        /// The optimizer step (0-based) at which it happened.
        step: u64,
        /// The offending value.
        value: f64,
        /// The last good checkpoint, if one was written.
        checkpoint: Option<PathBuf>,
    },
    /// The run folder already holds a run and the caller did not ask to resume it.
    #[error("run folder {path}: already holds a run; resume it or pick a new folder")]
    RunExists {
        /// The run folder.
        path: PathBuf,
    },
    /// The folder asked to hold a new run holds something else (no `config.toml`, other files): it is never
    /// written into, so a mistyped `--run` cannot scatter a run among a dataset's tables.
    #[error(
        "run folder {path}: not a calico run (it holds `{entry}` and no {marker}); pick an empty or new folder"
    )]
    NotARun {
        /// The folder.
        path: PathBuf,
        /// One of the entries it holds.
        entry: String,
        /// The file a folder of this kind of run always holds (`config.toml`, a table's `table.toml`).
        marker: &'static str,
    },
    /// An entry of a run folder is a symbolic link: a run never writes through one out of its folder.
    #[error("run folder {path}: `{entry}` is a symbolic link; a run folder holds only its own files")]
    SymlinkInRun {
        /// The folder.
        path: PathBuf,
        /// The link's name.
        entry: String,
    },
    /// The config stored in a run folder is not the config the run is resumed with.
    #[error("run folder {path}: config.toml differs from the config to resume with")]
    ConfigDiffers {
        /// The run folder.
        path: PathBuf,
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
