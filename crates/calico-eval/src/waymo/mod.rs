//! Waymo Open Dataset 3-D detection metrics (AP and APH at LEVEL_1 and LEVEL_2 per class, and their means) as
//! the official `detection_metrics` C++ computes them.
//!
//! # Overview
//!
//! - [`WaymoFrameKey`] (context name + timestamp) names a frame; [`WaymoPrediction`] is one detected box of a
//!   [`WaymoClass`] with a score; [`WaymoGroundTruth`] is one laser label with its stored difficulty and point
//!   count. [`WaymoGroundTruth::from_frame`] and [`waymo_ground_truth`] read them from calico-data frames and
//!   datasets (labels only: no range image is converted).
//! - [`WaymoEvalConfig`]: the strict configuration; [`WaymoEvalConfig::official`] is the leaderboard setting
//!   (vehicle 0.7, pedestrian 0.5, cyclist 0.5 3-D IoU; score cutoffs 0.00, 0.01, …, 0.99, 1.0; recall delta 0.05).
//! - [`evaluate_waymo`] → [`WaymoReport`]: per class `{"L1": {"AP", "APH"}, "L2": {...}}` plus `mAP_L1`,
//!   `mAPH_L1`, `mAP_L2`, `mAPH_L2`; each level also keeps its precision/recall curve ([`WaymoPrPoint`]).
//! - [`waymo_iou_3d`], [`heading_accuracy`], [`max_weight_matching`] and [`average_precision`]: the pieces, public
//!   so that tests and tools can check them one by one.
//!
//! Key design decision: the numerics are those of the official C++ (`metrics/iou.cc`, `matcher.cc`,
//! `hungarian.cc`, `metrics_utils.cc`, `detection_metrics.cc`), not a reinterpretation. IoUs are stored as `f32`
//! and compared with `f32` thresholds; matching weights are `round(iou · 10⁶)` as integers; the maximum-weight
//! matching is the same Kuhn–Munkres variant with the same choice order (so ties in total weight resolve alike);
//! matching is redone for every score cutoff on the predictions at or above it; counts, heading-accuracy sums,
//! precisions, recalls and AP are `f32` with the official order of operations (per-frame sums in prediction order,
//! frames merged in key order). Ground truth without lidar points is dropped and an `UNKNOWN` level becomes
//! LEVEL_2 at ≤ 5 points (`compute_detection_metrics_main.cc`). As officially, a LEVEL_2 box matched by a
//! prediction is a true positive at LEVEL_1 too; an unmatched one is a false negative only at LEVEL_2.
//! Breakdowns other than the object type (range, velocity) and the LET metrics are not implemented.
//!
//! # Example
//!
//! ```
//! use calico_data::WaymoClass;
//! use calico_data::waymo::DifficultyLevel;
//! use calico_eval::waymo::{WaymoEvalConfig, WaymoFrameKey, WaymoGroundTruth, WaymoPrediction, evaluate_waymo};
//! use calico_geometry::Box3d;
//! use nalgebra::Point3;
//!
//! let frame = WaymoFrameKey::new("segment-1", 1_000_000);
//! let car = Box3d::new(Point3::new(10.0, 2.0, 1.0), [1.9, 4.5, 1.6], 0.3);
//! let gt = vec![WaymoGroundTruth {
//!     frame: frame.clone(),
//!     box_in_vehicle: car,
//!     class: WaymoClass::Vehicle,
//!     difficulty: DifficultyLevel::Level1,
//!     num_lidar_points: 120,
//! }];
//! // The right box, but facing backwards: a true positive with heading accuracy 0.
//! let mut flipped = car;
//! flipped.yaw_rad -= std::f32::consts::PI;
//! let preds = vec![WaymoPrediction::new(frame, flipped, WaymoClass::Vehicle, 0.9)];
//! let report = evaluate_waymo(&gt, &preds, &WaymoEvalConfig::official()).unwrap();
//! let vehicle = report.vehicle.as_ref().unwrap();
//! assert!((vehicle.l1.ap - 1.0).abs() < 1e-6); // the official f32 sum gives 1.0000001
//! assert!(vehicle.l1.aph < 1e-6);
//! // Pedestrian and cyclist have neither boxes nor predictions: AP 0, as the official op reports.
//! assert!((report.map_l1 - 1.0 / 3.0).abs() < 1e-6);
//! ```

mod curve;
mod ground_truth;
mod matching;
mod metrics;

