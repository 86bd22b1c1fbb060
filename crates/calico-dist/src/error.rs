//! The one error type of calico-dist.

/// The one error type of calico-dist.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A global batch that the ranks cannot share equally.
    #[error("a global batch of {global} keyframes cannot be split equally over {world} ranks")]
    UnevenBatch {
        /// Keyframes of the global batch.
        global: usize,
        /// Ranks of the group.
        world: usize,
    },
    /// A collective's buffers differ between ranks or from what the call expects.
    #[error("{op}: {reason}")]
    Collective {
        /// The collective (`all-reduce`, `broadcast`).
        op: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A rank of an in-process test group stopped (its thread panicked or returned early).
    #[error("rank {rank} of the in-process group stopped")]
    PeerStopped {
        /// The rank that stopped.
        rank: usize,
    },
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// `Result` with calico-dist's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
