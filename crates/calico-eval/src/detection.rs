//! The nuScenes detection metrics (`eval/detection/algo.py`, `data_classes.py`): greedy matching by centre
//! distance, AP on the 101-point recall grid, the five TP errors at 2 m, mAP and NDS.

use calico_data::DetectionClass;
use rayon::prelude::*;

use crate::boxes::{EvalBox, EvalSet, yaw_of};
use crate::numeric::{NELEM, cummean, interp, mean, nanmean, recall_grid};

/// Matching thresholds on the xy centre distance (m).
pub const DIST_THS_M: [f64; 4] = [0.5, 1.0, 2.0, 4.0];
/// Index in [`DIST_THS_M`] of the threshold the TP errors use (2 m).
pub const DIST_TH_TP_INDEX: usize = 2;
/// Recalls at or below this are left out of AP and the TP errors.
pub const MIN_RECALL: f64 = 0.1;
/// Precision below this counts as 0 in AP.
pub const MIN_PRECISION: f64 = 0.1;
/// Weight of mAP in NDS.
pub const MEAN_AP_WEIGHT: f64 = 5.0;

/// The five true-positive error metrics, in the devkit's `TP_METRICS` order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TpMetric {
    /// ATE, `trans_err`: xy centre distance (m).
    Translation,
    /// ASE, `scale_err`: 1 − IoU of the aligned boxes.
    Scale,
    /// AOE, `orient_err`: smallest yaw difference (rad), period π for barriers.
    Orientation,
    /// AVE, `vel_err`: L2 of the velocity difference (m/s).
    Velocity,
    /// AAE, `attr_err`: 1 − attribute accuracy.
    Attribute,
}

impl TpMetric {
    /// All five, in order (index = position in the error arrays).
    pub const ALL: [TpMetric; 5] = [
        TpMetric::Translation,
        TpMetric::Scale,
        TpMetric::Orientation,
        TpMetric::Velocity,
        TpMetric::Attribute,
    ];

    /// The short name (`ATE`, ...).
    pub fn short_name(self) -> &'static str {
        ["ATE", "ASE", "AOE", "AVE", "AAE"][self as usize]
    }

    /// The devkit's name (`trans_err`, ...).
    pub fn devkit_name(self) -> &'static str {
        ["trans_err", "scale_err", "orient_err", "vel_err", "attr_err"][self as usize]
    }

    /// Whether the benchmark skips this metric for `class` (cones: attribute, velocity, orientation;
    /// barriers: attribute, velocity).
    pub fn skipped_for(self, class: DetectionClass) -> bool {
        match class {
            DetectionClass::TrafficCone => {
                matches!(
                    self,
                    TpMetric::Attribute | TpMetric::Velocity | TpMetric::Orientation
                )
            }
            DetectionClass::Barrier => matches!(self, TpMetric::Attribute | TpMetric::Velocity),
            _ => false,
        }
    }
}

/// The accumulated, interpolated curves of one class at one threshold (`DetectionMetricData`).
#[derive(Debug, Clone, PartialEq)]
pub struct MetricData {
    /// Precision on the recall grid.
    pub precision: [f64; NELEM],
    /// Confidence on the recall grid (0 past the highest recall reached).
    pub confidence: [f64; NELEM],
    /// The five TP error curves, in [`TpMetric::ALL`] order.
    pub tp_errors: [[f64; NELEM]; 5],
}

impl MetricData {
    /// `DetectionMetricData.no_predictions()`: precision and confidence 0, every error 1.
    pub fn no_predictions() -> MetricData {
        MetricData {
            precision: [0.0; NELEM],
            confidence: [0.0; NELEM],
            tp_errors: [[1.0; NELEM]; 5],
        }
    }

    /// Index of the highest recall reached: the last non-zero confidence (0 if none).
    pub fn max_recall_ind(&self) -> usize {
        self.confidence.iter().rposition(|&c| c != 0.0).unwrap_or(0)
    }
}

