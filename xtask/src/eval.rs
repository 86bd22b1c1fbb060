//! `cargo xtask eval`: nuScenes detection metrics of a results file, equal to nuscenes-devkit 1.2.0.
//!
//! `cargo xtask eval --root DIR --version V --split S --results FILE.json` prints one JSON object on stdout:
//! `{"mAP", "NDS", "tp_errors": {"ATE", "ASE", "AOE", "AVE", "AAE"}, "per_class": {"car": {"AP", "AP_at_m",
//! "ATE", ...}, ...}, "per_distance": {"0-20": {...}, "20-30": {...}, ">30": {...}}, "samples", "gt_boxes",
//! "pred_boxes"}`.
//!
//! - `--split` takes the devkit's split names (`val`, `mini_val`, ... with their version checks) and the keys
//!   of `<root>/<version>/splits.json`.
//! - `per_class` leaves out the TP errors the benchmark skips (cones: AOE, AVE, AAE; barriers: AVE, AAE).
//! - `per_distance`: after the benchmark's own filters, GT **and** predictions are restricted to boxes whose xy
//!   distance to the sample's LIDAR_TOP ego pose lies in `[0, 20)`, `[20, 30)` or `[30, ∞)` m, and the whole
//!   benchmark (AP, TP errors, mAP, NDS over all 10 classes) is recomputed on each band. A prediction and its
//!   GT on either side of a band edge count as an FP in one band and a miss in the other; cones and barriers
//!   (range 30 m) have no boxes beyond 30 m, so they score AP 0 there and pull the `>30` mAP down.
//! - The wall time goes to stderr.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;

/// Arguments of `cargo xtask eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset root (the folder holding the version folder and `maps/`).
    #[arg(long)]
    pub root: PathBuf,
    /// Version folder name (`v1.0-mini`, `v1.0-trainval`, a custom name).
    #[arg(long)]
    pub version: String,
    /// Split: a devkit split name or a key of `<root>/<version>/splits.json`.
    #[arg(long)]
    pub split: String,
    /// Results file in the official submission format.
    #[arg(long)]
    pub results: PathBuf,
}

/// Runs `cargo xtask eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let report = calico_eval::evaluate_results_file(&args.root, &args.version, &args.split, &args.results)
        .with_context(|| {
            format!(
                "evaluating {} on {} version {} split {}",
                args.results.display(),
                args.root.display(),
                args.version,
                args.split
            )
        })?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    eprintln!(
        "evaluated {} samples in {:.3} s",
        report.samples,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
