//! The one error type of calico-sim.

use std::path::PathBuf;

/// Everything that can go wrong in calico-sim.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or configuration value is out of its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Writing the dataset failed (tables, atomic blob writes).
    #[error(transparent)]
    Data(#[from] calico_data::Error),
    /// A file or folder could not be created or written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// An image could not be encoded.
    #[error("cannot encode image {path}: {reason}")]
    Encode {
        /// The image path.
        path: PathBuf,
        /// The encoder's message.
        reason: String,
    },
    /// A folder meant for a generated world is not empty but holds no such world.
    #[error("{path} is not empty but holds {what}; remove it or point the dataset root elsewhere")]
    NotAWorld {
        /// The folder.
        path: PathBuf,
        /// What it should have held.
        what: String,
    },
    /// A file or folder operation failed (calico-io names the operation and the path).
    #[error(transparent)]
    File(#[from] calico_io::Error),
    /// The world admits no ego route (a grid with a single node).
    #[error("no ego route in the world of {location}")]
    NoRoute {
        /// Location name.
        location: &'static str,
    },
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

/// `Result` with calico-sim's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
