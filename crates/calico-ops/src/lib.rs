//! Which implementation of calico's tensor ops runs: the fused CPU kernels (custom ops with their own
//! backward) or the device-generic path built from candle operations that have a kernel and a backward on
//! every device.
//!
//! # Overview
//! - [`OpsMode`]: `Fused` (the default) or `Generic`.
//! - [`ops_mode`]: the mode in force on this thread: a [`with_ops_mode`] override, else the process-wide
//!   default read once from the environment variable `CALICO_OPS` (`fused` or `generic`).
//! - [`use_fused`]: whether an op on a tensor takes its fused CPU kernel (the mode is `Fused` and the tensor
//!   lives on the CPU); every other case takes the generic path.
//! - [`OpsMode::from_env`]: parses `CALICO_OPS` and reports a bad value, so a program can refuse it up front.
//! - `testing` (cargo feature `testing`, for dev-dependencies): `testing::compare_modes` runs a computation
//!   in both modes and compares its loss and the gradient of every variable.
//! - Cargo features `cuda`, `cudnn`, `nccl`: candle's backends, passed on by the model, loss and training crates
//!   up to xtask.
//!
//! A key design decision: a GPU runs exactly the path that `CALICO_OPS=generic` runs on the CPU. So the
//! generic twin of every fused op is tested against it on the CPU (losses and every gradient), and a CUDA
//! run trains the same network as a CPU run without a GPU in CI. The mode is read where an op dispatches, on
//! the calling thread, so a test may run both paths side by side in one process with [`with_ops_mode`].
//!
//! # Example
//! ```
//! use calico_ops::{OpsMode, ops_mode, with_ops_mode};
//! let inside = with_ops_mode(OpsMode::Generic, ops_mode);
//! assert_eq!(inside, OpsMode::Generic);
//! assert_eq!("generic".parse::<OpsMode>().unwrap(), OpsMode::Generic);
//! assert!("fast".parse::<OpsMode>().is_err());
//! ```
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

use std::cell::Cell;
use std::str::FromStr;
use std::sync::OnceLock;

use candle_core::Tensor;

mod error;
#[cfg(feature = "testing")]
pub mod testing;

pub use error::{Error, Result};

/// The environment variable that sets the process-wide [`OpsMode`].
pub const OPS_ENV: &str = "CALICO_OPS";

/// Which implementation of an op runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum OpsMode {
    /// Fused CPU kernels where the tensor is on the CPU (the default); the generic path elsewhere.
    #[default]
    Fused,
    /// The device-generic path everywhere (what a GPU runs).
    Generic,
}

impl OpsMode {
    /// The name `CALICO_OPS` takes.
    pub fn name(self) -> &'static str {
        match self {
            OpsMode::Fused => "fused",
            OpsMode::Generic => "generic",
        }
    }

    /// The mode `CALICO_OPS` asks for (`Fused` when it is unset or empty).
    pub fn from_env() -> Result<OpsMode> {
        match std::env::var(OPS_ENV) {
            Ok(v) if !v.is_empty() => v.parse(),
            _ => Ok(OpsMode::Fused),
        }
    }
}

impl FromStr for OpsMode {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "fused" => Ok(OpsMode::Fused),
            "generic" => Ok(OpsMode::Generic),
            other => Err(Error::BadMode {
                value: other.to_string(),
            }),
        }
    }
}

impl std::fmt::Display for OpsMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

thread_local! {
    static OVERRIDE: Cell<Option<OpsMode>> = const { Cell::new(None) };
}

/// The process-wide default: `CALICO_OPS`, read once. A bad value counts as `Fused` here; programs call
/// [`OpsMode::from_env`] at start to refuse it with a clear message.
fn process_default() -> OpsMode {
    static DEFAULT: OnceLock<OpsMode> = OnceLock::new();
    *DEFAULT.get_or_init(|| OpsMode::from_env().unwrap_or_default())
}

/// The mode in force on this thread.
pub fn ops_mode() -> OpsMode {
    OVERRIDE.with(Cell::get).unwrap_or_else(process_default)
}

/// Runs `f` with `mode` in force on this thread (restored afterwards, also when `f` unwinds).
pub fn with_ops_mode<R>(mode: OpsMode, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<OpsMode>);
    impl Drop for Restore {
        fn drop(&mut self) {
            OVERRIDE.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(OVERRIDE.with(|c| c.replace(Some(mode))));
    f()
}

/// Whether an op on `x` takes its fused CPU kernel: the mode is `Fused` and `x` is on the CPU. Ops add
/// their own dtype and layout conditions.
pub fn use_fused(x: &Tensor) -> bool {
    ops_mode() == OpsMode::Fused && x.device().is_cpu()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn an_override_holds_on_its_thread_only_and_is_restored() {
        let outside = ops_mode();
        with_ops_mode(OpsMode::Generic, || {
            assert_eq!(ops_mode(), OpsMode::Generic);
            let other = std::thread::spawn(ops_mode).join().unwrap();
            assert_eq!(other, outside);
            with_ops_mode(OpsMode::Fused, || assert_eq!(ops_mode(), OpsMode::Fused));
            assert_eq!(ops_mode(), OpsMode::Generic);
        });
        assert_eq!(ops_mode(), outside);
    }

    #[test]
    fn fused_kernels_run_only_on_the_cpu_in_fused_mode() {
        let x = Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(with_ops_mode(OpsMode::Fused, || use_fused(&x)));
        assert!(!with_ops_mode(OpsMode::Generic, || use_fused(&x)));
    }

    #[test]
    fn names_round_trip_and_bad_values_are_named() {
        for m in [OpsMode::Fused, OpsMode::Generic] {
            assert_eq!(m.name().parse::<OpsMode>().unwrap(), m);
        }
        let err = "GENERIC".parse::<OpsMode>().unwrap_err().to_string();
        assert_eq!(err, "CALICO_OPS=\"GENERIC\": expected `fused` or `generic`");
    }
}
