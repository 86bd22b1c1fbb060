//! Paired differences between table rows, the test of the paper's claims that the table reports.
//!
//! Two rows fine-tuned with the same seed see the same labelled scenes in the same order with the same
//! augmentation draws, so most of the seed-to-seed spread is shared and cancels in their difference: the
//! comparison is the per-seed difference `a − b`, its mean, Student's t = mean / (std / √n) with n − 1
//! degrees of freedom and the two-sided p-value. Only seeds present in both rows count.

use serde::Serialize;

use crate::config::Task;
use crate::table::{Row, TableConfig};
use crate::table_report::CellResult;

/// The comparisons reported when both rows are in the table, as (a, b) for `a − b`: the paper's ordering
/// (CALICO ≥ PRC > Rand. Init.), PRC against the other LiDAR pre-trainings, CALICO against the other fused
/// initialisations, and RAD's part, with and without a LiDAR branch.
pub const COMPARISONS: [(Row, Row); 10] = [
    (Row::Prc, Row::RandLidar),
    (Row::Prc, Row::PointContrast),
    (Row::Prc, Row::PlrcGrid),
    (Row::Calico, Row::Prc),
    (Row::Calico, Row::RandFusion),
    (Row::Calico, Row::PrcBevDistill),
    (Row::Calico, Row::SimIpu),
    (Row::Calico, Row::PrcRandCamera),
    (Row::PrcRandCamera, Row::Prc),
    (Row::RadCamera, Row::RandCamera),
];

/// A table metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// nuScenes detection score (detection).
    Nds,
    /// Mean average precision (detection).
    Map,
    /// Mean IoU of the map classes (segmentation).
    Miou,
}

impl Metric {
    /// The metrics of a task.
    pub fn of(task: Task) -> &'static [Metric] {
        match task {
            Task::Detection => &[Metric::Nds, Metric::Map],
            Task::Segmentation => &[Metric::Miou],
        }
    }

    /// The name in the paper's tables.
    pub fn label(self) -> &'static str {
        match self {
            Metric::Nds => "NDS",
            Metric::Map => "mAP",
            Metric::Miou => "mIoU",
        }
    }

    fn value(self, c: &CellResult) -> Option<f64> {
        match self {
            Metric::Nds => c.nds,
            Metric::Map => c.map,
            Metric::Miou => c.miou,
        }
    }

    fn task(self) -> Task {
        match self {
            Metric::Nds | Metric::Map => Task::Detection,
            Metric::Miou => Task::Segmentation,
        }
    }
}

/// One paired comparison `a − b` at one label fraction and metric.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairedDiff {
    /// The row subtracted from.
    pub a: Row,
    /// The row subtracted.
    pub b: Row,
    /// Label fraction.
    pub fraction: f64,
    /// Metric.
    pub metric: Metric,
    /// Seeds present in both rows, ascending.
    pub seeds: Vec<u64>,
    /// `a − b` per seed (same order as `seeds`; metric units, not ×100).
    pub diffs: Vec<f64>,
    /// Mean of `diffs`.
    pub mean: f64,
    /// Sample standard deviation of `diffs` (n − 1; 0 for one seed).
    pub std: f64,
    /// Student's t (`None` for fewer than two seeds or no spread).
    pub t: Option<f64>,
    /// Two-sided p-value of `t` with n − 1 degrees of freedom.
    pub p_two_sided: Option<f64>,
}

/// Every comparison of [`COMPARISONS`] whose rows are both in `cfg` and share at least one finished seed, per
/// label fraction and metric, in comparison, fraction and metric order.
pub fn paired_diffs(cfg: &TableConfig, cells: &[CellResult]) -> Vec<PairedDiff> {
    let mut out = Vec::new();
    let pick = |row: Row, fraction: f64, metric: Metric, seed: u64| {
        cells
            .iter()
            .find(|c| c.row == row && c.task == metric.task() && c.fraction == fraction && c.seed == seed)
            .and_then(|c| metric.value(c))
    };
    for (a, b) in COMPARISONS {
        if !cfg.rows.contains(&a) || !cfg.rows.contains(&b) {
            continue;
        }
        for &fraction in &cfg.fractions {
            for &task in &cfg.tasks {
                for &metric in Metric::of(task) {
                    let mut seeds: Vec<u64> = cfg.seeds.clone();
                    seeds.sort_unstable();
                    seeds.dedup();
                    let pairs: Vec<(u64, f64)> = seeds
                        .into_iter()
                        .filter_map(|s| {
                            Some((s, pick(a, fraction, metric, s)? - pick(b, fraction, metric, s)?))
                        })
                        .collect();
                    if pairs.is_empty() {
                        continue;
                    }
                    let diffs: Vec<f64> = pairs.iter().map(|p| p.1).collect();
                    let Some((mean, std)) = crate::table_report::mean_std(&diffs) else {
                        continue;
                    };
                    let n = diffs.len() as f64;
                    let t = (diffs.len() > 1 && std > 0.0).then(|| mean / (std / n.sqrt()));
                    out.push(PairedDiff {
                        a,
                        b,
                        fraction,
                        metric,
                        seeds: pairs.iter().map(|p| p.0).collect(),
                        diffs,
                        mean,
                        std,
                        t,
                        p_two_sided: t.map(|t| student_t_two_sided_p(t, n - 1.0)),
                    });
                }
            }
        }
    }
    out
}