/// `angle_diff` then `abs`: Python's float `%` (the sign of the divisor), then a shift of (π, 2π] down.
fn yaw_diff(gt: f64, pred: f64, period: f64) -> f64 {
    let mut diff = (gt - pred + period / 2.0).rem_euclid(period) - period / 2.0;
    if diff > std::f64::consts::PI {
        diff -= 2.0 * std::f64::consts::PI;
    }
    diff.abs()
}

fn center_distance(gt: &EvalBox, pred: &EvalBox) -> f64 {
    let (dx, dy) = (
        pred.translation[0] - gt.translation[0],
        pred.translation[1] - gt.translation[1],
    );
    (dx * dx + dy * dy).sqrt()
}

/// `scale_iou`: IoU after aligning centres and yaw.
fn scale_iou(gt: &EvalBox, pred: &EvalBox) -> f64 {
    let min = [0, 1, 2].map(|k| gt.size[k].min(pred.size[k]));
    let inter = min[0] * min[1] * min[2];
    let union = gt.size[0] * gt.size[1] * gt.size[2] + pred.size[0] * pred.size[1] * pred.size[2] - inter;
    inter / union
}

/// The errors of one true positive, in [`TpMetric::ALL`] order.
fn match_errors(gt: &EvalBox, pred: &EvalBox, class: DetectionClass) -> [f64; 5] {
    let (dvx, dvy) = (
        pred.velocity[0] - gt.velocity[0],
        pred.velocity[1] - gt.velocity[1],
    );
    let period = if class == DetectionClass::Barrier {
        std::f64::consts::PI
    } else {
        2.0 * std::f64::consts::PI
    };
    let attr = if gt.attribute == 0 {
        f64::NAN
    } else {
        1.0 - f64::from(u8::from(gt.attribute == pred.attribute))
    };
    [
        center_distance(gt, pred),
        1.0 - scale_iou(gt, pred),
        yaw_diff(yaw_of(gt.rotation), yaw_of(pred.rotation), period),
        (dvx * dvx + dvy * dvy).sqrt(),
        attr,
    ]
}

/// `accumulate`: matches the predictions of `class` to its ground truth at `dist_th_m` and interpolates.
///
/// Predictions are taken in the set's flattening order and sorted as `sorted((score, idx))[::-1]`: descending
/// score, the later index first among equal scores. Each takes the nearest untaken GT of its class and sample
/// (strict `<`, so the first of equal distances), and is a TP if that distance is `< dist_th_m`.
pub fn accumulate(set: &EvalSet, class: DetectionClass, dist_th_m: f64) -> MetricData {
    let npos: usize = set
        .samples
        .iter()
        .map(|s| s.gt.iter().filter(|b| b.class == class).count())
        .sum();
    if npos == 0 {
        return MetricData::no_predictions();
    }
    let preds: Vec<(usize, &EvalBox)> = set
        .samples
        .iter()
        .enumerate()
        .flat_map(|(si, s)| s.pred.iter().filter(|b| b.class == class).map(move |b| (si, b)))
        .collect();
    let mut order: Vec<usize> = (0..preds.len()).collect();
    order.sort_unstable_by(|&a, &b| {
        preds[b]
            .1
            .score
            .partial_cmp(&preds[a].1.score)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(b.cmp(&a))
    });
    let mut taken: Vec<Vec<bool>> = set.samples.iter().map(|s| vec![false; s.gt.len()]).collect();
    let (mut tp, mut fp, mut conf) = (Vec::new(), Vec::new(), Vec::new());
    let mut match_conf = Vec::new();
    let mut errors: [Vec<f64>; 5] = Default::default();
    let (mut ntp, mut nfp) = (0u64, 0u64);
    for &k in &order {
        let (si, pred) = preds[k];
        let mut min_dist = f64::INFINITY;
        let mut best = None;
        for (gi, gt) in set.samples[si].gt.iter().enumerate() {
            if gt.class == class && !taken[si][gi] {
                let d = center_distance(gt, pred);
                if d < min_dist {
                    min_dist = d;
                    best = Some(gi);
                }
            }
        }
        match best {
            Some(gi) if min_dist < dist_th_m => {
                taken[si][gi] = true;
                ntp += 1;
                let e = match_errors(&set.samples[si].gt[gi], pred, class);
                for (list, v) in errors.iter_mut().zip(e) {
                    list.push(v);
                }
                match_conf.push(pred.score);
            }
            _ => nfp += 1,
        }
        tp.push(ntp as f64);
        fp.push(nfp as f64);
        conf.push(pred.score);
    }
    if match_conf.is_empty() {
        return MetricData::no_predictions();
    }
    curves(npos, &tp, &fp, &conf, &match_conf, &errors)
}

