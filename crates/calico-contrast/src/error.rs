//! The one error type of calico-contrast.

/// Everything that can go wrong in calico-contrast.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or configuration value is out of its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Two inputs that must agree in length or shape do not.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    ShapeMismatch {
        /// Which input.
        what: &'static str,
        /// The expected shape or length.
        expected: String,
        /// The shape or length found.
        got: String,
    },
    /// Two tensors that must share a dtype do not.
    #[error("dtype mismatch in {what}: expected {expected:?}, got {got:?}")]
    DTypeMismatch {
        /// Which input.
        what: &'static str,
        /// The dtype of the reference input.
        expected: candle_core::DType,
        /// The dtype found.
        got: candle_core::DType,
    },
    /// A candle operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A layer of calico-models failed (the head's BatchNorm).
    #[error(transparent)]
    Models(#[from] calico_models::Error),
}

/// `Result` with calico-contrast's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
