//! `cargo xtask pretrain` (not wired yet).

/// Arguments of `cargo xtask pretrain`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `cargo xtask pretrain`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    let _root = crate::util::project_root();
    anyhow::bail!("cargo xtask pretrain is not wired yet")
}
