//! The one error type of calico-sim.

/// Everything that can go wrong in calico-sim.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or configuration value is out of its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
}

/// `Result` with calico-sim's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
