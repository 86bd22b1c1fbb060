//! Paired differences between table rows, the test of the paper's claims that the table reports.
//!
//! Two rows fine-tuned with the same seed see the same labelled scenes in the same order with the same
//! augmentation draws, so most of the seed-to-seed spread is shared and cancels in their difference: the
//! comparison is the per-seed difference `a − b`, its mean, Student's t = mean / (std / √n) with n − 1
//! degrees of freedom and the two-sided p-value. Only seeds present in both rows count.

use serde::Serialize;

use calico_finetune::Task;

use crate::config::{Row, TableConfig};
use crate::report::CellResult;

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
}

/// The statistics of one paired comparison: the per-seed differences `a − b` and Student's t test of their mean.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairedStats {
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

impl PairedStats {
    /// The statistics of `(seed, a − b)` pairs (in seed order); `None` when there are none.
    pub fn from_pairs(pairs: &[(u64, f64)]) -> Option<Self> {
        let diffs: Vec<f64> = pairs.iter().map(|p| p.1).collect();
        let (mean, std) = crate::report::mean_std(&diffs)?;
        let n = diffs.len() as f64;
        let t = (diffs.len() > 1 && std > 0.0).then(|| mean / (std / n.sqrt()));
        Some(PairedStats {
            seeds: pairs.iter().map(|p| p.0).collect(),
            diffs,
            mean,
            std,
            t,
            p_two_sided: t.map(|t| student_t_two_sided_p(t, n - 1.0)),
        })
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
    /// The per-seed differences and their test.
    #[serde(flatten)]
    pub stats: PairedStats,
}

/// One paired comparison `a − b` of one class's AP (detection) or best IoU (segmentation).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClassPairedDiff {
    /// The row subtracted from.
    pub a: Row,
    /// The row subtracted.
    pub b: Row,
    /// Label fraction.
    pub fraction: f64,
    /// Task (detection: AP; segmentation: IoU).
    pub task: Task,
    /// Class name.
    pub class: String,
    /// The per-seed differences and their test.
    #[serde(flatten)]
    pub stats: PairedStats,
}

/// The comparisons of [`COMPARISONS`] whose rows are both in `cfg`.
fn present(cfg: &TableConfig) -> impl Iterator<Item = (Row, Row)> + '_ {
    COMPARISONS
        .into_iter()
        .filter(|(a, b)| cfg.rows.contains(a) && cfg.rows.contains(b))
}

/// The table's seeds, ascending and without repeats.
fn sorted_seeds(cfg: &TableConfig) -> Vec<u64> {
    let mut seeds = cfg.seeds.clone();
    seeds.sort_unstable();
    seeds.dedup();
    seeds
}

/// The finished cell of `(row, task, fraction, seed)`.
fn find(cells: &[CellResult], row: Row, task: Task, fraction: f64, seed: u64) -> Option<&CellResult> {
    cells
        .iter()
        .find(|c| c.row == row && c.task == task && c.fraction == fraction && c.seed == seed)
}

/// Every comparison of [`COMPARISONS`] whose rows are both in `cfg` and share at least one finished seed, per
/// label fraction and metric, in comparison, fraction and metric order.
pub fn paired_diffs(cfg: &TableConfig, cells: &[CellResult]) -> Vec<PairedDiff> {
    let seeds = sorted_seeds(cfg);
    let mut out = Vec::new();
    for (a, b) in present(cfg) {
        for &fraction in &cfg.fractions {
            for &task in &cfg.tasks {
                for &metric in Metric::of(task) {
                    let value = |row: Row, seed: u64| metric.value(find(cells, row, task, fraction, seed)?);
                    let pairs: Vec<(u64, f64)> = seeds
                        .iter()
                        .filter_map(|&s| Some((s, value(a, s)? - value(b, s)?)))
                        .collect();
                    if let Some(stats) = PairedStats::from_pairs(&pairs) {
                        out.push(PairedDiff {
                            a,
                            b,
                            fraction,
                            metric,
                            stats,
                        });
                    }
                }
            }
        }
    }
    out
}

