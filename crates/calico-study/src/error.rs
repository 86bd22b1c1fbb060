//! The one error type of calico-study.

use std::path::PathBuf;

/// Everything that can stop a study.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or a combination of settings is out of range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A study folder (or one of its runs) cannot be used as asked.
    #[error("study folder {path}: {reason}")]
    Run {
        /// The folder or file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A plan or report file could not be parsed or written (TOML, JSON).
    #[error("bad report {path}: {reason}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        reason: String,
    },
    /// A file or folder could not be read or written.
    #[error(transparent)]
    Io(#[from] calico_io::Error),
    /// A run folder, config or plot (calico-train).
    #[error(transparent)]
    Train(#[from] calico_train::Error),
    /// A pre-training run.
    #[error(transparent)]
    Pretrain(#[from] calico_pretrain::Error),
    /// A fine-tune or its evaluation.
    #[error(transparent)]
    Finetune(#[from] calico_finetune::Error),
    /// An attack or a corruption sweep.
    #[error(transparent)]
    Robust(#[from] calico_robust::Error),
    /// Generating a world.
    #[error(transparent)]
    Sim(#[from] calico_sim::Error),
}

/// `Result` with calico-study's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
