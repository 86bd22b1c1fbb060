//! The one error type of calico-images.

/// The one error type of calico-images.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The images of one batch do not agree, or an output buffer has the wrong size.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// An augmentation could not be drawn or inverted.
    #[error(transparent)]
    Geometry(#[from] calico_geometry::Error),
}

/// `Result` with calico-images's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
