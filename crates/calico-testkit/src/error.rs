//! The one error type of calico-testkit.

use std::path::PathBuf;

/// Everything that can stop a Python test environment from being set up.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder of the environment could not be read or written.
    #[error(transparent)]
    Io(#[from] calico_io::Error),
    /// A command (`python3 -m venv`, `pip install`, an oracle script) could not start or failed.
    #[error("`{command}` failed: {reason}")]
    Command {
        /// The command line (it names the interpreter, so the virtualenv).
        command: String,
        /// The exit status and the end of its output, or why it could not start.
        reason: String,
    },
    /// A checkpoint cannot be read, or does not match the one it is compared with.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A requirement cannot be used as asked (an unzipped wheel must be pinned `name==version`).
    #[error("requirement `{requirement}` of {venv}: {reason}")]
    Requirement {
        /// The virtualenv folder.
        venv: PathBuf,
        /// The requirement as given.
        requirement: String,
        /// What is wrong.
        reason: String,
    },
}

/// `Result` with calico-testkit's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
