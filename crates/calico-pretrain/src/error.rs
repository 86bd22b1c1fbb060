//! The one error type of calico-pretrain.

use std::path::PathBuf;

/// Everything that can stop a pre-training run.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be read or written (calico-io names the operation and the path).
    #[error(transparent)]
    Io(#[from] calico_io::Error),
    /// An argument or a combination of settings is out of range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A pooled region-id file is malformed or does not match its keyframe, or the cache is reached through
    /// or holds a symbolic link.
    #[error("region cache {path}: {reason}")]
    RegionCache {
        /// The `.i32` file, or the link.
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
    /// A loss, sampler or projection head.
    #[error(transparent)]
    Contrast(#[from] calico_contrast::Error),
    /// Reading the dataset.
    #[error(transparent)]
    Data(#[from] calico_data::Error),
    /// Semantic pooling.
    #[error(transparent)]
    Cluster(#[from] calico_cluster::Error),
    /// The camera image path (augmentation, warp, batches).
    #[error(transparent)]
    Images(#[from] calico_images::Error),
    /// Augmentations and frames.
    #[error(transparent)]
    Geometry(#[from] calico_geometry::Error),
}

/// `Result` with calico-pretrain's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl calico_train::NamedFault for Error {
    fn train_error_mut(&mut self) -> Option<&mut calico_train::Error> {
        match self {
            Error::Train(e) => Some(e),
            _ => None,
        }
    }
}
