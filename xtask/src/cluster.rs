//! `cargo xtask cluster` (not wired yet).

/// Arguments of `cargo xtask cluster`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `cargo xtask cluster`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("cargo xtask cluster is not wired yet")
}
