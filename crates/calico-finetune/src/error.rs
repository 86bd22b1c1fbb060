//! The one error type of calico-finetune.

use std::path::PathBuf;

/// Everything that can stop a fine-tuning run, its evaluation or the label-efficiency table.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be read or written (calico-io names the operation and the path).
    #[error(transparent)]
    Io(#[from] calico_io::Error),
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
    /// The camera image path.
    #[error(transparent)]
    Images(#[from] calico_images::Error),
    /// Metrics and the submission format.
    #[error(transparent)]
    Eval(#[from] calico_eval::Error),
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl calico_train::NamedFault for Error {
    fn train_error_mut(&mut self) -> Option<&mut calico_train::Error> {
        match self {
            Error::Train(e) => Some(e),
            _ => None,
        }
    }
}