/// The interpolation half of `accumulate`, from the cumulative TP / FP counts.
fn curves(
    npos: usize,
    tp: &[f64],
    fp: &[f64],
    conf: &[f64],
    match_conf: &[f64],
    errors: &[Vec<f64>; 5],
) -> MetricData {
    let prec: Vec<f64> = tp.iter().zip(fp).map(|(t, f)| t / (f + t)).collect();
    let rec: Vec<f64> = tp.iter().map(|t| t / npos as f64).collect();
    let grid = recall_grid();
    let mut md = MetricData::no_predictions();
    interp(&grid, &rec, &prec, None, Some(0.0), &mut md.precision);
    interp(&grid, &rec, conf, None, Some(0.0), &mut md.confidence);
    let x: Vec<f64> = md.confidence.iter().rev().copied().collect();
    let xp: Vec<f64> = match_conf.iter().rev().copied().collect();
    for (curve, list) in md.tp_errors.iter_mut().zip(errors) {
        let fpv: Vec<f64> = cummean(list).into_iter().rev().collect();
        let mut out = [0.0; NELEM];
        interp(&x, &xp, &fpv, None, None, &mut out);
        out.reverse();
        *curve = out;
    }
    md
}

/// Index of the first recall bin counted by AP and the TP errors (`round(100 * min_recall) + 1` = 11).
fn first_index() -> usize {
    (100.0 * MIN_RECALL).round() as usize + 1
}

/// `calc_ap`: mean over bins 11..100 of `max(precision − 0.1, 0)`, divided by 0.9.
pub fn calc_ap(md: &MetricData) -> f64 {
    let p: Vec<f64> = md.precision[first_index()..]
        .iter()
        .map(|&p| {
            let v = p - MIN_PRECISION;
            if v < 0.0 { 0.0 } else { v }
        })
        .collect();
    mean(&p) / (1.0 - MIN_PRECISION)
}

/// `calc_tp`: mean of the error curve over bins 11..=max_recall_ind, or 1 when the highest recall is below
/// bin 11.
pub fn calc_tp(md: &MetricData, metric: TpMetric) -> f64 {
    let last = md.max_recall_ind();
    if last < first_index() {
        return 1.0;
    }
    mean(&md.tp_errors[metric as usize][first_index()..=last])
}

/// Metrics of one class.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassMetrics {
    /// The class.
    pub class: DetectionClass,
    /// AP at each of [`DIST_THS_M`].
    pub ap_per_threshold: [f64; 4],
    /// Mean of `ap_per_threshold`.
    pub ap: f64,
    /// TP errors in [`TpMetric::ALL`] order; NaN where the benchmark skips the metric for this class.
    pub tp_errors: [f64; 5],
}

/// The headline metrics (`DetectionMetrics`).
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionMetrics {
    /// Per class, in [`DetectionClass::ALL`] order.
    pub per_class: Vec<ClassMetrics>,
    /// mAP: mean over classes of the per-class AP.
    pub mean_ap: f64,
    /// Per metric, `nanmean` over classes.
    pub tp_errors: [f64; 5],
    /// `max(0, 1 − error)` per metric.
    pub tp_scores: [f64; 5],
    /// NDS = (5·mAP + Σ tp_scores) / 10.
    pub nds: f64,
}

