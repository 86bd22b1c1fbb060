//! Markdown tables, PNG plots and JSON files of the harness results, and the robustness comparison table
//! (Rand. Init., PRC, PRC + BEVDistill, CALICO) that `cargo xtask table --robustness` prints.

use std::fmt::Write as _;
use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;
use serde::Serialize;
use serde::de::DeserializeOwned;

use calico_io::{io_err, write_atomic};

use crate::error::{Error, Result};
use crate::harness::{AttackReport, CeTable, CorruptionReport};

/// Writes a report as pretty JSON, atomically.
pub fn save_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::Json {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(write_atomic(path, text.as_bytes())?)
}

/// Reads a report written by [`save_json`].
pub fn load_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(io_err("read", path))?;
    serde_json::from_str(&text).map_err(|e| Error::Json {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The attack as a Markdown table: one row per budget and the mean.
pub fn attack_markdown(r: &AttackReport) -> String {
    let mut s = format!(
        "## LiDAR spoofing attack: {}\n\nSpoofed car {} m ahead, insertion {}; success: car score >= {} \
         within {} m. {} frames attacked ({} skipped: object at the target; {} skipped: car already detected \
         there); {} traces in the library.\n\n| points K | frames | successes | ASR % | mean trace points | \
         spoofed points kept by the voxelisation | mean best car score |\n\
         |---:|---:|---:|---:|---:|---:|---:|\n",
        r.model,
        r.config.distance_ahead_m,
        r.config.insertion.name(),
        r.config.score_threshold,
        r.config.success_radius_m,
        r.frames_used.len(),
        r.skipped_occupied.len(),
        r.skipped_clean_detection.len(),
        r.library_traces
    );
    for b in &r.budgets {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:.1} | {} | {:.3} |",
            b.budget,
            b.frames,
            b.successes,
            100.0 * b.asr,
            b.mean_trace_points,
            b.mean_spoofed_points_kept
                .map(|n| format!("{n:.1}"))
                .unwrap_or_else(|| "–".into()),
            b.mean_best_car_score
        );
    }
    let _ = writeln!(
        s,
        "| mean | | | {:.1} | | | |\n\nmean best car score at the target on the clean frames: {:.3}\n\nwall time {:.1} s",
        100.0 * r.mean_asr,
        r.clean_mean_best_car_score,
        r.wall_s
    );
    s
}

/// The corruption sweep as a Markdown table (NDS per severity, and CE when a reference is given).
pub fn corrupt_markdown(r: &CorruptionReport, ce: Option<&CeTable>) -> String {
    let sev: Vec<String> = r.config.severities.iter().map(|s| format!("s{s}")).collect();
    let mut s = format!(
        "## Common corruptions: {}\n\nClean NDS {:.4} on {} frames (seed {}).\n\n| corruption | {} | mean | CE % |\n|---|{}---:|---:|\n",
        r.model,
        r.clean_nds,
        r.frames.len(),
        r.config.seed,
        sev.join(" | "),
        "---:|".repeat(sev.len())
    );
    for row in &r.results {
        let vals: Vec<String> = row.nds.iter().map(|v| format!("{v:.4}")).collect();
        let mean = row.nds.iter().sum::<f64>() / row.nds.len().max(1) as f64;
        let ce_v = ce
            .and_then(|t| t.rows.iter().find(|c| c.corruption == row.corruption))
            .map(|c| format!("{:.1}", 100.0 * c.ce))
            .unwrap_or_else(|| "–".into());
        let _ = writeln!(
            s,
            "| {} | {} | {mean:.4} | {ce_v} |",
            row.corruption.name(),
            vals.join(" | ")
        );
    }
    if let Some(t) = ce {
        let _ = writeln!(
            s,
            "\nmCE {:.1} % against {} (= 100 %).",
            100.0 * t.mce,
            t.reference
        );
        if !t.undefined.is_empty() {
            let names: Vec<&str> = t.undefined.iter().map(|c| c.name()).collect();
            let _ = writeln!(
                s,
                "CE undefined (reference NDS 1 at every severity), left out: {}.",
                names.join(", ")
            );
        }
    }
    if !r.not_applicable.is_empty() {
        let names: Vec<&str> = r.not_applicable.iter().map(|c| c.name()).collect();
        let _ = writeln!(s, "\nNot applicable (no camera images): {}.", names.join(", "));
    }
    let _ = writeln!(s, "\nwall time {:.1} s", r.wall_s);
    s
}

/// One method of the robustness comparison.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobustnessRow {
    /// The method (`Rand. Init.`, `PRC`, `PRC + BEVDistill`, `CALICO`).
    pub method: String,
    /// The method its ΔASR and CE are measured against (its modality's Rand. Init. row; itself for that row).
    pub reference: String,
    /// Its attack result (model fine-tuned with 50 % labels in the paper).
    pub attack: Option<AttackReport>,
    /// Its corruption errors against Rand. Init. (10 % labels in the paper).
    pub ce: Option<CeTable>,
}

