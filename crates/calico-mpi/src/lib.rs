//! calico's MPI backend for data-parallel training: calico-dist's [`Collective`] over the system's MPI
//! (OpenMPI 4.1 on Debian) through rsmpi, so that `mpirun -n 4 xtask pretrain ...` and SLURM's `srun` launch
//! a data-parallel run with the engines clusters already have.
//!
//! # Overview
//! - [`Launch`] (calico-dist's, re-exported): what the environment says about the launch ([`Launch::detect`]: OpenMPI's
//!   `OMPI_COMM_WORLD_*`, PMI's `PMI_SIZE` / `PMI_RANK`, SLURM's `SLURM_NTASKS` / `SLURM_PROCID` /
//!   `SLURM_LOCALID`).
//! - [`init`]: under a launcher that starts more than one process, initialises MPI and returns the world's
//!   [`Group`] and the [`Session`] that finalises MPI when dropped; alone, the single-process group. A
//!   binary built without the cargo feature `mpi` refuses a multi-process launch with [`Error::NotBuilt`]
//!   instead of running N independent copies.
//!
//! A key design decision: MPI is called from the training thread only (`MPI_THREAD_FUNNELED` is all that is
//! asked for) and every collective is blocking and in program order on every rank; an error on one rank is
//! turned into `MPI_Abort` by the caller ([`Group::abort`]), so no rank waits forever for a peer that stopped.
//!
//! # Example
//! ```
//! use calico_mpi::Launch;
//! let launch = Launch::from_vars(|k| match k {
//!     "OMPI_COMM_WORLD_SIZE" => Some("4".to_string()),
//!     "OMPI_COMM_WORLD_RANK" => Some("2".to_string()),
//!     "OMPI_COMM_WORLD_LOCAL_RANK" => Some("0".to_string()),
//!     _ => None,
//! });
//! assert_eq!(launch, Launch { world_size: 4, rank: 2, local_rank: 0, launcher: "mpirun" });
//! assert_eq!(Launch::from_vars(|_| None).world_size, 1);
//! ```
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

pub use calico_dist::{Collective, Group, Launch};

#[cfg(feature = "mpi")]
mod backend;
mod error;

pub use error::Error;

/// Keeps MPI initialised while it lives (MPI is finalised when it drops).
pub struct Session {
    #[cfg(feature = "mpi")]
    _universe: Option<backend::Universe>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("calico_mpi::Session")
    }
}

/// The group this process trains in: under a launcher that started more than one process, MPI's world
/// (initialised here); otherwise one process. Keep the [`Session`] until training is done.
pub fn init() -> Result<(Group, Session, Launch), Error> {
    let launch = Launch::detect();
    if launch.world_size <= 1 {
        return Ok((
            Group::single(),
            Session {
                #[cfg(feature = "mpi")]
                _universe: None,
            },
            launch,
        ));
    }
    #[cfg(feature = "mpi")]
    {
        let (group, universe) = backend::init(&launch)?;
        Ok((
            group,
            Session {
                _universe: Some(universe),
            },
            launch,
        ))
    }
    #[cfg(not(feature = "mpi"))]
    Err(Error::NotBuilt {
        world_size: launch.world_size,
        launcher: launch.launcher,
    })
}
