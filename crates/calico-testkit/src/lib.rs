//! Test support: pinned Python virtualenvs under `target/py` for the opt-in oracle tests (created once), and
//! comparisons of training runs.
//!
//! # Overview
//! - [`PythonEnv`]: a named virtualenv (`<target>/py/<name>`) with pinned `pip` requirements, optional
//!   `--no-deps` packages and unzipped wheels; [`PythonEnv::python`] creates it on first use and returns
//!   its interpreter.
//! - [`python_tests_enabled`]: the `CALICO_PYTHON_TESTS=1` gate; when it is off it prints why the test was
//!   skipped.
//! - [`run`]: runs a command (an oracle script, a setup step) and turns a failure into an [`Error`] that holds
//!   the command line, the exit status and the end of its output.
//! - [`runs`]: what two training runs left on disk, compared ([`runs::checkpoint_weights`],
//!   [`runs::relative_weight_difference`], [`runs::files_under`]).
//! - [`alloc`]: [`alloc::CountingAllocator`] and [`alloc::peak_bytes_during`], for tests that assert a
//!   reader refuses an absurd size without allocating for it.
//! - [`fuzz`]: [`fuzz::replay_regressions`], which runs the inputs the fuzzer found (`fuzz/regressions/`)
//!   through a target's entry point, and [`fuzz::damaged_copies`] of genuine inputs.
//! - [`envs`]: the environments the tests share ([`envs::NUSCENES_DEVKIT`], [`envs::WAYMO_PROTOS`],
//!   [`envs::WAYMO_METRICS`], [`envs::SPCONV`], [`envs::TORCHVISION`]).
//!
//! A key design decision: an environment is reused only while its manifest (the list of what it installs) is
//! the one in the marker file it wrote when it was finished, so changing a pin re-runs the setup instead of
//! testing against stale packages, and an interrupted setup is finished on the next run. Setup holds a lock
//! file beside the folder, so test threads and test binaries that share an environment wait for each other.
//! This crate is a dev-dependency only (`publish = false`): no library links it.
//!
//! # Example
//! ```
//! use calico_testkit::{PythonEnv, python_tests_enabled};
//! const DEVKIT: PythonEnv = PythonEnv::new("devkit", &["nuscenes-devkit==1.2.0"]);
//! assert!(DEVKIT.dir().ends_with("py/devkit"));
//! if python_tests_enabled("run the example") {
//!     // DEVKIT.python()? would create the virtualenv here and return its interpreter.
//! }
//! ```
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

pub mod alloc;
pub mod envs;
mod error;
pub mod fuzz;
mod python;
pub mod runs;

pub use error::{Error, Result};
pub use python::{ENABLE_VAR, PythonEnv, python_tests_enabled, run, target_dir};
