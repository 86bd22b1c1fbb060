//! The paper's robustness comparison (Fig. 1 and 2: Rand. Init., PRC, PRC + BEVDistill, CALICO) on the
//! label-efficiency table's synthetic world, as `cargo xtask table --robustness` adds it.
//!
//! In the table folder it fine-tunes (or finds) a detection cell per row at the attack
//! fraction (50 % in the paper) and at the corruption fraction (10 %), runs the attack and the corruption
//! sweep on each (cached as `attack.json` / `corrupt.json` in the cell, reused while newer than the cell's
//! checkpoint and made with the same settings), computes each row's CE against the Rand. Init. row of the
//! same modality, and writes `robustness.md`, `robustness.json` and `robustness.png` into the table folder.

use std::path::Path;

use calico_finetune::{Evaluation, Task};
use calico_io::{io_err, write_atomic};
use calico_models::config::Modality;
use calico_robust::finetuned::{
    ATTACK_JSON, CORRUPT_JSON, FinetunedDetector, cached_sweep, fresh_json, write_attack, write_corrupt,
};
use calico_robust::harness::{
    AttackReport, CorruptConfig, CorruptionReport, attack_run, corrupt_run, corruption_errors,
};
use calico_robust::report::{RobustnessRow, attack_curves, plot_curves, robustness_markdown, save_json};
use calico_robust::spoof::AttackConfig;
use calico_train::RunOptions;
use serde::{Deserialize, Serialize};

use crate::config::{Row, TableConfig, cell_dir};
use crate::error::{Error, Result};
use crate::run::TableObserver;

/// The rows of the comparison, in order: each Rand. Init. row first (the 100 % of its modality's CE).
pub const ROWS: [Row; 5] = [
    Row::RandLidar,
    Row::Prc,
    Row::RandFusion,
    Row::PrcBevDistill,
    Row::Calico,
];

/// What the comparison runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobustnessPlan {
    /// Label fraction of the attacked models (paper: 0.5).
    pub attack_fraction: f64,
    /// Label fraction of the corrupted models (paper: 0.1).
    pub corrupt_fraction: f64,
    /// Fine-tune seed of the cells used.
    pub seed: u64,
    /// Spoofed points per frame.
    pub budgets: Vec<usize>,
    /// The attack.
    pub attack: AttackConfig,
    /// The corruptions.
    pub corrupt: CorruptConfig,
    /// Evaluate the corruptions on the first `frames` evaluation samples only (`None`: all).
    pub frames: Option<usize>,
}

impl RobustnessPlan {
    /// The paper's setup: attack at 50 % labels with 60 / 100 / 200 points, all corruptions at 10 % labels.
    pub fn paper() -> Self {
        RobustnessPlan {
            attack_fraction: 0.5,
            corrupt_fraction: 0.1,
            seed: 0,
            budgets: vec![60, 100, 200],
            attack: AttackConfig::paper(),
            corrupt: CorruptConfig::full(),
            frames: None,
        }
    }

