//! Assembling the label-efficiency table from its cells: mean ± sample standard deviation over seeds, the
//! paired differences between rows ([`crate::paired`]), the Markdown table, `table.json` and the plots.

use std::path::Path;

use calico_data::DetectionClass;
use calico_train::Series;
use serde::{Deserialize, Serialize};

use calico_finetune::{EvalOutcome, Task};
use calico_io::io_err;

use crate::config::{Row, TableConfig};
use crate::error::{Error, Result};
use crate::paired::{paired_diffs, paired_markdown, per_class_markdown, per_class_paired_diffs};

/// The result of one fine-tune cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    /// Row.
    pub row: Row,
    /// Task.
    pub task: Task,
    /// Label fraction.
    pub fraction: f64,
    /// Fine-tune seed.
    pub seed: u64,
    /// NDS (detection).
    pub nds: Option<f64>,
    /// mAP (detection).
    pub map: Option<f64>,
    /// mIoU (segmentation).
    pub miou: Option<f64>,
    /// Training wall seconds.
    pub train_s: f64,
    /// Evaluation wall seconds.
    pub eval_s: f64,
    /// Last training loss.
    pub last_loss: Option<f64>,
    /// Per class, in the evaluation's class order: AP over the four matching distances (detection) or the best
    /// IoU over the thresholds (segmentation); empty for Waymo and for tables written before it was recorded.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub per_class: Vec<ClassValue>,
}

/// One class's value in a cell: AP (detection) or best IoU (segmentation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassValue {
    /// Class name (`car`, `drivable_area`, ...).
    pub class: String,
    /// AP or IoU, in `[0, 1]`.
    pub value: f64,
}

impl ClassValue {
    fn new(class: &str, value: f64) -> Self {
        ClassValue {
            class: class.to_string(),
            value,
        }
    }
}

/// The per-class values of an evaluation.
/// The `(NDS, mAP)` or mIoU of an outcome, as table values.
fn outcome_values(m: &EvalOutcome) -> (Option<f64>, Option<f64>, Option<f64>) {
    let (nds, map) = m.detection().map_or((None, None), |(n, a)| (Some(n), Some(a)));
    (nds, map, m.miou())
}

fn outcome_classes(m: &EvalOutcome) -> Vec<ClassValue> {
    match m {
        EvalOutcome::Detection(r) => r
            .per_class
            .0
            .iter()
            .map(|(k, c)| ClassValue::new(k, c.ap))
            .collect(),
        EvalOutcome::Segmentation(s) => s
            .per_class
            .iter()
            .map(|c| ClassValue::new(&c.class, c.iou_max))
            .collect(),
        EvalOutcome::Waymo(_) => Vec::new(),
    }
}

/// The per-class values of a `metrics.json` document: detection's `per_class` object (`AP`, read in the
/// benchmark's class order) or segmentation's `per_class` array (`class`, `iou_max`).
fn json_classes(m: &serde_json::Value) -> Vec<ClassValue> {
    match &m["per_class"] {
        serde_json::Value::Object(map) => DetectionClass::ALL
            .iter()
            .filter_map(|c| {
                let ap = map.get(c.name())?.get("AP")?.as_f64()?;
                Some(ClassValue::new(c.name(), ap))
            })
            .collect(),
        serde_json::Value::Array(list) => list
            .iter()
            .filter_map(|c| Some(ClassValue::new(c["class"].as_str()?, c["iou_max"].as_f64()?)))
            .collect(),
        _ => Vec::new(),
    }
}

impl CellResult {
    /// A cell's result from its metrics.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        row: Row,
        task: Task,
        fraction: f64,
        seed: u64,
        metrics: &EvalOutcome,
        train_s: f64,
        eval_s: f64,
        last_loss: Option<f64>,
    ) -> Self {
        let (nds, map, miou) = outcome_values(metrics);
        CellResult {
            row,
            task,
            fraction,
            seed,
            nds,
            map,
            miou,
            train_s,
            eval_s,
            last_loss,
            per_class: outcome_classes(metrics),
        }
    }

    /// The result of a finished cell folder (its `summary.json` with metrics), `None` when unfinished.
    pub fn read(dir: &Path, row: Row, task: Task, fraction: f64, seed: u64) -> Result<Option<Self>> {
        let Some(s) = calico_train::read_summary(dir)? else {
            return Ok(None);
        };
        let m = &s["metrics"];
        if m.is_null() {
            return Ok(None);
        }
        let f = |k: &str| m.get(k).and_then(|v| v.as_f64());
        let g = |k: &str| s.get(k).and_then(|v| v.as_f64()).unwrap_or(0.0);
        Ok(Some(CellResult {
            row,
            task,
            fraction,
            seed,
            nds: f("NDS"),
            map: f("mAP"),
            miou: f("mIoU"),
            train_s: g("train_wall_s"),
            eval_s: g("eval_wall_s"),
            last_loss: s.get("last_loss").and_then(|v| v.as_f64()),
            per_class: json_classes(m),
        }))
    }
}

