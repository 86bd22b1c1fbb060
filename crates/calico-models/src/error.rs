//! The one error type of calico-models.

/// Everything that can go wrong in calico-models.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument or configuration value is out of its documented range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A tensor does not have the shape an operation needs.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    ShapeMismatch {
        /// Which tensor.
        what: &'static str,
        /// The expected shape (dimensions, or a pattern such as `(b, 3, h, w)`).
        expected: String,
        /// The shape found.
        got: String,
    },
    /// A list (of inputs, indices, boxes …) does not have the length an operation needs.
    #[error("length mismatch in {what}: expected {expected}, got {got}")]
    LengthMismatch {
        /// Which list.
        what: &'static str,
        /// The expected length.
        expected: usize,
        /// The length found.
        got: usize,
    },
    /// An input or output that the call needs is absent.
    #[error("missing {what}")]
    MissingInput {
        /// What is missing.
        what: &'static str,
    },
    /// A lock around shared state was poisoned by a panic on another thread.
    #[error("{what}: lock poisoned")]
    Poisoned {
        /// Which state.
        what: &'static str,
    },
    /// A tensor operation failed inside candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A collective of a data-parallel group failed (SyncBN).
    #[error(transparent)]
    Dist(#[from] calico_dist::Error),
    /// A sparse convolution failed in calico-sparse.
    #[error(transparent)]
    Sparse(#[from] calico_sparse::Error),
    /// A grid, box or camera computation failed in calico-geometry.
    #[error(transparent)]
    Geometry(#[from] calico_geometry::Error),
    /// Reading or writing a weights file failed.
    #[error("weights file {path}: {source}")]
    Io {
        /// The file that could not be read or written.
        path: std::path::PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
    /// A backbone weights file (`camera.backbone_init`) does not read as safetensors.
    #[error("backbone weights {path}: {reason}")]
    BackboneFile {
        /// The file.
        path: std::path::PathBuf,
        /// What the safetensors reader said.
        reason: String,
    },
    /// A backbone weights file has no known layout, or one that does not fit the configured backbone.
    #[error("backbone weights {path}: {reason}")]
    BackboneSource {
        /// The file.
        path: std::path::PathBuf,
        /// Which keys or which layout.
        reason: String,
    },
    /// Tensors of a backbone weights file do not have the shapes of the variables they map to.
    #[error("backbone weights {path}: shapes differ (file vs model): {}", crate::camera::import::mismatch_list(.mismatches))]
    BackboneShapes {
        /// The file.
        path: std::path::PathBuf,
        /// Every mismatch.
        mismatches: Vec<crate::camera::ShapeMismatch>,
    },
    /// A backbone weights file has keys calico has no variable for, or lacks variables calico has, and
    /// `unmatched = "refuse"`.
    #[error(
        "backbone weights {path} ({layout:?} layout): {} unexpected keys [{}], {} missing variables [{}] \
         (set camera.backbone_init.unmatched = \"ignore\" to load the rest)",
        .unexpected.len(),
        crate::camera::import::name_list(.unexpected),
        .missing.len(),
        crate::camera::import::name_list(.missing)
    )]
    BackboneUnmatched {
        /// The file.
        path: std::path::PathBuf,
        /// Its detected layout.
        layout: crate::camera::WeightSource,
        /// Source keys without a calico variable.
        unexpected: Vec<String>,
        /// Calico variables (under the backbone prefix) without a source key.
        missing: Vec<String>,
    },
}

impl Error {
    /// A [`Error::ShapeMismatch`] from the expected and found dimensions.
    pub(crate) fn shape(what: &'static str, expected: impl std::fmt::Debug, got: &[usize]) -> Self {
        Error::ShapeMismatch {
            what,
            expected: format!("{expected:?}"),
            got: format!("{got:?}"),
        }
    }
}

/// `Result` with calico-models's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