    /// The plan of a table folder: `<out>/robustness.toml` when it exists (a smaller plan for a slow machine,
    /// say), else [`RobustnessPlan::paper`], which is then written there so it can be edited.
    pub fn for_table(out: &Path) -> Result<Self> {
        let path = out.join(PLAN_FILE);
        if path.is_file() {
            let text = std::fs::read_to_string(&path).map_err(io_err("read", &path))?;
            let plan: Self = toml::from_str(&text).map_err(|e| Error::Json {
                path: path.clone(),
                reason: e.to_string(),
            })?;
            plan.attack.validate()?;
            return Ok(plan);
        }
        let plan = Self::paper();
        let text = toml::to_string_pretty(&plan).map_err(|e| Error::Json {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        write_atomic(&path, text.as_bytes())?;
        Ok(plan)
    }
}

/// The plan file of a table folder.
pub const PLAN_FILE: &str = "robustness.toml";

/// The Rand. Init. row a row's CE is measured against.
pub fn reference_row(row: Row) -> Row {
    match row.modality() {
        Modality::Lidar => Row::RandLidar,
        _ => Row::RandFusion,
    }
}

/// Fine-tunes the detection cell (row, fraction, seed) of the table unless it is finished; its folder.
fn ensure_cell(
    table: &TableConfig,
    out: &Path,
    row: Row,
    fraction: f64,
    seed: u64,
    observer: &mut dyn TableObserver,
) -> Result<std::path::PathBuf> {
    let dir = cell_dir(out, row, Task::Detection, fraction, seed);
    let finished =
        dir.join("checkpoints").join("final.safetensors").is_file() && dir.join("metrics.json").is_file();
    if !finished {
        observer.section(&format!(
            "robustness: fine-tuning {} det f{fraction} s{seed}",
            row.label()
        ));
        let cfg = table.finetune_config(out, row, Task::Detection, fraction, seed)?;
        calico_finetune::run(&cfg, &dir, &RunOptions::resuming(), Evaluation::Run, observer)?;
    }
    Ok(dir)
}

fn attack_cell(dir: &Path, plan: &RobustnessPlan, observer: &mut dyn TableObserver) -> Result<AttackReport> {
    let det = FinetunedDetector::load(dir)?;
    let cached: Option<AttackReport> = fresh_json(&dir.join(ATTACK_JSON), det.model().checkpoint());
    let budgets: Vec<usize> = cached
        .iter()
        .flat_map(|r| r.budgets.iter().map(|b| b.budget))
        .collect();
    if let Some(r) = cached.filter(|r| r.config == plan.attack && budgets == plan.budgets) {
        return Ok(r);
    }
    observer.section(&format!("robustness: attack on {}", det.run_dir().display()));
    let library = det.training_traces(plan.attack.min_trace_points)?;
    let report = attack_run(&det, &det.eval_samples()?, &library, &plan.budgets, &plan.attack)?;
    write_attack(dir, &report)?;
    observer.message(&format!(
        "mean ASR {:.1} % in {:.1} s",
        100.0 * report.mean_asr,
        report.wall_s
    ));
    Ok(report)
}

fn corrupt_cell(
    dir: &Path,
    plan: &RobustnessPlan,
    observer: &mut dyn TableObserver,
) -> Result<CorruptionReport> {
    let det = FinetunedDetector::load(dir)?;
    let mut samples = det.eval_samples()?;
    if let Some(n) = plan.frames {
        samples.truncate(n.max(1));
    }
    let path = dir.join(CORRUPT_JSON);
    if let Some(r) = cached_sweep(&path, det.model().checkpoint(), &samples, &plan.corrupt) {
        return Ok(r);
    }
    observer.section(&format!("robustness: corruptions on {}", det.run_dir().display()));
    let report = corrupt_run(&det, &samples, &plan.corrupt, &|_, _, _| {})?;
    save_json(&path, &report)?;
    observer.message(&format!(
        "clean NDS {:.4}, sweep in {:.1} s",
        report.clean_nds, report.wall_s
    ));
    Ok(report)
}

/// Runs (or reuses) everything the comparison needs and writes `robustness.{md,json,png}` into `out`; the
/// rows in [`ROWS`] order (those of `table.rows` only).
pub fn robustness_table(
    table: &TableConfig,
    out: &Path,
    plan: &RobustnessPlan,
    observer: &mut dyn TableObserver,
) -> Result<Vec<RobustnessRow>> {
    plan.attack.validate()?;
    let rows: Vec<Row> = ROWS.into_iter().filter(|r| table.rows.contains(r)).collect();
    if let Some(r) = rows.iter().find(|r| !rows.contains(&reference_row(**r))) {
        return Err(Error::InvalidArgument(format!(
            "row {} needs its reference {} in the table",
            r.label(),
            reference_row(*r).label()
        )));
    }
    let mut sweeps = Vec::new();
    let mut attacks = Vec::new();
    for &row in &rows {
        let dir = ensure_cell(table, out, row, plan.attack_fraction, plan.seed, observer)?;
        attacks.push(attack_cell(&dir, plan, observer)?);
        let dir = ensure_cell(table, out, row, plan.corrupt_fraction, plan.seed, observer)?;
        sweeps.push((dir.clone(), corrupt_cell(&dir, plan, observer)?));
    }
    let mut result = Vec::new();
    for (i, &row) in rows.iter().enumerate() {
        let reference = rows.iter().position(|r| *r == reference_row(row)).unwrap_or(i);
        let ce = corruption_errors(&sweeps[i].1, &sweeps[reference].1)?;
        write_corrupt(&sweeps[i].0, &sweeps[i].1, Some(&ce))?;
        result.push(RobustnessRow {
            method: row.label().to_string(),
            reference: reference_row(row).label().to_string(),
            attack: Some(attacks[i].clone()),
            ce: Some(ce),
        });
    }
    write_robustness(out, plan, &result)?;
    Ok(result)
}

/// Writes `robustness.md`, `robustness.json` and `robustness.png` (ASR against the budget per method).
pub fn write_robustness(out: &Path, plan: &RobustnessPlan, rows: &[RobustnessRow]) -> Result<()> {
    let md = format!(
        "## Robustness (paper Fig. 1 and 2)\n\nAttack: models fine-tuned with {} % labels; corruptions: {} % labels \
         (seed {}). ΔASR (relative change of the mean ASR) and mCE are measured against the Rand. Init. row \
         of the same modality (= 100 %).\n\n{}",
        100.0 * plan.attack_fraction,
        100.0 * plan.corrupt_fraction,
        plan.seed,
        robustness_markdown(rows)
    );
    write_atomic(&out.join("robustness.md"), md.as_bytes())?;
    save_json(&out.join("robustness.json"), &(plan, rows))?;
    let named: Vec<(&str, &AttackReport)> = rows
        .iter()
        .filter_map(|r| r.attack.as_ref().map(|a| (r.method.as_str(), a)))
        .collect();
    Ok(plot_curves(
        &out.join("robustness.png"),
        "LiDAR spoofing attack success rate",
        ("spoofed points K", "ASR %"),
        &attack_curves(&named),
    )?)
}

/// `cargo xtask table --robustness`: checks that the table folder has its worlds and pre-training runs, loads
/// the plan ([`RobustnessPlan::for_table`]), runs [`robustness_table`] and returns `robustness.md`'s text.
pub fn run_comparison(table: &TableConfig, out: &Path, observer: &mut dyn TableObserver) -> Result<String> {
    for needed in ["world-train", "world-val", "pretrain"] {
        if !out.join(needed).exists() {
            return Err(Error::InvalidArgument(format!(
                "{} has no {needed}: run `cargo xtask table` there first (its worlds and pre-training runs)",
                out.display()
            )));
        }
    }
    let plan = RobustnessPlan::for_table(out)?;
    robustness_table(table, out, &plan, observer)?;
    let path = out.join("robustness.md");
    Ok(std::fs::read_to_string(&path).map_err(io_err("read", &path))?)
}