/// Mean and sample standard deviation (n − 1; 0 for one value) of `values`; `None` when empty.
pub fn mean_std(values: &[f64]) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    Some((mean, var.sqrt()))
}

/// One aggregated table entry.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Aggregate {
    /// Row.
    pub row: Row,
    /// Row label.
    pub label: String,
    /// Label fraction.
    pub fraction: f64,
    /// NDS mean and std over seeds.
    pub nds: Option<(f64, f64)>,
    /// mAP mean and std.
    pub map: Option<(f64, f64)>,
    /// mIoU mean and std.
    pub miou: Option<(f64, f64)>,
    /// Seeds present (detection, segmentation).
    pub seeds: (usize, usize),
}

/// Aggregates `cells` per row and fraction, in the config's row and fraction order.
pub fn aggregate(cfg: &TableConfig, cells: &[CellResult]) -> Vec<Aggregate> {
    let mut out = Vec::new();
    for &row in &cfg.rows {
        for &fraction in &cfg.fractions {
            let of = |task: Task, f: fn(&CellResult) -> Option<f64>| -> Vec<f64> {
                cells
                    .iter()
                    .filter(|c| c.row == row && c.task == task && c.fraction == fraction)
                    .filter_map(f)
                    .collect()
            };
            let nds = of(Task::Detection, |c| c.nds);
            let miou = of(Task::Segmentation, |c| c.miou);
            out.push(Aggregate {
                row,
                label: row.label().to_string(),
                fraction,
                nds: mean_std(&nds),
                map: mean_std(&of(Task::Detection, |c| c.map)),
                miou: mean_std(&miou),
                seeds: (nds.len(), miou.len()),
            });
        }
    }
    out
}

/// `mean ± std` (×100) over the `n` of `total` seeds; a partial entry says how many seeds it has, and a one-seed
/// entry of a multi-seed table has no spread to show.
fn cell_text(v: Option<(f64, f64)>, n: usize, total: usize) -> String {
    match v {
        None => "–".to_string(),
        Some((m, _)) if n == 1 && total > 1 => format!("{:.1} (1 of {total} seeds)", 100.0 * m),
        Some((m, s)) if n < total => format!("{:.1} ± {:.1} ({n} of {total} seeds)", 100.0 * m, 100.0 * s),
        Some((m, s)) => format!("{:.1} ± {:.1}", 100.0 * m, 100.0 * s),
    }
}

/// The Markdown table: one row per table row; per fraction NDS, mAP, mIoU (×100, mean ± std over seeds; an entry
/// with fewer seeds than the table's says how many it has).
pub fn markdown(cfg: &TableConfig, aggs: &[Aggregate]) -> String {
    let mut s = String::from("| row |");
    let mut rule = String::from("|---|");
    for f in &cfg.fractions {
        let p = 100.0 * f;
        s.push_str(&format!(" NDS {p}% | mAP {p}% | mIoU {p}% |"));
        rule.push_str("---|---|---|");
    }
    s.push('\n');
    s.push_str(&rule);
    s.push('\n');
    for &row in &cfg.rows {
        s.push_str(&format!("| {} |", row.label()));
        for &f in &cfg.fractions {
            let a = aggs.iter().find(|a| a.row == row && a.fraction == f);
            let (n, m, i, (det, seg)) =
                a.map_or((None, None, None, (0, 0)), |a| (a.nds, a.map, a.miou, a.seeds));
            let total = cfg.seeds.len();
            s.push_str(&format!(
                " {} | {} | {} |",
                cell_text(n, det, total),
                cell_text(m, det, total),
                cell_text(i, seg, total)
            ));
        }
        s.push('\n');
    }
    let seeds = cfg
        .seeds
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    s.push_str(&format!(
        "\nValues ×100, mean ± sample standard deviation over fine-tune seeds {{{seeds}}} (pre-training seed {}); \
         – = not computed yet.\n",
        cfg.pretrain_seed
    ));
    s
}