use calico_data::WaymoClass;
use calico_data::waymo::DifficultyLevel;
use calico_geometry::Box3d;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

pub use curve::average_precision;
pub use ground_truth::waymo_ground_truth;
pub use matching::{heading_accuracy, max_weight_matching, quantized_weight, waymo_iou_3d};
pub use metrics::{WaymoClassReport, WaymoLevelMetrics, WaymoPrPoint, WaymoReport, evaluate_waymo};

/// Ground truth with at most this many lidar points and an `UNKNOWN` level is LEVEL_2
/// (`kDetectionLevel2NumPointsThreshold`).
pub const LEVEL_2_MAX_POINTS: i32 = 5;

/// The identity of a frame: its segment (context) name and its timestamp, ordered as the official tool orders
/// frames (by name, then time).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoFrameKey {
    /// `Context.name` (the segment id).
    pub context_name: String,
    /// `Frame.timestamp_micros`.
    pub timestamp_micros: i64,
}

impl WaymoFrameKey {
    /// A key from its parts.
    pub fn new(context_name: impl Into<String>, timestamp_micros: i64) -> Self {
        Self {
            context_name: context_name.into(),
            timestamp_micros,
        }
    }

    /// The key of a calico Waymo sample (its `scene_name` is the context name, `timestamp_us` the frame time).
    pub fn of_sample(sample: &calico_data::Sample) -> Self {
        Self::new(sample.scene_name.clone(), sample.timestamp_us)
    }
}

impl std::fmt::Display for WaymoFrameKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}_{}", self.context_name, self.timestamp_micros)
    }
}

/// One predicted box (`metrics.proto: Object` with `score`), in the frame's vehicle frame.
#[derive(Debug, Clone, PartialEq)]
pub struct WaymoPrediction {
    /// The frame it was predicted in.
    pub frame: WaymoFrameKey,
    /// The box (centre, `[w, l, h]`, yaw = Waymo heading); velocity is ignored.
    pub box_in_vehicle: Box3d,
    /// The predicted class.
    pub class: WaymoClass,
    /// Confidence; predictions below a score cutoff are left out of that cutoff's matching.
    pub score: f32,
    /// `overlap_with_nlz`: an unmatched prediction that overlaps a no-label zone is not a false positive.
    pub overlap_with_nlz: bool,
}

impl WaymoPrediction {
    /// A prediction that does not overlap a no-label zone.
    pub fn new(frame: WaymoFrameKey, box_in_vehicle: Box3d, class: WaymoClass, score: f32) -> Self {
        Self {
            frame,
            box_in_vehicle,
            class,
            score,
            overlap_with_nlz: false,
        }
    }
}

/// One ground-truth laser label.
#[derive(Debug, Clone, PartialEq)]
pub struct WaymoGroundTruth {
    /// The frame it belongs to.
    pub frame: WaymoFrameKey,
    /// The box in the frame's vehicle frame.
    pub box_in_vehicle: Box3d,
    /// Its class.
    pub class: WaymoClass,
    /// `detection_difficulty_level` as stored (`Unknown` is decided from the point count).
    pub difficulty: DifficultyLevel,
    /// `num_lidar_points_in_box`; boxes with 0 (or fewer) points are not evaluated.
    pub num_lidar_points: i32,
}

impl WaymoGroundTruth {
    /// The level it is evaluated at: `None` without lidar points (dropped), a stored level as is, and for
    /// `Unknown` LEVEL_2 with at most [`LEVEL_2_MAX_POINTS`] points and LEVEL_1 otherwise.
    pub fn effective_level(&self) -> Option<WaymoLevel> {
        if self.num_lidar_points <= 0 {
            return None;
        }
        Some(match self.difficulty {
            DifficultyLevel::Level1 => WaymoLevel::L1,
            DifficultyLevel::Level2 => WaymoLevel::L2,
            DifficultyLevel::Unknown if self.num_lidar_points <= LEVEL_2_MAX_POINTS => WaymoLevel::L2,
            DifficultyLevel::Unknown => WaymoLevel::L1,
        })
    }
}

/// A detection difficulty level of the metrics; LEVEL_2 includes the LEVEL_1 boxes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum WaymoLevel {
    /// LEVEL_1: boxes with more than 5 points unless annotated harder.
    L1,
    /// LEVEL_2: every box with at least one point.
    L2,
}

