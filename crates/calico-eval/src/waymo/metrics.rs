//! Per-frame measurements (TP, FP, FN, heading-accuracy sums per score cutoff and level), their merge over
//! frames and the report (`detection_metrics.cc`).

use std::collections::BTreeMap;

use calico_data::WaymoClass;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::curve::average_precision;
use super::matching::{heading_accuracy, match_subset, quantized_weight, waymo_iou_3d};
use super::{WaymoEvalConfig, WaymoFrameKey, WaymoGroundTruth, WaymoLevel, WaymoPrediction};
use crate::{Error, Result};

/// Counts at one score cutoff and level (`DetectionMeasurement`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Measure {
    tps: u64,
    fps: u64,
    fns: u64,
    /// `f32` as the proto field, summed in the official order.
    sum_ha: f32,
}

impl Measure {
    fn merge(&mut self, other: &Measure) {
        self.tps += other.tps;
        self.fps += other.fps;
        self.fns += other.fns;
        self.sum_ha += other.sum_ha;
    }
}

/// `measures[class][level][cutoff]`.
type Measures = Vec<[Vec<Measure>; 2]>;

/// One frame's boxes, as indices into the caller's slices, in input order.
#[derive(Default)]
struct FrameBoxes {
    gts: Vec<usize>,
    preds: Vec<usize>,
}

/// One point of a precision/recall curve (one score cutoff).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoPrPoint {
    /// Predictions with `score >= score_cutoff` took part.
    pub score_cutoff: f32,
    /// `tp / (tp + fp)` (0 without predictions; 1 where the recall is 0).
    pub precision: f32,
    /// `tp / (tp + fn)`.
    pub recall: f32,
    /// `Σ heading accuracy / (tp + fp)` (1 where the recall is 0).
    pub precision_ha: f32,
    /// True positives.
    pub tps: u64,
    /// False positives.
    pub fps: u64,
    /// False negatives.
    pub fns: u64,
}

/// AP and APH of one class at one level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoLevelMetrics {
    /// Average precision (the official `f32`, widened).
    #[serde(rename = "AP")]
    pub ap: f64,
    /// Heading-accuracy-weighted average precision.
    #[serde(rename = "APH")]
    pub aph: f64,
    /// Ground-truth boxes of the class at this level or easier (boxes without points are not counted).
    pub num_ground_truth: u64,
    /// Predictions of the class (all scores).
    pub num_predictions: u64,
    /// The curve, one point per score cutoff in config order (not serialised).
    #[serde(skip)]
    pub curve: Vec<WaymoPrPoint>,
}

/// One class at both levels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoClassReport {
    /// LEVEL_1.
    #[serde(rename = "L1")]
    pub l1: WaymoLevelMetrics,
    /// LEVEL_2.
    #[serde(rename = "L2")]
    pub l2: WaymoLevelMetrics,
}

impl WaymoClassReport {
    /// The metrics at `level`.
    pub fn level(&self, level: WaymoLevel) -> &WaymoLevelMetrics {
        match level {
            WaymoLevel::L1 => &self.l1,
            WaymoLevel::L2 => &self.l2,
        }
    }
}

/// The result of [`evaluate_waymo`]: one entry per evaluated class and the means over them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoReport {
    /// `TYPE_VEHICLE`, if evaluated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<WaymoClassReport>,
    /// `TYPE_PEDESTRIAN`, if evaluated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pedestrian: Option<WaymoClassReport>,
    /// `TYPE_SIGN`, if evaluated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sign: Option<WaymoClassReport>,
    /// `TYPE_CYCLIST`, if evaluated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cyclist: Option<WaymoClassReport>,
    /// Mean LEVEL_1 AP over the evaluated classes.
    #[serde(rename = "mAP_L1")]
    pub map_l1: f64,
    /// Mean LEVEL_1 APH.
    #[serde(rename = "mAPH_L1")]
    pub maph_l1: f64,
    /// Mean LEVEL_2 AP.
    #[serde(rename = "mAP_L2")]
    pub map_l2: f64,
    /// Mean LEVEL_2 APH.
    #[serde(rename = "mAPH_L2")]
    pub maph_l2: f64,
    /// Frames seen (with ground truth, predictions or both).
    pub num_frames: usize,
}

impl WaymoReport {
    /// The entry of `class`, if it was evaluated.
    pub fn class(&self, class: WaymoClass) -> Option<&WaymoClassReport> {
        match class {
            WaymoClass::Vehicle => self.vehicle.as_ref(),
            WaymoClass::Pedestrian => self.pedestrian.as_ref(),
            WaymoClass::Sign => self.sign.as_ref(),
            WaymoClass::Cyclist => self.cyclist.as_ref(),
        }
    }

