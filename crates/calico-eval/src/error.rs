//! The one error type of calico-eval.

use std::path::PathBuf;

/// Everything that can go wrong while reading results, loading ground truth or computing metrics.
///
/// Variants about a results file carry its path, and variants about one box name its sample token and its
/// position in that sample's list, so a message alone locates the fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument is out of its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A file could not be read or written.
    #[error("io error on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A results file is not valid JSON of the submission format (the message has line and column).
    #[error("cannot parse results {path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// One box of a results file (or of a submission about to be written) is invalid.
    #[error("bad box {index} of sample {sample_token} in {path}: {reason}")]
    BadBox {
        /// The results file.
        path: PathBuf,
        /// The key of the sample in `results`.
        sample_token: String,
        /// Position of the box in the sample's list.
        index: usize,
        /// What is wrong.
        reason: String,
    },
    /// The results file as a whole does not fit the split.
    #[error("results {path} do not fit split {split}: {reason}")]
    SplitMismatch {
        /// The results file.
        path: PathBuf,
        /// The split name.
        split: String,
        /// What is wrong (a missing or extra sample token, ...).
        reason: String,
    },
    /// A sample of the results file carries more boxes than the benchmark allows.
    #[error("sample {sample_token} in {path} has {count} boxes, at most {max} are allowed")]
    TooManyBoxes {
        /// The results file.
        path: PathBuf,
        /// The sample.
        sample_token: String,
        /// Boxes found.
        count: usize,
        /// The limit (500).
        max: usize,
    },
    /// A ground-truth annotation cannot be evaluated (the devkit asserts on it too).
    #[error("bad ground truth annotation {token}: {reason}")]
    BadGroundTruth {
        /// The sample_annotation token.
        token: String,
        /// What is wrong.
        reason: String,
    },
    /// A segmentation prediction and its target disagree in size.
    #[error("segmentation shape mismatch: {what} has {got} values, expected {expected}")]
    ShapeMismatch {
        /// Which buffer.
        what: &'static str,
        /// Values expected.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// The dataset could not be read.
    #[error(transparent)]
    Data(#[from] calico_data::Error),
}

/// `Result` with [`Error`] as the default error.
pub type Result<T, E = Error> = std::result::Result<T, E>;
