//! Data-parallel training for calico: one small collective interface, the process group a run trains in,
//! the share of a global batch each rank builds, and the differentiable all-reduce that synchronised batch
//! normalisation (SyncBN) is built on.
//!
//! # Overview
//! - [`Collective`]: all-reduce-sum of a flat `f32` / `f64` buffer, broadcast of bytes from a root, barrier,
//!   abort, rank and world size. Backends: [`Single`] (one process, zero cost, the default), MPI (crate
//!   `calico-mpi`, over OpenMPI through rsmpi; `cargo xtask` with `--features mpi`), and for tests
//!   `testing::ThreadGroup` (cargo feature `testing`: ranks as threads of one process, so that `cargo test`
//!   proves that N ranks compute what one does, with no launcher).
//! - [`Group`]: the group a run trains in (cheap to clone; [`Group::single`] by default): [`Group::shard`] is
//!   the rank's slice of a global batch, [`Group::is_writer`] says whether this rank writes the run folder
//!   (rank 0 only), [`Group::broadcast_f32`] / [`Group::all_reduce_f64`] the typed helpers.
//! - [`Launch`]: world size, rank and local rank as the launcher's environment gives them ([`Launch::detect`]).
//! - [`sync`]: the group that batch normalisation synchronises over on this thread ([`sync::install`]) and
//!   [`sync::all_reduce`], an all-reduce of a tensor whose backward all-reduces the gradient.
//!
//! A key design decision: a data-parallel step is the same computation as one process on the whole global
//! batch, not an approximation of it. Every rank builds the same global batch order from the seed and takes
//! its [`Group::shard`]; gradients are all-reduced in a fixed order (variables by name) and averaged; batch
//! statistics are those of the global batch, forward and backward. So N ranks × batch b equals one rank ×
//! batch N·b up to the order of floating-point sums.
//!
//! # Example
//! ```
//! use calico_dist::{Collective, Group, Single};
//! let group = Group::single();
//! assert_eq!((group.rank(), group.world_size(), group.backend()), (0, 1, "single"));
//! assert!(group.is_writer());
//! assert_eq!(group.shard(4)?, 0..4);
//! let mut buf = [1.5f32, -2.0];
//! Single.all_reduce_sum(&mut buf)?;
//! assert_eq!(buf, [1.5, -2.0], "a group of one reduces over itself");
//! # Ok::<(), calico_dist::Error>(())
//! ```
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod error;
mod launch;
pub mod sync;
#[cfg(any(test, feature = "testing"))]
pub mod testing;

use std::ops::Range;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

pub use error::{Error, Result};
pub use launch::Launch;

/// What every backend provides. Every rank of a group must call the same collectives in the same order
/// with buffers of the same length; a backend may report a mismatch as an error or abort.
pub trait Collective: Send + Sync + std::fmt::Debug {
    /// This process's rank, `0..world_size()`.
    fn rank(&self) -> usize;
    /// Ranks in the group.
    fn world_size(&self) -> usize;
    /// The backend's name (`single`, `mpi`, `threads`), for the run's first line.
    fn backend(&self) -> &'static str;
    /// Every rank's `buf` replaced by the element-wise sum over the ranks.
    fn all_reduce_sum(&self, buf: &mut [f32]) -> Result<()>;
    /// [`Collective::all_reduce_sum`] in `f64` (statistics, loss values).
    fn all_reduce_sum_f64(&self, buf: &mut [f64]) -> Result<()>;
    /// Every rank's `buf` replaced by rank `root`'s.
    fn broadcast(&self, buf: &mut [u8], root: usize) -> Result<()>;
    /// Returns once every rank has called it.
    fn barrier(&self) -> Result<()>;
    /// Stops every rank of the group (MPI: `MPI_Abort`), so that an error on one rank never leaves the others
    /// waiting in a collective.
    fn abort(&self, code: i32) -> !;
}

/// One process: every collective is the identity.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn backend(&self) -> &'static str {
        "single"
    }
    fn all_reduce_sum(&self, _buf: &mut [f32]) -> Result<()> {
        Ok(())
    }
    fn all_reduce_sum_f64(&self, _buf: &mut [f64]) -> Result<()> {
        Ok(())
    }
    fn broadcast(&self, _buf: &mut [u8], root: usize) -> Result<()> {
        match root {
            0 => Ok(()),
            _ => Err(Error::Collective {
                op: "broadcast",
                reason: format!("root {root} is not a rank of a group of one"),
            }),
        }
    }
    fn barrier(&self) -> Result<()> {
        Ok(())
    }
    fn abort(&self, code: i32) -> ! {
        std::process::exit(code)
    }
}

/// The process group a run trains in.
#[derive(Clone)]
pub struct Group {
    backend: Arc<dyn Collective>,
    /// Nanoseconds this rank has spent in collectives (shared by the clones).
    busy_ns: Arc<AtomicU64>,
}

impl std::fmt::Debug for Group {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Group({} rank {} of {})",
            self.backend(),
            self.rank(),
            self.world_size()
        )
    }
}

impl Default for Group {
    fn default() -> Self {
        Group::single()
    }
}

/// Groups are equal when they are the same rank of the same size on the same backend.
impl PartialEq for Group {
    fn eq(&self, other: &Self) -> bool {
        (self.rank(), self.world_size(), self.backend())
            == (other.rank(), other.world_size(), other.backend())
    }
}

impl Group {
    /// One process ([`Single`]).
    pub fn single() -> Self {
        Group::new(Arc::new(Single))
    }

    /// The group of a backend.
    pub fn new(backend: Arc<dyn Collective>) -> Self {
        Group {
            backend,
            busy_ns: Arc::new(AtomicU64::new(0)),
        }
    }

