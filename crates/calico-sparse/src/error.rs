//! The one error type of calico-sparse.

/// Everything that can go wrong in calico-sparse.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A sparse tensor was built from sites that do not fit its grid or batch.
    #[error(
        "site {row} at (batch, d0, d1, d2) = {coord:?} lies outside batch size {batch_size} and grid {shape:?}"
    )]
    SiteOutOfRange {
        /// The row of the site.
        row: usize,
        /// Its `(batch, d0, d1, d2)` coordinates.
        coord: [i32; 4],
        /// The spatial shape `[d0, d1, d2]`.
        shape: [usize; 3],
        /// The batch size.
        batch_size: usize,
    },
    /// Two rows of a sparse tensor hold the same site.
    #[error("rows {first} and {second} hold the same site {coord:?}")]
    DuplicateSite {
        /// The first row with the site.
        first: usize,
        /// The other row.
        second: usize,
        /// The `(batch, d0, d1, d2)` coordinates.
        coord: [i32; 4],
    },
    /// The grid is too large to index (`batch · d0 · d1 · d2` must fit in 63 bits, rows in 32).
    #[error("grid {shape:?} x batch {batch_size} with {rows} rows is too large to index")]
    GridTooLarge {
        /// The spatial shape.
        shape: [usize; 3],
        /// The batch size.
        batch_size: usize,
        /// The number of rows.
        rows: usize,
    },
    /// A convolution's geometry is not usable (zero kernel or stride, even submanifold kernel, empty output).
    #[error("convolution geometry: {0}")]
    Geometry(String),
    /// Features, weights or bias do not fit the sites or the layer.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// An index key was used for a rulebook it cannot serve.
    #[error("index key `{key}`: {reason}")]
    IndexKey {
        /// The key.
        key: String,
        /// Why it cannot be used.
        reason: String,
    },
    /// A tensor operation failed inside candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// `Result` with calico-sparse's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