    fn slot(&mut self, class: WaymoClass) -> &mut Option<WaymoClassReport> {
        match class {
            WaymoClass::Vehicle => &mut self.vehicle,
            WaymoClass::Pedestrian => &mut self.pedestrian,
            WaymoClass::Sign => &mut self.sign,
            WaymoClass::Cyclist => &mut self.cyclist,
        }
    }
}

fn finite_box(b: &calico_geometry::Box3d) -> bool {
    b.center.iter().all(|v| v.is_finite())
        && b.size_wlh_m.iter().all(|v| v.is_finite())
        && b.yaw_rad.is_finite()
}

fn check_inputs(gts: &[WaymoGroundTruth], preds: &[WaymoPrediction]) -> Result<()> {
    for (i, g) in gts.iter().enumerate() {
        if !finite_box(&g.box_in_vehicle) {
            return Err(Error::BadGroundTruth {
                token: format!("{} (ground truth {i})", g.frame),
                reason: format!("box has a non-finite value: {:?}", g.box_in_vehicle),
            });
        }
    }
    for (i, p) in preds.iter().enumerate() {
        if !finite_box(&p.box_in_vehicle) || !p.score.is_finite() {
            return Err(Error::InvalidArgument(format!(
                "waymo prediction {i} of frame {}: non-finite box or score ({:?}, score {})",
                p.frame, p.box_in_vehicle, p.score
            )));
        }
    }
    Ok(())
}

/// The measurements of one class in one frame, at every cutoff and level.
fn frame_class(
    gts: &[(&WaymoGroundTruth, WaymoLevel)],
    preds: &[&WaymoPrediction],
    threshold: f32,
    cutoffs: &[f32],
) -> [Vec<Measure>; 2] {
    let g = gts.len();
    let mut matchable = vec![false; preds.len() * g];
    let mut weights = vec![0i64; preds.len() * g];
    for (p, pred) in preds.iter().enumerate() {
        for (j, (gt, _)) in gts.iter().enumerate() {
            let iou = waymo_iou_3d(&pred.box_in_vehicle, &gt.box_in_vehicle);
            matchable[p * g + j] = iou >= threshold;
            weights[p * g + j] = quantized_weight(iou);
        }
    }
    let mut out = [
        Vec::with_capacity(cutoffs.len()),
        Vec::with_capacity(cutoffs.len()),
    ];
    let mut previous: Option<(Vec<usize>, [Measure; 2])> = None;
    for &cutoff in cutoffs {
        let subset: Vec<usize> = (0..preds.len()).filter(|&p| preds[p].score >= cutoff).collect();
        let m = match &previous {
            Some((s, m)) if *s == subset => *m,
            _ => {
                let (pd, gm) = match_subset(&subset, g, &matchable, &weights);
                let mut m = [Measure::default(); 2];
                for (i, &p) in subset.iter().enumerate() {
                    match pd[i] {
                        Some(j) => {
                            let ha = heading_accuracy(
                                preds[p].box_in_vehicle.yaw_rad,
                                gts[j].0.box_in_vehicle.yaw_rad,
                            );
                            for lm in &mut m {
                                lm.tps += 1;
                                lm.sum_ha += ha;
                            }
                        }
                        None if !preds[p].overlap_with_nlz => m.iter_mut().for_each(|lm| lm.fps += 1),
                        None => {}
                    }
                }
                for (j, (_, level)) in gts.iter().enumerate() {
                    if gm[j].is_none() {
                        for (lm, l) in m.iter_mut().zip(WaymoLevel::ALL) {
                            lm.fns += u64::from(*level <= l);
                        }
                    }
                }
                previous = Some((subset, m));
                m
            }
        };
        out[0].push(m[0]);
        out[1].push(m[1]);
    }
    out
}

/// All classes of one frame.
fn frame_measures(
    frame: &FrameBoxes,
    gts: &[WaymoGroundTruth],
    preds: &[WaymoPrediction],
    config: &WaymoEvalConfig,
) -> Measures {
    config
        .classes
        .iter()
        .map(|&class| {
            let g: Vec<(&WaymoGroundTruth, WaymoLevel)> = frame
                .gts
                .iter()
                .filter(|&&i| gts[i].class == class)
                .filter_map(|&i| gts[i].effective_level().map(|l| (&gts[i], l)))
                .collect();
            let p: Vec<&WaymoPrediction> = frame
                .preds
                .iter()
                .map(|&i| &preds[i])
                .filter(|p| p.class == class)
                .collect();
            frame_class(&g, &p, config.iou_thresholds.of(class), &config.score_cutoffs)
        })
        .collect()
}