    /// The backend.
    pub fn collective(&self) -> &dyn Collective {
        self.backend.as_ref()
    }

    /// Seconds this rank has spent in the group's collectives so far (every clone of the group counts; waiting
    /// for the slowest rank is included): a trainer reads it before and after a step for the step's share.
    pub fn collective_s(&self) -> f64 {
        self.busy_ns.load(Ordering::Relaxed) as f64 * 1e-9
    }

    /// Runs one collective of the backend, counting its time.
    fn timed<T>(&self, op: impl FnOnce(&dyn Collective) -> T) -> T {
        let t = Instant::now();
        let out = op(self.backend.as_ref());
        let ns = u64::try_from(t.elapsed().as_nanos()).unwrap_or(u64::MAX);
        self.busy_ns.fetch_add(ns, Ordering::Relaxed);
        out
    }

    /// This process's rank.
    pub fn rank(&self) -> usize {
        self.backend.rank()
    }

    /// Ranks in the group.
    pub fn world_size(&self) -> usize {
        self.backend.world_size()
    }

    /// The backend's name.
    pub fn backend(&self) -> &'static str {
        self.backend.backend()
    }

    /// Whether the group is one process.
    pub fn is_single(&self) -> bool {
        self.world_size() == 1
    }

    /// Whether this rank writes the run folder (rank 0; the others write nothing).
    pub fn is_writer(&self) -> bool {
        self.rank() == 0
    }

    /// This rank's positions in a global batch of `global` keyframes: rank r of W takes
    /// `r·global/W .. (r+1)·global/W`. A batch that does not split equally is refused (equal shares keep the
    /// average of the ranks' mean losses equal to the mean over the global batch).
    pub fn shard(&self, global: usize) -> Result<Range<usize>> {
        let world = self.world_size();
        if global == 0 || !global.is_multiple_of(world) {
            return Err(Error::UnevenBatch { global, world });
        }
        let per = global / world;
        Ok(self.rank() * per..(self.rank() + 1) * per)
    }

    /// [`Collective::all_reduce_sum`].
    pub fn all_reduce_sum(&self, buf: &mut [f32]) -> Result<()> {
        if self.is_single() {
            return Ok(());
        }
        self.timed(|c| c.all_reduce_sum(buf))
    }

    /// [`Collective::all_reduce_sum_f64`].
    pub fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<()> {
        if self.is_single() {
            return Ok(());
        }
        self.timed(|c| c.all_reduce_sum_f64(buf))
    }

    /// The mean of `value` over the ranks.
    pub fn mean_f64(&self, value: f64) -> Result<f64> {
        let mut buf = [value];
        self.all_reduce_f64(&mut buf)?;
        Ok(buf[0] / self.world_size() as f64)
    }

    /// Rank `root`'s `buf` on every rank.
    pub fn broadcast_f32(&self, buf: &mut [f32], root: usize) -> Result<()> {
        if self.is_single() {
            return self.timed(|c| c.broadcast(&mut [], root));
        }
        let mut bytes: Vec<u8> = buf.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.timed(|c| c.broadcast(&mut bytes, root))?;
        for (v, b) in buf.iter_mut().zip(bytes.chunks_exact(4)) {
            *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        Ok(())
    }

    /// Rank `root`'s `value` on every rank.
    pub fn broadcast_u64(&self, value: u64, root: usize) -> Result<u64> {
        let mut bytes = value.to_le_bytes();
        self.timed(|c| c.broadcast(&mut bytes, root))?;
        Ok(u64::from_le_bytes(bytes))
    }

    /// [`Collective::barrier`].
    pub fn barrier(&self) -> Result<()> {
        self.timed(|c| c.barrier())
    }

    /// [`Collective::abort`].
    pub fn abort(&self, code: i32) -> ! {
        self.backend.abort(code)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::ThreadGroup;

    #[test]
    fn time_in_collectives_is_counted_by_every_clone() {
        let waited = ThreadGroup::run(2, |g| -> Result<_> {
            let clone = g.clone();
            if g.rank() == 1 {
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            clone.barrier()?;
            Ok(g.collective_s())
        })
        .unwrap();
        assert!(waited[0] >= 0.04, "rank 0 waited {} s for rank 1", waited[0]);
        assert_eq!(Group::single().collective_s(), 0.0);
    }

    #[test]
    fn shards_cover_the_global_batch_in_rank_order() {
        let shards = ThreadGroup::run(3, |g| -> Result<_> { g.shard(6) }).unwrap();
        assert_eq!(shards, vec![0..2, 2..4, 4..6]);
        let uneven = ThreadGroup::run(2, |g| -> Result<_> { Ok(g.shard(3).is_err()) }).unwrap();
        assert_eq!(uneven, vec![true, true]);
        assert!(Group::single().shard(0).is_err());
    }

    #[test]
    fn collectives_reduce_and_broadcast_over_every_rank() {
        let out = ThreadGroup::run(3, |g| -> Result<_> {
            let mut buf = [g.rank() as f32, 1.0];
            g.all_reduce_sum(&mut buf)?;
            let mut b = [g.rank() as f32 + 10.0; 2];
            g.broadcast_f32(&mut b, 2)?;
            let mean = g.mean_f64(g.rank() as f64)?;
            g.barrier()?;
            Ok((buf, b, mean, g.broadcast_u64(g.rank() as u64 * 7, 1)?))
        })
        .unwrap();
        for o in out {
            assert_eq!(o, ([3.0, 3.0], [12.0, 12.0], 1.0, 7));
        }
    }
}