/// The per-class paired differences of every comparison [`paired_diffs`] reports, per label fraction and task:
/// one per class of row `a`'s cells (in their evaluation order) that both rows have at a common seed. Where the
/// table's headline metric averages classes of very different difficulty, these show which classes move.
pub fn per_class_paired_diffs(cfg: &TableConfig, cells: &[CellResult]) -> Vec<ClassPairedDiff> {
    let seeds = sorted_seeds(cfg);
    let mut out = Vec::new();
    for (a, b) in present(cfg) {
        for &fraction in &cfg.fractions {
            for &task in &cfg.tasks {
                let cell = |row: Row, seed: u64| find(cells, row, task, fraction, seed);
                let classes: Vec<String> = seeds
                    .iter()
                    .filter_map(|&s| cell(a, s))
                    .find(|c| !c.per_class.is_empty())
                    .map(|c| c.per_class.iter().map(|v| v.class.clone()).collect())
                    .unwrap_or_default();
                for class in classes {
                    let value = |row: Row, seed: u64| {
                        let c = cell(row, seed)?;
                        c.per_class.iter().find(|v| v.class == class).map(|v| v.value)
                    };
                    let pairs: Vec<(u64, f64)> = seeds
                        .iter()
                        .filter_map(|&s| Some((s, value(a, s)? - value(b, s)?)))
                        .collect();
                    if let Some(stats) = PairedStats::from_pairs(&pairs) {
                        out.push(ClassPairedDiff {
                            a,
                            b,
                            fraction,
                            task,
                            class,
                            stats,
                        });
                    }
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
        let d_stats = &d.stats;
        let per_seed: Vec<String> = d_stats
            .diffs
            .iter()
            .map(|v| format!("{:+.2}", 100.0 * v))
            .collect();
        s.push_str(&format!(
            "| {} − {} | {}% | {} | {} | {:+.2} | {} | {} | {} |\n",
            d.a.label(),
            d.b.label(),
            100.0 * d.fraction,
            d.metric.label(),
            d_stats.diffs.len(),
            100.0 * d_stats.mean,
            d_stats.t.map_or_else(|| "–".to_string(), |t| format!("{t:.2}")),
            d_stats.p_two_sided.map_or_else(|| "–".to_string(), format_p),
            per_seed.join(", ")
        ));
    }
    s
}

/// The Markdown section of the per-class paired differences (empty when there are none): per task a table with
/// a line per comparison and label fraction and a column per class, each entry the mean a − b (×100) and its
/// two-sided p.
pub fn per_class_markdown(diffs: &[ClassPairedDiff]) -> String {
    let mut s = String::new();
    for task in [Task::Detection, Task::Segmentation] {
        let of_task: Vec<&ClassPairedDiff> = diffs.iter().filter(|d| d.task == task).collect();
        let mut classes: Vec<&str> = Vec::new();
        let mut groups: Vec<(Row, Row, f64)> = Vec::new();
        for d in &of_task {
            if !classes.contains(&d.class.as_str()) {
                classes.push(&d.class);
            }
            if !groups.contains(&(d.a, d.b, d.fraction)) {
                groups.push((d.a, d.b, d.fraction));
            }
        }
        if groups.is_empty() {
            continue;
        }
        let what = match task {
            Task::Detection => "AP",
            Task::Segmentation => "IoU (best over the thresholds)",
        };
        s.push_str(&format!(
            "\nPer-class {what}, a − b at the same fine-tune seed (×100: mean, and in brackets the two-sided p of \
             the paired t test):\n\n| a − b | labels | n | {} |\n|---|---|---:|{}\n",
            classes.join(" | "),
            "---:|".repeat(classes.len())
        ));
        for (a, b, fraction) in groups {
            let group: Vec<&&ClassPairedDiff> = of_task
                .iter()
                .filter(|d| d.a == a && d.b == b && d.fraction == fraction)
                .collect();
            let n = group.iter().map(|d| d.stats.diffs.len()).max().unwrap_or(0);
            let entries: Vec<String> = classes
                .iter()
                .map(|&c| {
                    group.iter().find(|d| d.class == c).map_or_else(
                        || "–".to_string(),
                        |d| {
                            let p = d.stats.p_two_sided.map_or_else(|| "–".to_string(), format_p);
                            format!("{:+.1} ({p})", 100.0 * d.stats.mean)
                        },
                    )
                })
                .collect();
            s.push_str(&format!(
                "| {} − {} | {}% | {n} | {} |\n",
                a.label(),
                b.label(),
                100.0 * fraction,
                entries.join(" | ")
            ));
        }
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
            per_class: Vec::new(),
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
        assert_eq!(nds.stats.seeds, vec![0, 1, 2], "seed 3 has no Rand. Init. cell");
        let want = [0.01, 0.03, 0.03];
        for (got, want) in nds.stats.diffs.iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "{:?}", nds.stats.diffs);
        }
        let mean = 0.07 / 3.0;
        assert!((nds.stats.mean - mean).abs() < 1e-12);
        let std = ((0.01f64 - mean).powi(2) + 2.0 * (0.03 - mean).powi(2)).sqrt() / 2f64.sqrt();
        assert!((nds.stats.std - std).abs() < 1e-12);
        let t = mean / (std / 3f64.sqrt());
        assert!((nds.stats.t.unwrap() - t).abs() < 1e-9);
        assert!(nds.stats.p_two_sided.unwrap() > 0.01 && nds.stats.p_two_sided.unwrap() < 0.2);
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
            (one[0].stats.seeds.len(), one[0].stats.t, one[0].stats.p_two_sided),
            (1, None, None)
        );
        assert!(paired_markdown(&one).contains("| 1 | +1.00 | – | – | +1.00 |"));
        assert_eq!(paired_markdown(&[]), "");
    }

    fn with_classes(mut c: CellResult, values: &[(&str, f64)]) -> CellResult {
        c.per_class = values
            .iter()
            .map(|&(class, value)| crate::report::ClassValue {
                class: class.to_string(),
                value,
            })
            .collect();
        c
    }

    #[test]
    fn per_class_differences_follow_row_a_classes_and_pair_by_seed() {
        let mut cfg = TableConfig::tiny();
        cfg.rows = vec![Row::RandLidar, Row::Prc];
        cfg.fractions = vec![0.05];
        cfg.tasks = vec![Task::Detection, Task::Segmentation];
        cfg.seeds = vec![2, 0, 1];
        let (det, seg) = (Task::Detection, Task::Segmentation);
        let cells = vec![
            with_classes(
                cell(Row::Prc, det, 0, 0.2, 0.2),
                &[("car", 0.50), ("pedestrian", 0.40)],
            ),
            with_classes(
                cell(Row::Prc, det, 1, 0.2, 0.2),
                &[("car", 0.55), ("pedestrian", 0.44)],
            ),
            with_classes(
                cell(Row::Prc, det, 2, 0.2, 0.2),
                &[("car", 0.60), ("pedestrian", 0.30)],
            ),
            // Rand. Init. has no pedestrian at seed 1 and no cell at seed 2.
            with_classes(
                cell(Row::RandLidar, det, 0, 0.2, 0.2),
                &[("pedestrian", 0.30), ("car", 0.45)],
            ),
            with_classes(cell(Row::RandLidar, det, 1, 0.2, 0.2), &[("car", 0.52)]),
            with_classes(cell(Row::Prc, seg, 0, 0.3, 0.0), &[("drivable_area", 0.7)]),
            with_classes(cell(Row::RandLidar, seg, 0, 0.3, 0.0), &[("drivable_area", 0.6)]),
        ];
        let diffs = per_class_paired_diffs(&cfg, &cells);
        let got: Vec<(Task, &str, &[u64])> = diffs
            .iter()
            .map(|d| (d.task, d.class.as_str(), d.stats.seeds.as_slice()))
            .collect();
        assert_eq!(
            got,
            vec![
                (det, "car", &[0u64, 1][..]),
                (det, "pedestrian", &[0][..]),
                (seg, "drivable_area", &[0][..]),
            ],
            "classes in row a's order, seeds ascending and shared"
        );
        let car = &diffs[0].stats;
        assert!((car.diffs[0] - 0.05).abs() < 1e-12 && (car.diffs[1] - 0.03).abs() < 1e-12);
        assert!((car.mean - 0.04).abs() < 1e-12);
        let t = 0.04 / ((0.02f64 / 2f64.sqrt()) / 2f64.sqrt());
        assert!((car.t.unwrap() - t).abs() < 1e-9, "{car:?}");
        let md = per_class_markdown(&diffs);
        assert!(md.contains("| a − b | labels | n | car | pedestrian |"), "{md}");
        let p = format_p(car.p_two_sided.unwrap());
        assert!(
            md.contains(&format!(
                "| PRC (L) − Rand. Init. (L) | 5% | 2 | +4.0 ({p}) | +10.0 (–) |"
            )),
            "{md}"
        );
        assert!(md.contains("Per-class IoU"), "{md}");
        assert!(
            md.contains("| PRC (L) − Rand. Init. (L) | 5% | 1 | +10.0 (–) |"),
            "{md}"
        );
        // Cells without per-class values (Waymo, older tables) give no per-class section.
        let bare: Vec<CellResult> = cells
            .iter()
            .cloned()
            .map(|mut c| {
                c.per_class.clear();
                c
            })
            .collect();
        assert!(per_class_paired_diffs(&cfg, &bare).is_empty());
        assert_eq!(per_class_markdown(&[]), "");
    }
}
