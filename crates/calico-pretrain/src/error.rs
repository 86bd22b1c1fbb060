//! The one error type of calico-pretrain.

use std::path::{Path, PathBuf};

/// Everything that can stop a pre-training run.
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
    /// A run folder cannot be started or resumed as asked.
    #[error("run folder {path}: {reason}")]
    Run {
        /// The run (or stage) folder.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A pooled region-id file is malformed or does not match its keyframe.
    #[error("region cache {path}: {reason}")]
    RegionCache {
        /// The `.i32` file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The loss (or the gradient norm) became NaN or infinite; the run stops and the last good checkpoint stays.
    #[error(
        "{stage} loss is not finite ({value}) at step {step}; the run stopped and kept the last good checkpoint ({})",
        checkpoint.as_deref().map_or_else(|| "none written yet".to_string(), |p| p.display().to_string())
    )]
    NonFiniteLoss {
        /// The stage folder name (`prc`, `rad`, ...).
        stage: String,
        /// The optimizer step (0-based) at which it happened.
        step: u64,
        /// The offending value.
        value: f64,
        /// The last good checkpoint, if one was written.
        checkpoint: Option<PathBuf>,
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
    /// A loss, sampler or projection head.
    #[error(transparent)]
    Contrast(#[from] calico_contrast::Error),
    /// Reading the dataset.
    #[error(transparent)]
    Data(#[from] calico_data::Error),
    /// Semantic pooling.
    #[error(transparent)]
    Cluster(#[from] calico_cluster::Error),
    /// Writing the synthetic world.
    #[error(transparent)]
    Sim(#[from] calico_sim::Error),
    /// Augmentations and frames.
    #[error(transparent)]
    Geometry(#[from] calico_geometry::Error),
}

/// `Result` with calico-pretrain's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Wraps an `io::Error` with the operation and the file.
pub(crate) fn io_err<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}
