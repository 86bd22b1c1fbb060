//! An in-process group for tests (cargo feature `testing`): the ranks are threads of one process that meet
//! at a shared table, so that `cargo test` can prove, without a launcher, that N ranks compute exactly what
//! one process does. Not a transport for training: runs use MPI (crate `calico-mpi`).
//!
//! Reductions add the ranks' buffers in rank order, so they are deterministic. A rank that leaves (returns,
//! fails or panics) while others wait in a collective ends their wait with [`Error::PeerStopped`], and no
//! wait lasts longer than [`ThreadGroup::TIMEOUT`]: a test never hangs.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::{Collective, Error, Group, Result};

#[derive(Debug, Default)]
struct Table {
    /// Each rank's contribution to the collective in progress.
    slots: Vec<Option<Vec<u8>>>,
    /// Ranks arrived at the current meeting.
    arrived: usize,
    /// Meetings completed.
    generation: u64,
    /// The first rank that left the group.
    left: Option<usize>,
}

#[derive(Debug)]
struct Shared {
    world: usize,
    table: Mutex<Table>,
    turn: Condvar,
}

impl Shared {
    fn lock(&self) -> Result<MutexGuard<'_, Table>> {
        self.table
            .lock()
            .map_err(|_| Error::PeerStopped { rank: usize::MAX })
    }

    /// Waits until every rank has arrived at this meeting (or one has left, or the timeout passes).
    fn meet<'a>(&'a self, mut t: MutexGuard<'a, Table>) -> Result<MutexGuard<'a, Table>> {
        let generation = t.generation;
        t.arrived += 1;
        if t.arrived == self.world {
            t.arrived = 0;
            t.generation += 1;
            self.turn.notify_all();
            return Ok(t);
        }
        let deadline = Instant::now() + ThreadGroup::TIMEOUT;
        while t.generation == generation {
            if let Some(rank) = t.left {
                return Err(Error::PeerStopped { rank });
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(Error::Collective {
                    op: "meeting",
                    reason: format!("no rank arrived for {:?}", ThreadGroup::TIMEOUT),
                });
            }
            t = self
                .turn
                .wait_timeout(t, deadline - now)
                .map_err(|_| Error::PeerStopped { rank: usize::MAX })?
                .0;
        }
        Ok(t)
    }
}

/// One rank of an in-process group.
#[derive(Debug)]
pub struct ThreadRank {
    shared: Arc<Shared>,
    rank: usize,
}

impl ThreadRank {
    /// Every rank's bytes (in rank order) after each has put in `mine`.
    fn exchange(&self, mine: Vec<u8>) -> Result<Vec<Vec<u8>>> {
        let mut t = self.shared.lock()?;
        t.slots[self.rank] = Some(mine);
        let t = self.shared.meet(t)?;
        let all: Vec<Vec<u8>> = t.slots.iter().map(|s| s.clone().unwrap_or_default()).collect();
        // A second meeting, so that no rank overwrites its slot before every rank has read the first.
        let t = self.shared.meet(t)?;
        drop(t);
        Ok(all)
    }

    fn reduce<const N: usize, T: Copy + std::ops::AddAssign>(
        &self,
        buf: &mut [T],
        to: impl Fn(T) -> [u8; N],
        from: impl Fn([u8; N]) -> T,
    ) -> Result<()> {
        let mine: Vec<u8> = buf.iter().flat_map(|&v| to(v)).collect();
        let all = self.exchange(mine)?;
        if all.iter().any(|b| b.len() != buf.len() * N) {
            return Err(Error::Collective {
                op: "all-reduce",
                reason: format!(
                    "ranks gave buffers of different lengths (rank {} gave {})",
                    self.rank,
                    buf.len()
                ),
            });
        }
        for (i, v) in buf.iter_mut().enumerate() {
            let word = |b: &Vec<u8>| {
                let mut w = [0u8; N];
                w.copy_from_slice(&b[i * N..(i + 1) * N]);
                from(w)
            };
            let mut sum = word(&all[0]);
            for b in &all[1..] {
                sum += word(b);
            }
            *v = sum;
        }
        Ok(())
    }
}

impl Collective for ThreadRank {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.shared.world
    }
    fn backend(&self) -> &'static str {
        "threads"
    }
    fn all_reduce_sum(&self, buf: &mut [f32]) -> Result<()> {
        self.reduce(buf, f32::to_le_bytes, f32::from_le_bytes)
    }
    fn all_reduce_sum_f64(&self, buf: &mut [f64]) -> Result<()> {
        self.reduce(buf, f64::to_le_bytes, f64::from_le_bytes)
    }
    fn broadcast(&self, buf: &mut [u8], root: usize) -> Result<()> {
        let all = self.exchange(buf.to_vec())?;
        let theirs = all.get(root).ok_or_else(|| Error::Collective {
            op: "broadcast",
            reason: format!("root {root} is not a rank of a group of {}", self.shared.world),
        })?;
        if theirs.len() != buf.len() {
            return Err(Error::Collective {
                op: "broadcast",
                reason: format!(
                    "root sent {} bytes, rank {} expects {}",
                    theirs.len(),
                    self.rank,
                    buf.len()
                ),
            });
        }
        buf.copy_from_slice(theirs);
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        self.exchange(Vec::new()).map(|_| ())
    }
    #[allow(clippy::panic)] // a test group's abort ends the test thread; ThreadGroup::run reports it
    fn abort(&self, code: i32) -> ! {
        panic!("rank {} aborted the in-process group with code {code}", self.rank)
    }
}

/// Marks its rank as gone when dropped (normal return, error or panic), so waiting ranks stop waiting.
struct Leave(Arc<Shared>, usize);

impl Drop for Leave {
    fn drop(&mut self) {
        if let Ok(mut t) = self.0.table.lock() {
            t.left.get_or_insert(self.1);
            self.0.turn.notify_all();
        }
    }
}

/// Runs `f` on every rank of an in-process group of `world` threads.
#[derive(Debug, Clone, Copy)]
pub struct ThreadGroup;

impl ThreadGroup {
    /// The longest any rank waits in one collective.
    pub const TIMEOUT: Duration = Duration::from_secs(120);

    /// `f(group)` on `world` threads, one per rank; the results in rank order, or the first rank's error
    /// (a panicking rank is reported as [`Error::PeerStopped`]).
    pub fn run<T, E>(
        world: usize,
        f: impl Fn(Group) -> std::result::Result<T, E> + Sync,
    ) -> std::result::Result<Vec<T>, E>
    where
        T: Send,
        E: Send + From<Error>,
    {
        let shared = Arc::new(Shared {
            world: world.max(1),
            table: Mutex::new(Table {
                slots: vec![None; world.max(1)],
                ..Table::default()
            }),
            turn: Condvar::new(),
        });
        let f = &f;
        let results: Vec<std::result::Result<T, E>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..world.max(1))
                .map(|rank| {
                    let shared = shared.clone();
                    scope.spawn(move || {
                        let _leave = Leave(shared.clone(), rank);
                        f(Group::new(Arc::new(ThreadRank { shared, rank })))
                    })
                })
                .collect();
            handles
                .into_iter()
                .enumerate()
                .map(|(rank, h)| {
                    h.join()
                        .unwrap_or_else(|_| Err(Error::PeerStopped { rank }.into()))
                })
                .collect()
        });
        results.into_iter().collect()
    }
}
