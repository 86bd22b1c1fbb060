//! How this process was launched, from the environment that `mpirun`, MPICH's Hydra and SLURM's `srun` set:
//! the world size and rank a backend checks, and the local rank that picks a GPU (`--device cuda`).

/// What the environment says about how this process was launched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Launch {
    /// Processes in the job (1 when no launcher is found).
    pub world_size: usize,
    /// This process's rank.
    pub rank: usize,
    /// Its rank among the processes of its machine (the GPU it takes: `--device cuda` means `cuda:<local_rank>`).
    pub local_rank: usize,
    /// `mpirun` (OpenMPI), `pmi` (MPICH / Hydra), `srun` (SLURM) or `none`.
    pub launcher: &'static str,
}

impl Launch {
    /// The launch of this process, from its environment variables.
    pub fn detect() -> Self {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    /// The launch described by `var` (an environment lookup): OpenMPI's `OMPI_COMM_WORLD_{SIZE,RANK,LOCAL_RANK}`,
    /// else PMI's `PMI_{SIZE,RANK}` (with `MPI_LOCALRANKID`), else SLURM's `SLURM_{NTASKS,PROCID,LOCALID}`, else
    /// one process.
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Self {
        let num = |k: &str| var(k).and_then(|v| v.trim().parse::<usize>().ok());
        let sources: [(&'static str, [&str; 3]); 3] = [
            (
                "mpirun",
                [
                    "OMPI_COMM_WORLD_SIZE",
                    "OMPI_COMM_WORLD_RANK",
                    "OMPI_COMM_WORLD_LOCAL_RANK",
                ],
            ),
            ("pmi", ["PMI_SIZE", "PMI_RANK", "MPI_LOCALRANKID"]),
            ("srun", ["SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID"]),
        ];
        for (launcher, [size, rank, local]) in sources {
            if let (Some(world_size), Some(rank)) = (num(size), num(rank)) {
                return Launch {
                    world_size: world_size.max(1),
                    rank,
                    local_rank: num(local).unwrap_or(0),
                    launcher,
                };
            }
        }
        Launch {
            world_size: 1,
            rank: 0,
            local_rank: 0,
            launcher: "none",
        }
    }
}