/// `ToDetectionMetrics`: the curve and AP / APH of merged measurements.
fn level_metrics(
    measures: &[Measure],
    cutoffs: &[f32],
    delta: f32,
    num_gt: u64,
    num_pred: u64,
) -> WaymoLevelMetrics {
    let curve: Vec<WaymoPrPoint> = measures
        .iter()
        .zip(cutoffs)
        .map(|(m, &score_cutoff)| {
            let tp_fp = m.tps + m.fps;
            let (mut precision, mut precision_ha) = if tp_fp == 0 {
                (0.0, 0.0)
            } else {
                (m.tps as f32 / tp_fp as f32, m.sum_ha / tp_fp as f32)
            };
            let tp_fn = m.tps + m.fns;
            let recall = if tp_fn == 0 {
                0.0
            } else {
                m.tps as f32 / tp_fn as f32
            };
            if recall == 0.0 {
                precision = 1.0;
                precision_ha = 1.0;
            }
            WaymoPrPoint {
                score_cutoff,
                precision,
                recall,
                precision_ha,
                tps: m.tps,
                fps: m.fps,
                fns: m.fns,
            }
        })
        .collect();
    let recalls: Vec<f32> = curve.iter().map(|c| c.recall).collect();
    let precisions: Vec<f32> = curve.iter().map(|c| c.precision).collect();
    let precisions_ha: Vec<f32> = curve.iter().map(|c| c.precision_ha).collect();
    WaymoLevelMetrics {
        ap: f64::from(average_precision(&precisions, &recalls, delta)),
        aph: f64::from(average_precision(&precisions_ha, &recalls, delta)),
        num_ground_truth: num_gt,
        num_predictions: num_pred,
        curve,
    }
}

/// The Waymo 3-D detection metrics of `preds` against `gts` (any order; frames are keyed by
/// [`WaymoFrameKey`]), per class of `config.classes` at LEVEL_1 and LEVEL_2, and their means.
///
/// A class with neither ground truth nor predictions has AP 0, as the official op reports it, and counts as
/// 0 in the means (its `num_ground_truth` says so). Errors: an invalid config, a non-finite box or score.
pub fn evaluate_waymo(
    gts: &[WaymoGroundTruth],
    preds: &[WaymoPrediction],
    config: &WaymoEvalConfig,
) -> Result<WaymoReport> {
    config.validate()?;
    check_inputs(gts, preds)?;
    let mut frames: BTreeMap<&WaymoFrameKey, FrameBoxes> = BTreeMap::new();
    for (i, g) in gts.iter().enumerate() {
        frames.entry(&g.frame).or_default().gts.push(i);
    }
    for (i, p) in preds.iter().enumerate() {
        frames.entry(&p.frame).or_default().preds.push(i);
    }
    let frames: Vec<&FrameBoxes> = frames.values().collect();
    let per_frame: Vec<Measures> = frames
        .par_iter()
        .map(|f| frame_measures(f, gts, preds, config))
        .collect();
    let k = config.score_cutoffs.len();
    let mut total: Measures = config
        .classes
        .iter()
        .map(|_| [vec![Measure::default(); k], vec![Measure::default(); k]])
        .collect();
    for frame in &per_frame {
        for (t, f) in total.iter_mut().zip(frame) {
            for level in 0..2 {
                t[level].iter_mut().zip(&f[level]).for_each(|(a, b)| a.merge(b));
            }
        }
    }
    let mut report = WaymoReport {
        vehicle: None,
        pedestrian: None,
        sign: None,
        cyclist: None,
        map_l1: 0.0,
        maph_l1: 0.0,
        map_l2: 0.0,
        maph_l2: 0.0,
        num_frames: frames.len(),
    };
    let mut sums = [0.0f64; 4];
    for (&class, t) in config.classes.iter().zip(&total) {
        let num_pred = preds.iter().filter(|p| p.class == class).count() as u64;
        let levels: Vec<WaymoLevel> = gts
            .iter()
            .filter(|g| g.class == class)
            .filter_map(WaymoGroundTruth::effective_level)
            .collect();
        let num_gt = |l: WaymoLevel| levels.iter().filter(|&&x| x <= l).count() as u64;
        let (cut, d) = (&config.score_cutoffs, config.desired_recall_delta);
        let entry = WaymoClassReport {
            l1: level_metrics(&t[0], cut, d, num_gt(WaymoLevel::L1), num_pred),
            l2: level_metrics(&t[1], cut, d, num_gt(WaymoLevel::L2), num_pred),
        };
        for (s, v) in sums
            .iter_mut()
            .zip([entry.l1.ap, entry.l1.aph, entry.l2.ap, entry.l2.aph])
        {
            *s += v;
        }
        *report.slot(class) = Some(entry);
    }
    let n = config.classes.len() as f64;
    report.map_l1 = sums[0] / n;
    report.maph_l1 = sums[1] / n;
    report.map_l2 = sums[2] / n;
    report.maph_l2 = sums[3] / n;
    Ok(report)
}
