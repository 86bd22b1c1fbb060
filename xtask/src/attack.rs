//! `cargo xtask attack`: the black-box LiDAR spoofing attack of Sun et al. (USENIX Security 2020) on a
//! fine-tuned detection run (docs/method.md §7.1).
//!
//! `cargo xtask attack --run RUN --budgets 60,100,200` takes the car point traces of the run's training split
//! (ground-truth boxes), places one 10 m ahead of the ego vehicle in its lane in every usable frame of the
//! evaluation split, resampled to exactly K points and added to the keyframe sweep at the scan positions of their rays (images
//! unchanged), and
//! counts a success when the model reports a car with score >= 0.3 within 2 m of the spoofed centre. Writes
//! `attack.json`, `attack.md` and `attack.png` into the run folder and prints the table.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use calico_robust::spoof::AttackConfig;

/// Arguments of `cargo xtask attack`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A fine-tuned detection run folder (`cargo xtask finetune --task det ...`).
    #[arg(long)]
    run: PathBuf,
    /// Spoofed points per frame, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "60,100,200")]
    budgets: Vec<usize>,
    /// Distance of the spoofed car ahead of the sensor (m).
    #[arg(long, default_value_t = 10.0)]
    distance_m: f32,
    /// Lowest score of a detection that counts.
    #[arg(long, default_value_t = 0.3)]
    score_threshold: f32,
    /// A car detection this close to the spoofed centre is a success (m).
    #[arg(long, default_value_t = 2.0)]
    radius_m: f32,
    /// Seed of the resampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the spoofed points go in the sweep: `scan-order` (on their rays' scan positions, kept or dropped
    /// by the voxelisation as a real car's returns would be) or `after-keyframe` (after the keyframe's points).
    #[arg(long, default_value = "scan-order")]
    insertion: calico_robust::Insertion,
    /// Device the model predicts on: cpu, cuda:N or cuda (the local rank's GPU; needs the `cuda` feature)
    /// [default: the run's own].
    #[arg(long, value_parser = crate::util::parse_device)]
    device: Option<calico_train::DeviceSpec>,
}

/// Runs `cargo xtask attack`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let cfg = AttackConfig {
        distance_ahead_m: args.distance_m,
        score_threshold: args.score_threshold,
        success_radius_m: args.radius_m,
        seed: args.seed,
        insertion: args.insertion,
        ..AttackConfig::paper()
    };
    let report = calico_robust::finetuned::attack_dir(&args.run, &args.budgets, &cfg, args.device)
        .with_context(|| format!("attacking {}", args.run.display()))?;
    println!("{}", calico_robust::attack_markdown(&report));
    println!("frames used: {}", report.frames_used.join(" "));
    for f in ["attack.md", "attack.png", "attack.json"] {
        println!("wrote {}", args.run.join(f).display());
    }
    println!("total {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}
