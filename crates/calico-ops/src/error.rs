//! The one error type of calico-ops.

use crate::OPS_ENV;

/// Everything that can go wrong in calico-ops.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// `CALICO_OPS` holds something other than `fused` or `generic`.
    #[error("{OPS_ENV}={value:?}: expected `fused` or `generic`")]
    BadMode {
        /// The value found.
        value: String,
    },
}

/// `Result` with calico-ops's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
