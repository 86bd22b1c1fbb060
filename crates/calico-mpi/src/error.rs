//! The one error type of calico-mpi.

/// The one error type of calico-mpi.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A multi-process launch of a binary built without the `mpi` feature.
    #[error(
        "{launcher} started {world_size} processes, but this binary was built without MPI: build it with \
         `cargo build -p xtask --features mpi` (needs openmpi-bin, libopenmpi-dev and libclang-dev)"
    )]
    NotBuilt {
        /// Processes the launcher started.
        world_size: usize,
        /// The launcher.
        launcher: &'static str,
    },
    /// MPI could not be initialised, or reports a world that differs from the launcher's.
    #[error("MPI: {0}")]
    Init(String),
}
