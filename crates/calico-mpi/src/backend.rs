//! calico-dist's [`Collective`] over rsmpi's world communicator.

use std::sync::{Arc, Mutex, MutexGuard};

use calico_dist::{Collective, Group};
use mpi::collective::SystemOperation;
use mpi::topology::SimpleCommunicator;
use mpi::traits::{Communicator, CommunicatorCollectives, Root};

use crate::{Error, Launch};

pub(crate) use mpi::environment::Universe;

/// The world communicator. MPI is initialised with `MPI_THREAD_SERIALIZED` and every call holds the mutex, so
/// calls never overlap whichever thread makes them.
struct World {
    comm: Mutex<SimpleCommunicator>,
    rank: usize,
    size: usize,
}

// SAFETY: the communicator is a handle that MPI allows any thread to use as long as calls do not overlap
// (MPI_THREAD_SERIALIZED, checked at initialisation); the mutex serialises every call.
unsafe impl Send for World {}
// SAFETY: as above: shared references only reach the communicator through the mutex.
unsafe impl Sync for World {}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MPI world, rank {} of {}", self.rank, self.size)
    }
}

impl World {
    fn comm(&self) -> calico_dist::Result<MutexGuard<'_, SimpleCommunicator>> {
        self.comm.lock().map_err(|_| calico_dist::Error::Collective {
            op: "mpi",
            reason: "the communicator's lock was poisoned by a panic".into(),
        })
    }
}

impl Collective for World {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.size
    }
    fn backend(&self) -> &'static str {
        "mpi"
    }
    fn all_reduce_sum(&self, buf: &mut [f32]) -> calico_dist::Result<()> {
        let send = buf.to_vec();
        self.comm()?
            .all_reduce_into(&send[..], buf, SystemOperation::sum());
        Ok(())
    }
    fn all_reduce_sum_f64(&self, buf: &mut [f64]) -> calico_dist::Result<()> {
        let send = buf.to_vec();
        self.comm()?
            .all_reduce_into(&send[..], buf, SystemOperation::sum());
        Ok(())
    }
    fn broadcast(&self, buf: &mut [u8], root: usize) -> calico_dist::Result<()> {
        if root >= self.size {
            return Err(calico_dist::Error::Collective {
                op: "broadcast",
                reason: format!("root {root} is not a rank of a world of {}", self.size),
            });
        }
        self.comm()?.process_at_rank(root as i32).broadcast_into(buf);
        Ok(())
    }
    fn barrier(&self) -> calico_dist::Result<()> {
        self.comm()?.barrier();
        Ok(())
    }
    fn abort(&self, code: i32) -> ! {
        match self.comm.lock() {
            Ok(c) => c.abort(code),
            Err(poisoned) => poisoned.into_inner().abort(code),
        }
    }
}

/// Initialises MPI and checks that its world is the launcher's.
pub(crate) fn init(launch: &Launch) -> Result<(Group, Universe), Error> {
    let (universe, threading) = mpi::initialize_with_threading(mpi::Threading::Serialized)
        .ok_or_else(|| Error::Init("MPI was initialised already".into()))?;
    if threading < mpi::Threading::Serialized {
        return Err(Error::Init(format!(
            "the MPI library provides {threading:?} threading, calico needs Serialized"
        )));
    }
    let comm = universe.world();
    let (rank, size) = (comm.rank() as usize, comm.size() as usize);
    if (rank, size) != (launch.rank, launch.world_size) {
        return Err(Error::Init(format!(
            "MPI's world is rank {rank} of {size}, {} said rank {} of {}",
            launch.launcher, launch.rank, launch.world_size
        )));
    }
    let world = World {
        comm: Mutex::new(comm),
        rank,
        size,
    };
    Ok((Group::new(Arc::new(world)), universe))
}
