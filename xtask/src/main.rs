//! See <https://github.com/matklad/cargo-xtask/>.
//!
//! `cargo xtask <command>` is calico's task runner: every user-facing job (generating the synthetic world,
//! inspecting a dataset, clustering, pooling, pre-training) is a subcommand here, and each subcommand lives in
//! its own module with its own `Args`. The work itself is done by the library crates; this binary parses
//! arguments, reports progress and prints results.

mod attack;
mod cluster;
mod corrupt;
mod eval;
mod finetune;
mod info;
mod pool;
mod pretrain;
mod progress;
mod synth;
mod table;
mod util;

use clap::{Parser, Subcommand};

/// calico's task runner.
#[derive(Debug, Parser)]
#[command(name = "cargo xtask", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the CALICO pre-training pipeline (default: the built-in synthetic world, tiny preset).
    Pretrain(pretrain::Args),
    /// Write the procedural driving world as a genuine nuScenes v1.0 dataset.
    Synth(synth::Args),
    /// Print one JSON object describing a nuScenes-format dataset.
    Info(info::Args),
    /// Run DBSCAN alone on a raw float32 point file.
    Cluster(cluster::Args),
    /// Semantic pooling for every keyframe of a dataset, cached on disk.
    Pool(pool::Args),
    /// nuScenes detection metrics of a results file (equal to nuscenes-devkit), as one JSON object.
    Eval(eval::Args),
    /// Fine-tune on a label fraction (detection or map segmentation) from a pre-training run, then evaluate.
    Finetune(finetune::Args),
    /// The label-efficiency table (paper Table 1 in miniature) on the synthetic world.
    Table(table::Args),
    /// The LiDAR spoofing attack (Sun et al. 2020) on a fine-tuned detection run: ASR per budget.
    Attack(attack::Args),
    /// nuScenes-C-style corruptions on a fine-tuned detection run: NDS per corruption and severity, CE, mCE.
    Corrupt(corrupt::Args),
}

fn main() -> anyhow::Result<()> {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // candle 0.11 runs element-wise ops on its own spin-waiting thread pool, which competes with rayon
        // (our conv/BN/GEMM kernels) for the cores: one thread there made the tiny full-model training step
        // faster on 2 cores (docs/results/speed-models-vs-pytorch.md, "Where the time went", item 4). A user's
        // value wins.
        // SAFETY: first statement of `main`, before this process starts any other thread.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    let cli = Cli::parse();
    let name = match &cli.command {
        Command::Pretrain(_) | Command::Finetune(_) => None,
        Command::Synth(_) => Some("synth"),
        Command::Info(_) => Some("info"),
        Command::Cluster(_) => Some("cluster"),
        Command::Pool(_) => Some("pool"),
        Command::Eval(_) => Some("eval"),
        Command::Table(_) => Some("table"),
        Command::Attack(_) => Some("attack"),
        Command::Corrupt(_) => Some("corrupt"),
    };
    if let Some(name) = name {
        util::single_process(name)?;
    }
    match cli.command {
        Command::Pretrain(args) => pretrain::run(args),
        Command::Synth(args) => synth::run(args),
        Command::Info(args) => info::run(args),
        Command::Cluster(args) => cluster::run(args),
        Command::Pool(args) => pool::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Finetune(args) => finetune::run(args),
        Command::Table(args) => table::run(args),
        Command::Attack(args) => attack::run(args),
        Command::Corrupt(args) => corrupt::run(args),
    }
}