/// Writes `table.md` (the table, the paired differences, then per class), `table.json` (`aggregates`, `paired`,
/// `paired_per_class`, `cells`), `table.png` (NDS vs label fraction) and `table_miou.png` into `out`, and the
/// pictures as TensorBoard images (`calico_train::OUTPUT_EVENTS`).
pub fn write_reports(cfg: &TableConfig, out: &Path, cells: &[CellResult]) -> Result<()> {
    let aggs = aggregate(cfg, cells);
    let paired = paired_diffs(cfg, cells);
    let per_class = per_class_paired_diffs(cfg, cells);
    let md = markdown(cfg, &aggs) + &paired_markdown(&paired) + &per_class_markdown(&per_class);
    calico_io::write_atomic(&out.join("table.md"), md.as_bytes())?;
    let json = serde_json::json!({
        "aggregates": aggs,
        "paired": paired,
        "paired_per_class": per_class,
        "cells": cells,
    });
    let text = serde_json::to_string_pretty(&json).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    calico_io::write_atomic(&out.join("table.json"), text.as_bytes())?;
    for (file, title, metric, pick) in [
        (
            "table.png",
            "NDS (x100) vs label fraction (%)",
            "NDS x100 (mean over seeds)",
            (|a: &Aggregate| a.nds) as fn(&Aggregate) -> _,
        ),
        (
            "table_miou.png",
            "mIoU (x100) vs label fraction (%)",
            "mIoU x100 (mean over seeds)",
            |a: &Aggregate| a.miou,
        ),
    ] {
        let series: Vec<Series> = cfg
            .rows
            .iter()
            .map(|&row| Series {
                name: row.label().to_string(),
                points: aggs
                    .iter()
                    .filter(|a| a.row == row)
                    .filter_map(|a| pick(a).map(|(m, _)| (100.0 * a.fraction, 100.0 * m)))
                    .collect(),
            })
            .filter(|s| !s.points.is_empty())
            .collect();
        if !series.is_empty() {
            calico_train::plot_series_with_axes(
                &out.join(file),
                title,
                ("label fraction (%)", metric),
                &series,
                (900, 560),
            )?;
        }
    }
    // The pictures for TensorBoard too (the table folder is a run beside its cells), at the cells done.
    calico_train::write_output_events(out, cells.len() as u64, &[], &["table", "table_miou"])?;
    Ok(())
}

