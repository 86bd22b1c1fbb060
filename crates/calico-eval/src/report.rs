//! The JSON report of `cargo xtask eval`: headline metrics, per class, and per ego-distance band.

use std::path::Path;

use calico_data::nuscenes::{NuScenes, Split};
use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

use crate::boxes::{EvalSet, FilterCounts, load_eval_set};
use crate::detection::{DetectionMetrics, TpMetric, evaluate};
use crate::error::Result;
use crate::submission::read_results;

/// The distance bands of `per_distance`: `(name, min_m, max_m)`, half-open `[min, max)` on the xy distance from
/// the sample's LIDAR_TOP ego pose to the box centre.
pub const DISTANCE_BANDS: [(&str, f64, f64); 3] = [
    ("0-20", 0.0, 20.0),
    ("20-30", 20.0, 30.0),
    (">30", 30.0, f64::INFINITY),
];

/// The five TP errors by short name; a metric the benchmark skips for a class is left out.
#[derive(Debug, Clone, PartialEq)]
pub struct TpErrors(pub [f64; 5]);

impl Serialize for TpErrors {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let n = self.0.iter().filter(|v| !v.is_nan()).count();
        let mut map = s.serialize_map(Some(n))?;
        for m in TpMetric::ALL {
            let v = self.0[m as usize];
            if !v.is_nan() {
                map.serialize_entry(m.short_name(), &v)?;
            }
        }
        map.end()
    }
}

/// One class: AP (mean over the four thresholds), AP per threshold and its TP errors.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClassReport {
    /// Mean AP over 0.5/1/2/4 m.
    #[serde(rename = "AP")]
    pub ap: f64,
    /// AP at 0.5, 1, 2, 4 m.
    #[serde(rename = "AP_at_m")]
    pub ap_per_threshold: [f64; 4],
    /// The class's TP errors (cones: ATE, ASE; barriers: ATE, ASE, AOE).
    #[serde(flatten)]
    pub tp_errors: TpErrors,
}

/// Metrics of one distance band.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BandReport {
    /// mAP with GT and predictions restricted to the band.
    #[serde(rename = "mAP")]
    pub map: f64,
    /// NDS likewise.
    #[serde(rename = "NDS")]
    pub nds: f64,
    /// Class-mean TP errors likewise.
    pub tp_errors: TpErrors,
    /// GT boxes in the band (after the benchmark filters).
    pub num_gt: usize,
    /// Predictions in the band (after the benchmark filters).
    pub num_pred: usize,
}

/// The whole report, as `cargo xtask eval` prints it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// Mean AP.
    #[serde(rename = "mAP")]
    pub map: f64,
    /// nuScenes detection score.
    #[serde(rename = "NDS")]
    pub nds: f64,
    /// Class-mean TP errors.
    pub tp_errors: TpErrors,
    /// Class name → metrics, benchmark order.
    pub per_class: Ordered<ClassReport>,
    /// Band name → metrics (see [`DISTANCE_BANDS`]).
    pub per_distance: Ordered<BandReport>,
    /// Samples evaluated.
    pub samples: usize,
    /// GT boxes after each filter.
    pub gt_boxes: Counts,
    /// Predicted boxes after each filter.
    pub pred_boxes: Counts,
}

/// [`FilterCounts`] as JSON.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Counts {
    /// Loaded.
    pub total: usize,
    /// After the class range.
    pub after_distance: usize,
    /// After `num_pts == 0`.
    pub after_points: usize,
    /// After bicycle racks (what is evaluated).
    pub after_bike_racks: usize,
}

impl From<FilterCounts> for Counts {
    fn from(c: FilterCounts) -> Counts {
        Counts {
            total: c.total,
            after_distance: c.after_distance,
            after_points: c.after_points,
            after_bike_racks: c.after_bike_racks,
        }
    }
}

/// A JSON object with keys in a fixed order.
#[derive(Debug, Clone, PartialEq)]
pub struct Ordered<V>(pub Vec<(String, V)>);

impl<V: Serialize> Serialize for Ordered<V> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }
}

fn class_reports(m: &DetectionMetrics) -> Ordered<ClassReport> {
    Ordered(
        m.per_class
            .iter()
            .map(|c| {
                let r = ClassReport {
                    ap: c.ap,
                    ap_per_threshold: c.ap_per_threshold,
                    tp_errors: TpErrors(c.tp_errors),
                };
                (c.class.name().to_string(), r)
            })
            .collect(),
    )
}

/// Builds the report of a loaded set: the whole set, then each band of [`DISTANCE_BANDS`].
pub fn report(set: &EvalSet, gt: FilterCounts, pred: FilterCounts) -> Report {
    let all = evaluate(set);
    let bands = DISTANCE_BANDS
        .iter()
        .map(|&(name, lo, hi)| {
            let band = set.restricted_to_distance(lo, hi);
            let m = evaluate(&band);
            let r = BandReport {
                map: m.mean_ap,
                nds: m.nds,
                tp_errors: TpErrors(m.tp_errors),
                num_gt: band.samples.iter().map(|s| s.gt.len()).sum(),
                num_pred: band.samples.iter().map(|s| s.pred.len()).sum(),
            };
            (name.to_string(), r)
        })
        .collect();
    Report {
        map: all.mean_ap,
        nds: all.nds,
        tp_errors: TpErrors(all.tp_errors),
        per_class: class_reports(&all),
        per_distance: Ordered(bands),
        samples: set.samples.len(),
        gt_boxes: gt.into(),
        pred_boxes: pred.into(),
    }
}

/// Opens `<root>/<version>`, reads `results`, and evaluates it on `split` (an official split name or a key of
/// `<root>/<version>/splits.json`).
pub fn evaluate_results_file(root: &Path, version: &str, split: &str, results: &Path) -> Result<Report> {
    let nusc = NuScenes::open(root, version)?;
    let sub = read_results(results)?;
    let (set, gt, pred) = load_eval_set(&nusc, &Split::parse(split), &sub, results)?;
    Ok(report(&set, gt, pred))
}
