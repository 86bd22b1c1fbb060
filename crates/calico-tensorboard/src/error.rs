//! The one error type of calico-tensorboard.

use std::path::PathBuf;

/// Everything that can go wrong while writing or reading an event file.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An event file could not be created, written or read.
    #[error(transparent)]
    Io(#[from] calico_io::Error),
    /// The TFRecord framing of an event file is broken (a truncated record, a CRC that does not match).
    #[error("event file {path}: bad record at byte {offset}: {reason}")]
    BadRecord {
        /// The event file.
        path: PathBuf,
        /// Byte offset of the record.
        offset: u64,
        /// What is wrong with it.
        reason: String,
    },
    /// A record's data is not an `Event` proto.
    #[error("event file {path}: the record at byte {offset} is not an Event: {source}")]
    BadEvent {
        /// The event file.
        path: PathBuf,
        /// Byte offset of the record.
        offset: u64,
        /// The decoder's message.
        source: prost::DecodeError,
    },
    /// A picture given as PNG is not one (no PNG signature or no `IHDR` header).
    #[error("{path}: not a PNG picture ({reason})")]
    NotPng {
        /// The picture's file (`<memory>` for bytes).
        path: PathBuf,
        /// What is missing.
        reason: &'static str,
    },
}

/// `Result` with calico-tensorboard's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
