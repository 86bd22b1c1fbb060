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
//!
//! `cargo xtask eval --run RUN` evaluates a fine-tune run folder instead (`cargo xtask finetune`): it predicts
//! the run's evaluation split, writes `results_nusc.json` in the official format first (detection) and then
//! `metrics.json`, and prints the same object (or, for map segmentation, IoU per class and mIoU). A Waymo run
//! (`cargo xtask finetune --dataset waymo`) writes `results_waymo.json` and prints the Waymo metrics of
//! `calico_eval::waymo`: `{"vehicle": {"L1": {"AP", "APH", "num_ground_truth", "num_predictions"}, "L2": ...},
//! "pedestrian": ..., "cyclist": ..., "mAP_L1", "mAPH_L1", "mAP_L2", "mAPH_L2", "num_frames"}`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;

/// Arguments of `cargo xtask eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset root (the folder holding the version folder and `maps/`).
    #[arg(long, required_unless_present = "run")]
    pub root: Option<PathBuf>,
    /// Version folder name (`v1.0-mini`, `v1.0-trainval`, a custom name).
    #[arg(long, required_unless_present = "run")]
    pub version: Option<String>,
    /// Split: a devkit split name or a key of `<root>/<version>/splits.json`.
    #[arg(long, required_unless_present = "run")]
    pub split: Option<String>,
    /// Results file in the official submission format.
    #[arg(long, required_unless_present = "run")]
    pub results: Option<PathBuf>,
    /// A fine-tune run folder instead: predicts its evaluation split, writes `results_nusc.json` (nuScenes
    /// detection) or `results_waymo.json` (Waymo detection) and `metrics.json` into it, and prints the metrics
    /// (nuScenes detection, map segmentation, or Waymo AP/APH at LEVEL_1 and LEVEL_2).
    #[arg(long, conflicts_with_all = ["root", "version", "split", "results"])]
    pub run: Option<PathBuf>,
    /// With `--run`: the device the model predicts on, cpu, cuda:N or cuda (the local rank's GPU; needs the
    /// `cuda` feature) [default: the run's own].
    #[arg(long, requires = "run", value_parser = crate::util::parse_device)]
    pub device: Option<calico_train::DeviceSpec>,
}

/// Runs `cargo xtask eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let t0 = Instant::now();
    if let Some(run) = &args.run {
        let model = calico_finetune::FinetunedModel::load_on(run, args.device)
            .with_context(|| format!("opening {}", run.display()))?;
        let outcome = model
            .evaluate_into(run)
            .with_context(|| format!("evaluating {}", run.display()))?;
        println!("{}", serde_json::to_string_pretty(&outcome)?);
        eprintln!(
            "predicted and evaluated {} in {:.3} s",
            run.display(),
            t0.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let (Some(root), Some(version), Some(split), Some(results)) =
        (&args.root, &args.version, &args.split, &args.results)
    else {
        anyhow::bail!("--root, --version, --split and --results are required without --run");
    };
    let report = calico_eval::evaluate_results_file(root, version, split, results).with_context(|| {
        format!(
            "evaluating {} on {} version {} split {}",
            results.display(),
            root.display(),
            version,
            split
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