/// The Markdown section of the paired differences (empty when there are none).
pub fn paired_markdown(diffs: &[PairedDiff]) -> String {
    if diffs.is_empty() {
        return String::new();
    }
    let mut s = String::from(
        "\nPaired differences, a − b at the same fine-tune seed (×100; t = mean / (std / √n) with n − 1 degrees \
         of freedom, two-sided p; per seed in seed order):\n\n\
         | a − b | labels | metric | n | mean | t | p | per seed |\n|---|---|---|---:|---:|---:|---:|---|\n",
    );
    for d in diffs {
        let per_seed: Vec<String> = d.diffs.iter().map(|v| format!("{:+.2}", 100.0 * v)).collect();
        s.push_str(&format!(
            "| {} − {} | {}% | {} | {} | {:+.2} | {} | {} | {} |\n",
            d.a.label(),
            d.b.label(),
            100.0 * d.fraction,
            d.metric.label(),
            d.diffs.len(),
            100.0 * d.mean,
            d.t.map_or_else(|| "–".to_string(), |t| format!("{t:.2}")),
            d.p_two_sided.map_or_else(|| "–".to_string(), format_p),
            per_seed.join(", ")
        ));
    }
    s
}

fn format_p(p: f64) -> String {
    if p < 0.001 {
        "< 0.001".to_string()
    } else {
        format!("{p:.3}")
    }
}

/// Two-sided p-value of Student's t with `df` degrees of freedom: P(|T| ≥ |t|) = I_{df/(df+t²)}(df/2, 1/2).
pub fn student_t_two_sided_p(t: f64, df: f64) -> f64 {
    if !t.is_finite() {
        return if t.is_nan() { f64::NAN } else { 0.0 };
    }
    regularized_incomplete_beta(df / (df + t * t), 0.5 * df, 0.5)
}

/// The regularized incomplete beta function I_x(a, b), by its continued fraction (modified Lentz), on the side
/// where it converges fast.
fn regularized_incomplete_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    if x < (a + 1.0) / (a + b + 2.0) {
        ln_front.exp() * beta_continued_fraction(x, a, b) / a
    } else {
        1.0 - ln_front.exp() * beta_continued_fraction(1.0 - x, b, a) / b
    }
}

fn beta_continued_fraction(x: f64, a: f64, b: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let clamp = |v: f64| if v.abs() < TINY { TINY } else { v };
    let mut c = 1.0;
    let mut d = 1.0 / clamp(1.0 - (a + b) * x / (a + 1.0));
    let mut h = d;
    for m in 1..=300 {
        let m = f64::from(m);
        let even = m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m));
        d = 1.0 / clamp(1.0 + even * d);
        c = clamp(1.0 + even / c);
        h *= d * c;
        let odd = -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0));
        d = 1.0 / clamp(1.0 + odd * d);
        c = clamp(1.0 + odd / c);
        let step = d * c;
        h *= step;
        if (step - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, nine coefficients; relative error below 1e-13 on the arguments used).
fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const COEF: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x) Γ(1 − x) = π / sin(πx).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut sum = COEF[0];
    for (i, c) in COEF.iter().enumerate().skip(1) {
        sum += c / (x + i as f64);
    }
    let t = x + G + 0.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_sided_p_of_students_t_matches_the_printed_tables() {
        // Critical values of the two-sided 5 % and 1 % tests (any statistics textbook's t table).
        for (t, df, p) in [
            (12.706, 1.0, 0.05),
            (4.303, 2.0, 0.05),
            (3.182, 3.0, 0.05),
            (2.776, 4.0, 0.05),
            (2.262, 9.0, 0.05),
            (9.925, 2.0, 0.01),
            (4.604, 4.0, 0.01),
            (1.960, 1e6, 0.05),
        ] {
            let got = student_t_two_sided_p(t, df);
            assert!(
                (got - p).abs() < 2e-4 * p.max(0.01) / 0.01,
                "t {t} df {df}: {got} vs {p}"
            );
            assert_eq!(student_t_two_sided_p(-t, df), got, "symmetric in t");
        }
        // df = 1 is the Cauchy distribution: P(|T| >= 1) = 1/2 exactly; t = 0 gives p = 1.
        assert!((student_t_two_sided_p(1.0, 1.0) - 0.5).abs() < 1e-12);
        assert!((student_t_two_sided_p(0.0, 3.0) - 1.0).abs() < 1e-12);
        assert_eq!(student_t_two_sided_p(f64::INFINITY, 3.0), 0.0);
        // ln Γ at integers and at 1/2 (Γ(1/2) = √π).
        assert!((ln_gamma(5.0) - 24f64.ln()).abs() < 1e-12);
        assert!((ln_gamma(0.5) - std::f64::consts::PI.sqrt().ln()).abs() < 1e-12);
        assert!((ln_gamma(0.25) - 3.625_609_908_221_908_f64.ln()).abs() < 1e-12);
    }

    fn cell(row: Row, task: Task, seed: u64, nds: f64, map: f64) -> CellResult {
        CellResult {
            row,
            task,
            fraction: 0.05,
            seed,
            nds: (task == Task::Detection).then_some(nds),
            map: (task == Task::Detection).then_some(map),
            miou: (task == Task::Segmentation).then_some(nds),
            train_s: 1.0,
            eval_s: 1.0,
            last_loss: None,
        }
    }

    #[test]
    fn paired_differences_pair_by_seed_and_skip_seeds_one_row_lacks() {
        let mut cfg = TableConfig::tiny();
        cfg.rows = vec![Row::RandLidar, Row::Prc, Row::Calico];
        cfg.fractions = vec![0.05];
        cfg.tasks = vec![Task::Detection, Task::Segmentation];
        cfg.seeds = vec![0, 1, 2, 3];
        let det = Task::Detection;
        let cells = vec![
            cell(Row::RandLidar, det, 0, 0.20, 0.10),
            cell(Row::RandLidar, det, 1, 0.30, 0.20),
            cell(Row::RandLidar, det, 2, 0.25, 0.30),
            cell(Row::Prc, det, 0, 0.21, 0.12),
            cell(Row::Prc, det, 1, 0.33, 0.21),
            cell(Row::Prc, det, 2, 0.28, 0.30),
            cell(Row::Prc, det, 3, 0.50, 0.50),
            cell(Row::Calico, Task::Segmentation, 0, 0.4, 0.0),
        ];
        let diffs = paired_diffs(&cfg, &cells);
        // PRC − Rand. Init. (L) in NDS and mAP; CALICO − PRC has no seed in common (CALICO has only seg).
        assert_eq!(diffs.len(), 2, "{diffs:?}");
        let nds = &diffs[0];
        assert_eq!(
            (nds.a, nds.b, nds.metric),
            (Row::Prc, Row::RandLidar, Metric::Nds)
        );
        assert_eq!(nds.seeds, vec![0, 1, 2], "seed 3 has no Rand. Init. cell");
        let want = [0.01, 0.03, 0.03];
        for (got, want) in nds.diffs.iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "{:?}", nds.diffs);
        }
        let mean = 0.07 / 3.0;
        assert!((nds.mean - mean).abs() < 1e-12);
        let std = ((0.01f64 - mean).powi(2) + 2.0 * (0.03 - mean).powi(2)).sqrt() / 2f64.sqrt();
        assert!((nds.std - std).abs() < 1e-12);
        let t = mean / (std / 3f64.sqrt());
        assert!((nds.t.unwrap() - t).abs() < 1e-9);
        assert!(nds.p_two_sided.unwrap() > 0.01 && nds.p_two_sided.unwrap() < 0.2);
        // The mAP differences have a zero and no common sign; a one-seed or spread-free difference has no t.
        assert_eq!(diffs[1].metric, Metric::Map);
        let md = paired_markdown(&diffs);
        assert!(
            md.contains(&format!(
                "| PRC (L) − Rand. Init. (L) | 5% | NDS | 3 | +2.33 | {t:.2} |"
            )),
            "{md}"
        );
        assert!(md.contains("| +1.00, +3.00, +3.00 |"), "{md}");
        let one = paired_diffs(&cfg, &cells[..4]);
        assert_eq!(
            (one[0].seeds.len(), one[0].t, one[0].p_two_sided),
            (1, None, None)
        );
        assert!(paired_markdown(&one).contains("| 1 | +1.00 | – | – | +1.00 |"));
        assert_eq!(paired_markdown(&[]), "");
    }
}
