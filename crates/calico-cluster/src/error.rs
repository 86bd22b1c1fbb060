//! The one error type of calico-cluster.

/// Everything that can go wrong in calico-cluster.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or configuration value is out of its documented range.
    #[error("invalid argument {name}: {reason}")]
    InvalidArgument {
        /// The argument or configuration field.
        name: &'static str,
        /// Why the value was rejected.
        reason: String,
    },
    /// A point has a NaN or infinite coordinate.
    #[error("point {index} has a non-finite coordinate {value}")]
    NonFinitePoint {
        /// Index of the point in the input.
        index: usize,
        /// The offending coordinate.
        value: f32,
    },
    /// A flat float buffer does not hold a whole number of points.
    #[error("buffer of {len} floats is not a multiple of the stride {stride}")]
    RaggedBuffer {
        /// Number of floats in the buffer.
        len: usize,
        /// Floats per point.
        stride: usize,
    },
    /// More points than the 31-bit point indices allow.
    #[error("too many points: {n} (at most {max})")]
    TooManyPoints {
        /// Number of points given.
        n: usize,
        /// The largest supported number of points.
        max: usize,
    },
    /// The grid of eps-cells over the bounding box has too many cells to be indexed by a 64-bit key.
    #[error("the point extent {extent_m:?} m is too large for eps {eps_m} m (grid keys overflow)")]
    ExtentTooLarge {
        /// Extent of the bounding box, per axis.
        extent_m: Vec<f64>,
        /// The DBSCAN radius.
        eps_m: f64,
    },
}

/// `Result` with calico-cluster's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub(crate) fn invalid(name: &'static str, reason: impl Into<String>) -> Self {
        Error::InvalidArgument {
            name,
            reason: reason.into(),
        }
    }
}
