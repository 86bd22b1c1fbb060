//! `cargo xtask info` (not wired yet).

/// Arguments of `cargo xtask info`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `cargo xtask info`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("cargo xtask info is not wired yet")
}
