//! The one error type of calico-data.

use std::path::PathBuf;

/// Everything that can go wrong in calico-data.
///
/// Every variant that concerns a file carries its path, and every variant that concerns a table record names the
/// table, the field and the token, so that a message alone locates the fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or configuration value is out of its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A file could not be opened, read, written or renamed.
    #[error("io error on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON file does not parse into the expected typed records.
    #[error("cannot parse json {path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error (with line and column).
        source: serde_json::Error,
    },
    /// A table file of the dataset is missing.
    #[error("missing nuscenes table {table} (expected file {path})")]
    MissingTable {
        /// The table name (`sample_data`, ...).
        table: &'static str,
        /// The path that was looked for.
        path: PathBuf,
    },
    /// Two records of one table share a token.
    #[error("duplicate token {token} in table {table}")]
    DuplicateToken {
        /// The table.
        table: &'static str,
        /// The repeated token.
        token: String,
    },
    /// A foreign key names a record that does not exist.
    #[error("dangling token: {table}.{field} = {token:?} names no record of table {target}")]
    DanglingToken {
        /// The table holding the foreign key.
        table: &'static str,
        /// The foreign-key field.
        field: &'static str,
        /// The token that was not found.
        token: String,
        /// The table the key should point into.
        target: &'static str,
    },
    /// A record is structurally wrong (bad intrinsic matrix, broken chain, ...).
    #[error("bad record {table} {token}: {reason}")]
    BadRecord {
        /// The table.
        table: &'static str,
        /// The record's token.
        token: String,
        /// What is wrong.
        reason: String,
    },
    /// A token requested by the caller is not in the dataset.
    #[error("unknown {table} token {token:?}")]
    UnknownToken {
        /// The table searched.
        table: &'static str,
        /// The token.
        token: String,
    },
    /// A `.pcd.bin` file whose length is not a whole number of 5-float points.
    #[error(
        "bad lidar file {path}: length {len_bytes} bytes is not a multiple of 20 (5 little-endian f32 per point)"
    )]
    BadPointFile {
        /// The file.
        path: PathBuf,
        /// Its length.
        len_bytes: u64,
    },
    /// A `filename` field that is absolute or climbs out of the dataset root.
    #[error("filename {filename:?} of {table} {token} escapes the dataset root {root}")]
    PathEscapesRoot {
        /// The table holding the filename.
        table: &'static str,
        /// The record's token.
        token: String,
        /// The offending filename.
        filename: String,
        /// The dataset root.
        root: PathBuf,
    },
    /// A dataset file whose path stays inside the root as written but resolves (through a symbolic link) to a
    /// place outside it.
    #[error("{row}: {path} resolves to {resolved}, outside the dataset root {root}")]
    LinkEscapesRoot {
        /// What named the file: `sample_data <token> filename "<filename>"`, `tfrecord file`, ...
        row: String,
        /// The path as joined onto the root.
        path: PathBuf,
        /// Where it resolves to.
        resolved: PathBuf,
        /// The dataset root (resolved).
        root: PathBuf,
    },
    /// A file (or a size read from one) beyond its documented limit ([`crate::limits`]).
    #[error("{path}: {what} of {size_bytes} bytes is over the limit of {max_bytes} bytes")]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// What is too large (`table`, `.pcd.bin`, ...).
        what: &'static str,
        /// Its size.
        size_bytes: u64,
        /// The limit.
        max_bytes: u64,
    },
    /// A camera image that does not decode.
    #[error("cannot decode image {path}: {source}")]
    ImageDecode {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// A split name that is neither official nor in `splits.json`.
    #[error("unknown split {name:?} for version {version} (not official and not in {path})")]
    UnknownSplit {
        /// The split name.
        name: String,
        /// The dataset version.
        version: String,
        /// The custom split file that was consulted.
        path: PathBuf,
    },
    /// An official split used with the wrong dataset version (devkit rule: `mini_*` needs `*mini`, ...).
    #[error("split {name} needs a version ending in {needs:?}, got {version}")]
    SplitVersionMismatch {
        /// The split name.
        name: String,
        /// The suffix the version must have.
        needs: &'static str,
        /// The dataset version.
        version: String,
    },
    /// A sample lacks a keyframe for a sensor channel.
    #[error("sample {sample_token} has no keyframe sample_data for channel {channel}")]
    MissingChannel {
        /// The sample.
        sample_token: String,
        /// The channel.
        channel: String,
    },
    /// Index past the end of a dataset.
    #[error("index {index} out of range for a dataset of {len} samples")]
    IndexOutOfRange {
        /// The index asked for.
        index: usize,
        /// The dataset length.
        len: usize,
    },
    /// A file whose content is malformed in a way no other variant describes (used by the Waymo reader too).
    #[error("bad file {path}: {reason}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A map expansion file that cannot be used.
    #[error("bad map expansion {path}: {reason}")]
    BadMap {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A TFRecord framing fault (truncation, CRC mismatch, absurd length) at a record's byte offset.
    #[error("bad tfrecord {path} at byte {offset}: {fault}")]
    TfRecord {
        /// The file.
        path: PathBuf,
        /// Byte offset of the record header.
        offset: u64,
        /// What is wrong.
        fault: crate::waymo::RecordFault,
    },
    /// A Waymo record that does not decode into a usable `Frame`.
    #[error("bad waymo frame in {path} (record at byte {offset}): {reason}")]
    BadFrame {
        /// The file.
        path: PathBuf,
        /// Byte offset of the record header.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
}

impl Error {
    /// Wraps an io error with its path.
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

/// `Result` with calico-data's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
