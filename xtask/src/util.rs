//! Helpers shared by the subcommands.

use std::path::PathBuf;

/// The workspace root, found from this crate's manifest directory.
pub fn project_root() -> PathBuf {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    manifest.parent().map(PathBuf::from).unwrap_or(manifest)
}

/// Parses `--lidar pointpillars|voxelnet`.
pub fn parse_lidar(s: &str) -> Result<calico_models::lidar::LidarBackbone, String> {
    s.parse().map_err(|e: calico_models::Error| e.to_string())
}

/// Parses `--device cpu|cuda:N|cuda` (`cuda`: the GPU of the process's local rank); a CUDA device needs a build
/// with the `cuda` feature.
pub fn parse_device(s: &str) -> Result<calico_train::DeviceSpec, String> {
    s.parse().map_err(|e: calico_train::Error| e.to_string())
}

/// Parses one subcommand's arguments from `argv` (its name first), as the command line would: the unit tests'
/// way into the flag handling without the whole CLI.
#[cfg(test)]
pub fn parse_args<A: clap::Args>(argv: &[&str]) -> Result<A, clap::Error> {
    let matches = A::augment_args(clap::Command::new("xtask")).try_get_matches_from(argv)?;
    A::from_arg_matches(&matches)
}

/// Runs `job` on the data-parallel group that the launcher started (`mpirun`, `srun`; a group of one without
/// a launcher): on several ranks rank 0 first prints one line naming `what`, the world size, the backend and
/// the launcher; an error on any rank is printed with its rank and stops every rank (`MPI_Abort`), so that no
/// rank waits forever in a collective.
pub fn in_launched_group(
    what: &str,
    job: impl FnOnce(&calico_train::Group) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let (group, _mpi, launch) = calico_mpi::init()?;
    if !group.is_single() && group.is_writer() {
        println!(
            "data-parallel {what} on {} ranks ({} backend, launched by {})",
            group.world_size(),
            group.backend(),
            launch.launcher
        );
    }
    let result = job(&group);
    if let Err(e) = &result
        && !group.is_single()
    {
        eprintln!("rank {} of {}: error: {e:#}", group.rank(), group.world_size());
        group.abort(1);
    }
    result
}

/// Refuses a subcommand that runs in one process when a launcher started several (every copy would write
/// the same files).
pub fn single_process(command: &str) -> anyhow::Result<()> {
    let launch = calico_mpi::Launch::detect();
    if launch.world_size > 1 {
        anyhow::bail!(
            "`xtask {command}` runs in one process, but {} started {} ranks; only `pretrain` and `finetune` \
             train data-parallel",
            launch.launcher,
            launch.world_size
        );
    }
    Ok(())
}