/// Reads `table.json`'s cells back (for inspection tools).
pub fn read_cells(path: &Path) -> Result<Vec<CellResult>> {
    let text = std::fs::read_to_string(path).map_err(io_err("read", path))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Run {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    serde_json::from_value(v["cells"].clone()).map_err(|e| Error::Run {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(row: Row, task: Task, f: f64, seed: u64, v: f64) -> CellResult {
        CellResult {
            row,
            task,
            fraction: f,
            seed,
            nds: (task == Task::Detection).then_some(v),
            map: (task == Task::Detection).then_some(v / 2.0),
            miou: (task == Task::Segmentation).then_some(v),
            train_s: 1.0,
            eval_s: 1.0,
            last_loss: None,
            per_class: Vec::new(),
        }
    }

    #[test]
    fn table_assembly_means_and_spreads() {
        let mut cfg = TableConfig::tiny();
        cfg.rows = vec![Row::RandLidar, Row::Calico];
        cfg.fractions = vec![0.05, 0.1];
        let mut cells = vec![
            cell(Row::RandLidar, Task::Detection, 0.05, 0, 0.10),
            cell(Row::RandLidar, Task::Detection, 0.05, 1, 0.20),
            cell(Row::RandLidar, Task::Detection, 0.05, 2, 0.30),
            cell(Row::Calico, Task::Segmentation, 0.05, 0, 0.40),
        ];
        cells[0].per_class = vec![ClassValue::new("car", 0.25)];
        let aggs = aggregate(&cfg, &cells);
        assert_eq!(aggs.len(), 4);
        let (m, s) = aggs[0].nds.unwrap();
        assert!((m - 0.2).abs() < 1e-12 && (s - 0.1).abs() < 1e-12, "{m} {s}");
        assert_eq!(aggs[0].seeds, (3, 0));
        assert!(aggs[1].nds.is_none());
        assert_eq!(aggs[2].miou, Some((0.4, 0.0)));
        let md = markdown(&cfg, &aggs);
        assert!(
            md.contains("| Rand. Init. (L) | 20.0 ± 10.0 | 10.0 ± 5.0 | – |"),
            "{md}"
        );
        assert!(
            md.contains(&format!(
                "| CALICO (L+C) | – | – | 40.0 (1 of {} seeds) |",
                cfg.seeds.len()
            )),
            "{md}"
        );
        cfg.seeds = vec![0, 1, 2, 3];
        let md = markdown(&cfg, &aggregate(&cfg, &cells));
        assert!(
            md.contains("| Rand. Init. (L) | 20.0 ± 10.0 (3 of 4 seeds) |"),
            "{md}"
        );
        cfg.seeds = vec![0];
        let md = markdown(&cfg, &aggregate(&cfg, &cells[3..]));
        assert!(
            md.contains("| CALICO (L+C) | – | – | 40.0 ± 0.0 |"),
            "one-seed table: {md}"
        );
        cfg.seeds = vec![0, 1, 2];
        assert_eq!(mean_std(&[]), None);
        let dir = tempfile::tempdir().unwrap();
        write_reports(&cfg, dir.path(), &cells).unwrap();
        assert_eq!(read_cells(&dir.path().join("table.json")).unwrap(), cells);
        assert!(dir.path().join("table.png").is_file() && dir.path().join("table_miou.png").is_file());
    }

    #[test]
    fn a_cell_reads_its_per_class_values_from_the_summary() {
        let dir = tempfile::tempdir().unwrap();
        let write = |metrics: serde_json::Value| {
            let summary = serde_json::json!({"train_wall_s": 3.0, "eval_wall_s": 1.0, "metrics": metrics});
            std::fs::write(dir.path().join("summary.json"), summary.to_string()).unwrap();
        };
        // Detection: an object keyed by class, read back in the benchmark's class order whatever the file's.
        write(serde_json::json!({
            "NDS": 0.3, "mAP": 0.2,
            "per_class": {"pedestrian": {"AP": 0.4, "ATE": 0.1}, "car": {"AP": 0.5}, "bogus": {"AP": 1.0}},
        }));
        let c = CellResult::read(dir.path(), Row::Prc, Task::Detection, 0.05, 0)
            .unwrap()
            .unwrap();
        assert_eq!((c.nds, c.map, c.train_s), (Some(0.3), Some(0.2), 3.0));
        let names: Vec<(&str, f64)> = c.per_class.iter().map(|v| (v.class.as_str(), v.value)).collect();
        assert_eq!(names, vec![("car", 0.5), ("pedestrian", 0.4)]);
        // Segmentation: the per-class array's best IoU, in the file's order.
        write(serde_json::json!({
            "mIoU": 0.5,
            "per_class": [{"class": "lane", "iou": [0.1], "iou_max": 0.2}, {"class": "drivable_area", "iou_max": 0.8}],
        }));
        let c = CellResult::read(dir.path(), Row::Prc, Task::Segmentation, 0.05, 0)
            .unwrap()
            .unwrap();
        let names: Vec<(&str, f64)> = c.per_class.iter().map(|v| (v.class.as_str(), v.value)).collect();
        assert_eq!(
            (c.miou, names),
            (Some(0.5), vec![("lane", 0.2), ("drivable_area", 0.8)])
        );
        // A table.json of cells without per-class values still reads.
        let old = serde_json::json!({"cells": [{
            "row": "prc", "task": "det", "fraction": 0.05, "seed": 0, "nds": 0.3, "map": 0.2, "miou": null,
            "train_s": 1.0, "eval_s": 1.0, "last_loss": null,
        }]});
        let path = dir.path().join("table.json");
        std::fs::write(&path, old.to_string()).unwrap();
        let cells = read_cells(&path).unwrap();
        assert!(cells[0].per_class.is_empty() && cells[0].nds == Some(0.3));
    }
}
