//! The one error type of calico-models.

/// Everything that can go wrong in calico-models.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or configuration value is out of its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A tensor operation failed inside candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A sparse convolution failed in calico-sparse.
    #[error(transparent)]
    Sparse(#[from] calico_sparse::Error),
    /// A grid, box or camera computation failed in calico-geometry.
    #[error(transparent)]
    Geometry(#[from] calico_geometry::Error),
    /// Reading or writing a weights file failed.
    #[error("weights file {path}: {source}")]
    Io {
        /// The file that could not be read or written.
        path: std::path::PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
}

/// `Result` with calico-models's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