/// Runs the whole benchmark on a loaded, filtered set (the 40 class × threshold accumulations in parallel).
pub fn evaluate(set: &EvalSet) -> DetectionMetrics {
    let jobs: Vec<(DetectionClass, usize)> = DetectionClass::ALL
        .iter()
        .flat_map(|&c| (0..DIST_THS_M.len()).map(move |t| (c, t)))
        .collect();
    let data: Vec<MetricData> = jobs
        .par_iter()
        .map(|&(c, t)| accumulate(set, c, DIST_THS_M[t]))
        .collect();
    let per_class: Vec<ClassMetrics> = DetectionClass::ALL
        .iter()
        .enumerate()
        .map(|(ci, &class)| {
            let mds = &data[ci * DIST_THS_M.len()..(ci + 1) * DIST_THS_M.len()];
            let ap_per_threshold = [0, 1, 2, 3].map(|t| calc_ap(&mds[t]));
            let tp_errors = TpMetric::ALL.map(|m| {
                if m.skipped_for(class) {
                    f64::NAN
                } else {
                    calc_tp(&mds[DIST_TH_TP_INDEX], m)
                }
            });
            ClassMetrics {
                class,
                ap: mean(&ap_per_threshold),
                ap_per_threshold,
                tp_errors,
            }
        })
        .collect();
    let aps: Vec<f64> = per_class.iter().map(|c| c.ap).collect();
    let mean_ap = mean(&aps);
    let tp_errors = [0, 1, 2, 3, 4].map(|m| {
        let v: Vec<f64> = per_class.iter().map(|c| c.tp_errors[m]).collect();
        nanmean(&v)
    });
    let tp_scores = tp_errors.map(|e| (1.0 - e).max(0.0));
    let sum_scores = tp_scores.iter().fold(0.0, |s, &v| s + v);
    let nds = (MEAN_AP_WEIGHT * mean_ap + sum_scores) / (MEAN_AP_WEIGHT + tp_scores.len() as f64);
    DetectionMetrics {
        per_class,
        mean_ap,
        tp_errors,
        tp_scores,
        nds,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boxes::SampleBoxes;

    fn car(x: f64, y: f64, score: f64) -> EvalBox {
        EvalBox {
            translation: [x, y, 1.0],
            size: [2.0, 4.5, 1.6],
            rotation: [1.0, 0.0, 0.0, 0.0],
            velocity: [1.0, 0.0],
            class: DetectionClass::Car,
            score,
            attribute: 6,
            num_pts: 10,
            ego_dist_m: 10.0,
        }
    }

    fn one_sample(gt: Vec<EvalBox>, pred: Vec<EvalBox>) -> EvalSet {
        EvalSet {
            samples: vec![SampleBoxes {
                token: "s".into(),
                gt,
                pred,
            }],
        }
    }

    #[test]
    fn perfect_detector_has_ap_one_and_zero_errors() {
        let gt: Vec<EvalBox> = (0..3).map(|i| car(10.0 * i as f64, 0.0, -1.0)).collect();
        let pred: Vec<EvalBox> = (0..3)
            .map(|i| car(10.0 * i as f64, 0.0, 0.5 + 0.1 * i as f64))
            .collect();
        let m = evaluate(&one_sample(gt, pred));
        let c = &m.per_class[DetectionClass::Car.index()];
        assert!(
            c.ap_per_threshold.iter().all(|ap| (ap - 1.0).abs() < 1e-12),
            "{c:?}"
        );
        assert_eq!(c.tp_errors, [0.0; 5]);
        // Nine empty classes: AP 0, errors 1 (cone / barrier skips are NaN and ignored by nanmean).
        assert!((m.mean_ap - 0.1).abs() < 1e-12);
        assert!((m.tp_errors[0] - 0.9).abs() < 1e-12);
        assert!(
            (m.tp_errors[3] - 7.0 / 8.0).abs() < 1e-12,
            "8 classes have a velocity error"
        );
        let nds = (5.0 * 0.1 + 0.1 + 0.1 + 1.0 / 9.0 + 1.0 / 8.0 + 1.0 / 8.0) / 10.0;
        assert!((m.nds - nds).abs() < 1e-12, "{} vs {nds}", m.nds);
    }

    #[test]
    fn duplicate_recalls_take_the_last_precision() {
        // Scores 0.9 (TP), 0.8 (FP), 0.7 (TP) against 2 GT: recall [.5, .5, 1], precision [1, .5, 2/3].
        // np.interp: bins below 0.5 → 1, bin 0.5 → 0.5 (the last occurrence), then linear to 2/3 at 1.
        // By hand: sum over bins 11..100 of max(p - 0.1, 0) = 39·0.9 + 0.4 + 50·0.4 + 4.25 = 59.75.
        let gt = vec![car(0.0, 0.0, -1.0), car(20.0, 0.0, -1.0)];
        let pred = vec![car(0.0, 0.0, 0.9), car(40.0, 0.0, 0.8), car(20.0, 0.0, 0.7)];
        let md = accumulate(&one_sample(gt, pred), DetectionClass::Car, 2.0);
        assert_eq!(md.precision[49], 1.0);
        assert_eq!(md.precision[50], 0.5);
        assert_eq!(md.confidence[50], 0.8);
        assert!((calc_ap(&md) - 59.75 / 81.0).abs() < 1e-12, "{}", calc_ap(&md));
    }

    #[test]
    fn equal_scores_put_the_later_prediction_first() {
        // Two predictions with the same score near one GT: the devkit's sorted((score, idx))[::-1] takes the
        // later one (0.3 m away) first, so it is the TP and ATE is 0.3, not 0.1.
        let gt = vec![car(0.0, 0.0, -1.0)];
        let pred = vec![car(0.1, 0.0, 0.5), car(0.3, 0.0, 0.5)];
        let md = accumulate(&one_sample(gt, pred), DetectionClass::Car, 2.0);
        assert!((calc_tp(&md, TpMetric::Translation) - 0.3).abs() < 1e-12);
        assert_eq!(md.precision[100], 0.5);
        // Between equally distant GT the first one wins (strict `<`).
        let gt = vec![car(-1.0, 0.0, -1.0), car(1.0, 0.0, -1.0)];
        let mut p = car(0.0, 0.0, 0.5);
        p.attribute = 7;
        let mut g0 = gt.clone();
        g0[1].attribute = 7;
        let md = accumulate(&one_sample(g0, vec![p]), DetectionClass::Car, 2.0);
        assert_eq!(
            md.tp_errors[TpMetric::Attribute as usize][0],
            1.0,
            "matched GT 0 (attribute 6)"
        );
    }

    #[test]
    fn low_max_recall_gives_error_one_and_skips_give_nan() {
        // 10 GT, one perfect prediction: recall 0.1 is bin 10 < 11, so every TP error is 1 and AP is 0.
        let gt: Vec<EvalBox> = (0..10).map(|i| car(10.0 * i as f64, 0.0, -1.0)).collect();
        let md = accumulate(
            &one_sample(gt, vec![car(0.0, 0.0, 0.9)]),
            DetectionClass::Car,
            2.0,
        );
        assert_eq!(md.max_recall_ind(), 10);
        assert_eq!(calc_tp(&md, TpMetric::Translation), 1.0);
        assert_eq!(calc_ap(&md), 0.0);
        assert!(TpMetric::Orientation.skipped_for(DetectionClass::TrafficCone));
        assert!(!TpMetric::Orientation.skipped_for(DetectionClass::Barrier));
    }

    #[test]
    fn yaw_difference_wraps_like_python() {
        let pi = std::f64::consts::PI;
        assert!((yaw_diff(3.0, -3.0, 2.0 * pi) - (2.0 * pi - 6.0)).abs() < 1e-12);
        assert!(
            (yaw_diff(0.1, pi + 0.1, pi)).abs() < 1e-12,
            "barriers have period π"
        );
        assert!((yaw_diff(0.0, 1.0, 2.0 * pi) - 1.0).abs() < 1e-12);
    }
}
