//! The one error type of calico-finetune.

use std::path::{Path, PathBuf};

/// Everything that can stop a fine-tuning run, its evaluation or the label-efficiency table.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be read or written.
    #[error("{op} failed for {path}: {source}")]
    Io {
        /// What was being done (`read`, `write`, `create folder`, ...).
        op: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An argument or a combination of settings is out of range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A run folder cannot be started, resumed or opened as asked.
    #[error("run folder {path}: {reason}")]
    Run {
        /// The run folder.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The pre-training run named by `init` does not fit the fine-tune model.
    #[error("pre-trained init {path}: {reason}")]
    Init {
        /// The pre-training run folder or checkpoint.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The loss (or the gradient norm) became NaN or infinite; the run stops and the last good checkpoint stays.
    #[error("fine-tune loss is not finite ({value}) at step {step}; the run stopped, last checkpoint kept")]
    NonFiniteLoss {
        /// The optimizer step (0-based).
        step: u64,
        /// The offending value.
        value: f64,
    },
    /// A data-loading worker thread failed.
    #[error("data loader: {0}")]
    Loader(String),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Run folder, checkpoint, optimizer, plot, or a config file / `key=value` override (calico-train's
    /// shared TOML code names the file or the override).
    #[error(transparent)]
    Train(#[from] calico_train::Error),
    /// Model construction or forward pass.
    #[error(transparent)]
    Models(#[from] calico_models::Error),
    /// Dataset reading.
    #[error(transparent)]
    Data(#[from] calico_data::Error),
    /// Geometry (augmentations, grids).
    #[error(transparent)]
    Geometry(#[from] calico_geometry::Error),
    /// Metrics and the submission format.
    #[error(transparent)]
    Eval(#[from] calico_eval::Error),
    /// Pre-training (the table runs it; init reads its configs).
    #[error(transparent)]
    Pretrain(#[from] calico_pretrain::Error),
    /// The synthetic world generator.
    #[error(transparent)]
    Sim(#[from] calico_sim::Error),
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A closure that wraps an `std::io::Error` with the operation and the path.
pub(crate) fn io_err<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}
