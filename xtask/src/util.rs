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

/// Parses one subcommand's arguments from `argv` (its name first), as the command line would: the unit tests'
/// way into the flag handling without the whole CLI.
#[cfg(test)]
pub fn parse_args<A: clap::Args>(argv: &[&str]) -> Result<A, clap::Error> {
    let matches = A::augment_args(clap::Command::new("xtask")).try_get_matches_from(argv)?;
    A::from_arg_matches(&matches)
}
