//! `cargo xtask corrupt`: nuScenes-C-style common corruptions of the LiDAR, the cameras and their alignment on
//! a fine-tuned detection run, at 5 severities, with the corruption error against Rand. Init. (docs/method.md §7.2).
//!
//! `cargo xtask corrupt --run RUN [--reference RAND_INIT_RUN]` evaluates NDS on the run's evaluation split
//! under each corruption and severity, then CE_c = Σ_s (1 − NDS_c,s) / Σ_s (1 − NDS_ref,c,s) and mCE (their
//! mean). Without `--reference` the Rand. Init. run of the same config (same folder naming, `init none`) next
//! to RUN is used if it exists. Writes `corrupt.json`, `corrupt.md` and `corrupt.png` into the run folder.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use calico_robust::{CorruptConfig, Corruption};
use calico_train::RunConfig;

/// Arguments of `cargo xtask corrupt`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A fine-tuned detection run folder.
    #[arg(long, required_unless_present = "list")]
    run: Option<PathBuf>,
    /// The Rand. Init. run the corruption error is measured against (= 100 %).
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Corruptions to evaluate, comma-separated names (default: all; see `--list`).
    #[arg(long, value_delimiter = ',')]
    corruptions: Option<Vec<String>>,
    /// Severities, comma-separated, each in 1..=5.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4,5")]
    severities: Vec<u8>,
    /// Evaluate on the first N frames of the evaluation split only.
    #[arg(long)]
    frames: Option<usize>,
    /// Seed of the corruptions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Device both models predict on: cpu, cuda:N or cuda (the local rank's GPU; needs the `cuda` feature)
    /// [default: each run's own].
    #[arg(long, value_parser = crate::util::parse_device)]
    device: Option<calico_train::DeviceSpec>,
    /// Print the corruptions and their severity parameters, and exit.
    #[arg(long)]
    list: bool,
}

fn list() -> anyhow::Result<()> {
    println!(
        "| corruption | sensor | parameter | s1 | s2 | s3 | s4 | s5 |\n|---|---|---|---:|---:|---:|---:|---:|"
    );
    for c in Corruption::ALL {
        let unit = c.parameter(1)?.1;
        let v: Vec<String> = (1..=5)
            .map(|s| c.parameter(s).map(|p| format!("{}", (p.0 * 1e4).round() / 1e4)))
            .collect::<Result<_, _>>()?;
        println!("| {} | {:?} | {unit} | {} |", c.name(), c.sensor(), v.join(" | "));
    }
    Ok(())
}

/// The Rand. Init. run next to `run` with the same settings, if there is one.
fn default_reference(run: &Path) -> Option<PathBuf> {
    let cfg = calico_finetune::FinetuneConfig::load(&run.join("config.toml")).ok()?;
    cfg.init.as_ref()?;
    let mut rand = cfg.clone();
    rand.init = None;
    let candidate = run.parent()?.join(rand.run_name());
    candidate.join("config.toml").is_file().then_some(candidate)
}

/// Runs `cargo xtask corrupt`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.list {
        return list();
    }
    let Some(run) = args.run.clone() else {
        bail!("--run is required")
    };
    let t0 = Instant::now();
    let mut cfg = CorruptConfig::full();
    cfg.seed = args.seed;
    cfg.severities = args.severities.clone();
    if let Some(names) = &args.corruptions {
        cfg.corruptions = names
            .iter()
            .map(|n| {
                Corruption::from_name(n).with_context(|| format!("unknown corruption {n:?} (see --list)"))
            })
            .collect::<anyhow::Result<_>>()?;
    }
    let reference = args.reference.clone().or_else(|| default_reference(&run));
    match &reference {
        Some(r) => println!("reference (CE = 100 %): {}", r.display()),
        None => println!("no reference run (--reference): NDS only, no CE"),
    }
    let progress = |model: &str, c: Corruption, s: u8, nds: f64| {
        println!(
            "[{:>7.1} s] {model} {} s{s}: NDS {nds:.4}",
            t0.elapsed().as_secs_f64(),
            c.name()
        );
    };
    let (report, ce) = calico_robust::finetuned::corrupt_dir(
        &run,
        reference.as_deref(),
        &cfg,
        args.frames,
        args.device,
        &progress,
    )
    .with_context(|| format!("corrupting {}", run.display()))?;
    println!("\n{}", calico_robust::corrupt_markdown(&report, ce.as_ref()));
    for f in ["corrupt.md", "corrupt.png", "corrupt.json"] {
        println!("wrote {}", run.join(f).display());
    }
    println!("total {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}
