//! The one error type of calico-geometry.

/// Everything that can go wrong in calico-geometry.
///
/// Every variant carries the offending values, so a message names the fault without a debugger.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A BEV grid whose ranges or cell size do not describe a whole number of cells.
    #[error("invalid bev grid x_range_m {x_range_m:?} y_range_m {y_range_m:?} cell_m {cell_m}: {reason}")]
    InvalidGrid {
        /// The requested x range in metres.
        x_range_m: [f32; 2],
        /// The requested y range in metres.
        y_range_m: [f32; 2],
        /// The requested cell size in metres.
        cell_m: f32,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A configuration field is outside its documented range.
    #[error("invalid config field {field} = {value}: {reason}")]
    InvalidConfig {
        /// The field name (for example `scale_range[0]`).
        field: &'static str,
        /// The offending value.
        value: f64,
        /// What the field must satisfy.
        reason: &'static str,
    },
    /// A flat point buffer whose stride or length does not fit.
    #[error("point buffer of {len} floats does not hold whole points of stride {stride} (need stride >= 3)")]
    PointStride {
        /// The number of floats in the buffer.
        len: usize,
        /// The requested stride (floats per point).
        stride: usize,
    },
    /// A 4x4 matrix that is not a rigid transform (orthonormal rotation, last row `0 0 0 1`).
    #[error("matrix is not a rigid transform: {reason} (deviation {deviation:e})")]
    NotRigid {
        /// Which check failed.
        reason: &'static str,
        /// How far from the expected value it was.
        deviation: f64,
    },
    /// A quaternion that cannot be normalised (zero or non-finite).
    #[error("quaternion [w, x, y, z] = {wxyz:?} cannot be normalised")]
    BadQuaternion {
        /// The quaternion as given, in nuScenes order.
        wxyz: [f64; 4],
    },
    /// A camera calibration that cannot project (non-positive focal length, zero image size, ...).
    #[error("invalid camera {what}: {value}")]
    InvalidCamera {
        /// Which quantity is invalid.
        what: &'static str,
        /// The offending value.
        value: f64,
    },
    /// A matrix that should be invertible is singular.
    #[error("{what} is singular")]
    Singular {
        /// Which matrix.
        what: &'static str,
    },
}

/// `Result` with calico-geometry's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