impl WaymoLevel {
    /// Both levels, in order.
    pub const ALL: [WaymoLevel; 2] = [WaymoLevel::L1, WaymoLevel::L2];
}

/// 3-D IoU thresholds per class (`Config.iou_thresholds`; a match needs `iou >= threshold`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoIouThresholds {
    /// `TYPE_VEHICLE`.
    pub vehicle: f32,
    /// `TYPE_PEDESTRIAN`.
    pub pedestrian: f32,
    /// `TYPE_SIGN`.
    pub sign: f32,
    /// `TYPE_CYCLIST`.
    pub cyclist: f32,
}

impl WaymoIouThresholds {
    /// The official thresholds: vehicle 0.7, pedestrian 0.5, sign 0.5, cyclist 0.5.
    pub fn official() -> Self {
        Self {
            vehicle: 0.7,
            pedestrian: 0.5,
            sign: 0.5,
            cyclist: 0.5,
        }
    }

    /// The threshold of `class`.
    pub fn of(&self, class: WaymoClass) -> f32 {
        match class {
            WaymoClass::Vehicle => self.vehicle,
            WaymoClass::Pedestrian => self.pedestrian,
            WaymoClass::Sign => self.sign,
            WaymoClass::Cyclist => self.cyclist,
        }
    }
}

/// What [`evaluate_waymo`] computes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoEvalConfig {
    /// The classes evaluated and averaged into the means, without repeats.
    pub classes: Vec<WaymoClass>,
    /// Matching thresholds on the 3-D IoU.
    pub iou_thresholds: WaymoIouThresholds,
    /// One precision/recall point per cutoff, from the predictions with `score >= cutoff` (any order, at least one).
    pub score_cutoffs: Vec<f32>,
    /// The largest recall gap of the P/R curve left without an inserted point (`desired_recall_delta`), in (0, 1].
    pub desired_recall_delta: f32,
}

impl WaymoEvalConfig {
    /// The leaderboard's 3-D detection setting: vehicle, pedestrian and cyclist (the classes the leaderboard's mAP
    /// averages), official thresholds, cutoffs `i · 0.01` for `i < 100` and `1.0`, recall delta 0.05.
    pub fn official() -> Self {
        let mut score_cutoffs: Vec<f32> = (0..100).map(|i| (f64::from(i) * 0.01) as f32).collect();
        score_cutoffs.push(1.0);
        Self {
            classes: vec![WaymoClass::Vehicle, WaymoClass::Pedestrian, WaymoClass::Cyclist],
            iou_thresholds: WaymoIouThresholds::official(),
            score_cutoffs,
            desired_recall_delta: 0.05,
        }
    }

    /// [`WaymoEvalConfig::official`] with signs evaluated (and averaged) too, as the command-line tool prints.
    pub fn official_with_sign() -> Self {
        Self {
            classes: vec![
                WaymoClass::Vehicle,
                WaymoClass::Pedestrian,
                WaymoClass::Sign,
                WaymoClass::Cyclist,
            ],
            ..Self::official()
        }
    }

    /// Checks every field against its documented range.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidArgument(format!("waymo eval config: {m}")));
        if self.classes.is_empty() {
            return bad("classes is empty".into());
        }
        for (i, c) in self.classes.iter().enumerate() {
            if self.classes[..i].contains(c) {
                return bad(format!("class {c:?} is listed twice"));
            }
            let t = self.iou_thresholds.of(*c);
            if !(0.0..=1.0).contains(&t) {
                return bad(format!("iou threshold {t} of {c:?} is outside [0, 1]"));
            }
        }
        if self.score_cutoffs.is_empty() {
            return bad("score_cutoffs is empty".into());
        }
        if let Some(s) = self.score_cutoffs.iter().find(|s| !s.is_finite()) {
            return bad(format!("score cutoff {s} is not finite"));
        }
        let d = self.desired_recall_delta;
        if !(d > 0.0 && d <= 1.0) {
            return bad(format!("desired_recall_delta {d} is outside (0, 1]"));
        }
        Ok(())
    }
}

/// The lower-case name of a class, as used for the report keys (`vehicle`, ...).
pub fn class_key(class: WaymoClass) -> &'static str {
    match class {
        WaymoClass::Vehicle => "vehicle",
        WaymoClass::Pedestrian => "pedestrian",
        WaymoClass::Sign => "sign",
        WaymoClass::Cyclist => "cyclist",
    }
}