/// The robustness comparison as Markdown: ASR per budget, mean ASR, its relative change against the row's
/// reference row, mCE.
pub fn robustness_markdown(rows: &[RobustnessRow]) -> String {
    let budgets: Vec<usize> = rows
        .iter()
        .find_map(|r| r.attack.as_ref())
        .map(|a| a.budgets.iter().map(|b| b.budget).collect())
        .unwrap_or_default();
    let heads: Vec<String> = budgets.iter().map(|k| format!("ASR@{k} %")).collect();
    let mut s = format!(
        "| method | {} | mean ASR % | ΔASR vs reference % | spoofed points kept (per K) | best car score at the target (clean → attacked) | mCE % |\n|---|{}---:|---:|---:|---:|---:|\n",
        heads.join(" | "),
        "---:|".repeat(heads.len())
    );
    for r in rows {
        let base = rows
            .iter()
            .find(|b| b.method == r.reference)
            .and_then(|b| b.attack.as_ref())
            .map(|a| a.mean_asr);
        let cells: Vec<String> = budgets
            .iter()
            .map(|k| {
                r.attack
                    .as_ref()
                    .and_then(|a| a.budgets.iter().find(|b| b.budget == *k))
                    .map(|b| format!("{:.1}", 100.0 * b.asr))
                    .unwrap_or_else(|| "–".into())
            })
            .collect();
        let mean = r
            .attack
            .as_ref()
            .map(|a| format!("{:.1}", 100.0 * a.mean_asr))
            .unwrap_or("–".into());
        let delta = match (r.attack.as_ref(), base) {
            (Some(a), Some(b)) if b > 0.0 => format!("{:+.1}", 100.0 * (a.mean_asr - b) / b),
            _ => "–".into(),
        };
        let best = r
            .attack
            .as_ref()
            .filter(|a| !a.budgets.is_empty())
            .map(|a| {
                let sum: f64 = a.budgets.iter().map(|b| b.mean_best_car_score).sum();
                format!(
                    "{:.3} → {:.3}",
                    a.clean_mean_best_car_score,
                    sum / a.budgets.len() as f64
                )
            })
            .unwrap_or("–".into());
        let kept = r
            .attack
            .as_ref()
            .and_then(|a| {
                a.budgets
                    .iter()
                    .map(|b| b.mean_spoofed_points_kept.map(|n| format!("{n:.0}")))
                    .collect::<Option<Vec<_>>>()
            })
            .map(|v| v.join(" / "))
            .unwrap_or("–".into());
        let mce =
            r.ce.as_ref()
                .map(|c| format!("{:.1}", 100.0 * c.mce))
                .unwrap_or("–".into());
        let _ = writeln!(
            s,
            "| {} | {} | {mean} | {delta} | {kept} | {best} | {mce} |",
            r.method,
            cells.join(" | ")
        );
    }
    s
}

const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

fn font_available() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        FONT_PATHS.iter().any(|path| {
            std::fs::read(path).is_ok_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        })
    })
}

/// One named curve.
pub type Curve = (String, Vec<(f64, f64)>);

/// Draws `curves` (with markers) into a PNG at `path`, atomically. Without a system font the curves are drawn
/// without text rather than failing.
pub fn plot_curves(path: &Path, title: &str, axes: (&str, &str), curves: &[Curve]) -> Result<()> {
    let err = |e: String| Error::Plot {
        path: path.to_path_buf(),
        reason: e,
    };
    let pts = curves
        .iter()
        .flat_map(|c| c.1.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let (x1, pad) = (x1.max(x0 + 1e-6), ((y1 - y0) * 0.08).max(0.02));
    // Rates and scores start at 0: keep the axis there when nothing is negative.
    let y_lo = if y0 >= 0.0 { 0.0 } else { y0 - pad };
    let text = font_available();
    calico_io::replace_atomic(path, |tmp| {
        let root = BitMapBackend::new(tmp, (960, 560)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut b = ChartBuilder::on(&root);
        b.margin(14);
        if text {
            b.caption(title, ("sans-serif", 22))
                .x_label_area_size(38)
                .y_label_area_size(58);
        }
        let mut chart = b
            .build_cartesian_2d(x0..x1, y_lo..(y1 + pad))
            .map_err(|e| err(e.to_string()))?;
        if text {
            chart
                .configure_mesh()
                .x_desc(axes.0)
                .y_desc(axes.1)
                .draw()
                .map_err(|e| err(e.to_string()))?;
        }
        for (i, (name, points)) in curves.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let pts: Vec<(f64, f64)> = points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            let drawn = chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?;
            if text {
                drawn
                    .label(name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
            }
            chart
                .draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))
                .map_err(|e| err(e.to_string()))?;
        }
        if text {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| err(e.to_string()))?;
        }
        root.present().map_err(|e| err(e.to_string()))
    })
}

/// ASR (%) against the budget, one curve per report.
pub fn attack_curves(reports: &[(&str, &AttackReport)]) -> Vec<Curve> {
    reports
        .iter()
        .map(|(name, r)| {
            let pts = r
                .budgets
                .iter()
                .map(|b| (b.budget as f64, 100.0 * b.asr))
                .collect();
            (name.to_string(), pts)
        })
        .collect()
}

/// NDS against the severity (0 = clean), one curve per corruption.
pub fn corruption_curves(r: &CorruptionReport) -> Vec<Curve> {
    r.results
        .iter()
        .map(|c| {
            let mut pts = vec![(0.0, r.clean_nds)];
            pts.extend(
                r.config
                    .severities
                    .iter()
                    .zip(&c.nds)
                    .map(|(s, v)| (f64::from(*s), *v)),
            );
            (c.corruption.name().to_string(), pts)
        })
        .collect()
}
