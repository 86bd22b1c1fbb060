//! `cargo xtask synth` (not wired yet).

/// Arguments of `cargo xtask synth`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `cargo xtask synth`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("cargo xtask synth is not wired yet")
}
