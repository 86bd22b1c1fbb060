//! The one error type of calico-robust.

use std::path::PathBuf;

/// Everything that can go wrong while building a trace library, corrupting a sample or running a harness.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A severity outside the range the caller accepts (`0..=5` for a corruption, `1..=5` for the harness,
    /// which evaluates the clean data, severity 0, always).
    #[error("severity {severity} is out of range {min}..={max}{note}")]
    Severity {
        /// The severity asked for.
        severity: u8,
        /// The smallest severity accepted.
        min: u8,
        /// The largest severity.
        max: u8,
        /// Why the range is what it is (empty, or starting with `: `).
        note: &'static str,
    },
    /// A parameter is outside its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// No car trace could be taken from the ground truth.
    #[error("trace library is empty: {reason}")]
    NoTraces {
        /// Why (how many samples and boxes were looked at).
        reason: String,
    },
    /// The model under test failed.
    #[error("model {model}: {reason}")]
    Model {
        /// Which model.
        model: String,
        /// Its error message.
        reason: String,
    },
    /// Two reports that must describe the same experiment do not.
    #[error("reports do not match: {0}")]
    Mismatch(String),
    /// Fine-tuning a model for the robustness table failed.
    #[error(transparent)]
    Finetune(#[from] calico_finetune::Error),
    /// Evaluating detections failed.
    #[error(transparent)]
    Eval(#[from] calico_eval::Error),
    /// Reading a dataset failed.
    #[error(transparent)]
    Data(#[from] calico_data::Error),
    /// A file could not be read or written (calico-io names the operation and the path).
    #[error(transparent)]
    Io(#[from] calico_io::Error),
    /// A report or plan file could not be parsed or written (JSON, TOML).
    #[error("bad report {path}: {reason}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        reason: String,
    },
    /// A plot could not be drawn.
    #[error("plot {path} failed: {reason}")]
    Plot {
        /// The PNG file.
        path: PathBuf,
        /// The backend's message.
        reason: String,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
