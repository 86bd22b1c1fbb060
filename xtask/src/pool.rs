//! `cargo xtask pool` (not wired yet).

/// Arguments of `cargo xtask pool`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `cargo xtask pool`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("cargo xtask pool is not wired yet")
}
