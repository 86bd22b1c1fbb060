//! nuScenes detection metrics equal to nuscenes-devkit 1.2.0 (mAP, the five TP errors, NDS) on results files in
//! the official submission format, Waymo 3-D detection AP/APH (LEVEL_1/LEVEL_2) equal to the official
//! `detection_metrics` op, and BEV map segmentation IoU with BEVFusion's protocol.
//!
//! # Overview
//!
//! - [`submission`]: [`Submission`] / [`PredictedBox`] mirror the official results JSON; [`read_results`] reads
//!   it strictly (errors name the file and the offending sample and box), [`write_results`] writes it
//!   atomically and never emits `null` or `NaN`.
//! - [`boxes`]: [`load_eval_set`] turns an opened [`calico_data::nuscenes::NuScenes`], a split and a submission
//!   into an [`EvalSet`] of ground truth and predictions, filtered as the devkit does (class range with strict
//!   `<` on the distance to the LIDAR_TOP ego pose, `num_pts == 0`, bicycles and motorcycles in bicycle racks).
//! - [`detection`]: [`accumulate`] (greedy matching, the devkit's tie order), [`calc_ap`], [`calc_tp`] and
//!   [`evaluate`] → [`DetectionMetrics`] (mAP, TP errors, NDS).
//! - [`report()`]: the JSON object `cargo xtask eval` prints, with per-class and per-distance-band metrics.
//! - [`segmentation`]: [`SegmentationMetric`] accumulates TP / FP / FN over a set at BEVFusion's thresholds
//!   0.35..0.65 and gives per-class IoU, the per-class best and mIoU.
//! - [`waymo`]: the Waymo Open Dataset 3-D detection metrics as the official C++ computes them
//!   ([`waymo::evaluate_waymo`] → AP / APH at LEVEL_1 and LEVEL_2 per class, and their means).
//!
//! Key design decision: the metrics are a transliteration of the devkit's numerics, not a reinterpretation.
//! The numpy pieces they rest on are reproduced operation for operation in [`numeric`]: `np.interp` and its rule
//! for repeated recalls (the last occurrence at an equal point, no precision envelope), `np.linspace(0, 1, 101)`
//! as numpy rounds it, the NaN-aware `cummean`, and numpy's pairwise summation for means. Sorting keeps
//! `sorted((score, idx))[::-1]`, so among equal scores the later prediction comes first, and the flattening
//! order is the results-file order for official splits and the sample-table order for `splits.json` splits,
//! as in the devkit. An opt-in test (`CALICO_PYTHON_TESTS=1`) runs `DetectionEval` itself on edge cases and
//! requires equality to 1e-6.
//!
//! # Example
//!
//! ```
//! use calico_eval::SegmentationMetric;
//! use calico_eval::numeric::interp;
//!
//! // np.interp at a repeated sample point takes the last occurrence.
//! let mut out = [0.0; 1];
//! interp(&[0.5], &[0.5, 0.5, 1.0], &[1.0, 0.5, 0.0], None, Some(0.0), &mut out);
//! assert_eq!(out[0], 0.5);
//!
//! // One class, four cells: predicted 0.9 / 0.4 / 0.6 / 0.1 against labels 1 / 1 / 0 / 0.
//! let mut seg = SegmentationMetric::new(1);
//! seg.update(&[0.9, 0.4, 0.6, 0.1], &[1, 1, 0, 0]).unwrap();
//! let s = seg.summary();
//! // At 0.35 and 0.40: tp 2, fp 1 → 2/3; at 0.45..0.60: 1/3; at 0.65: tp 1, fn 1 → 1/2. The best is 2/3.
//! assert!((s.iou_max[0] - 2.0 / 3.0).abs() < 1e-6);
//! assert!((s.miou - 2.0 / 3.0).abs() < 1e-6);
//! ```
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

pub mod boxes;
pub mod detection;
mod error;
pub mod numeric;
pub mod regions;
pub mod report;
pub mod segmentation;
pub mod submission;
pub mod waymo;

pub use boxes::{EvalBox, EvalSet, FilterCounts, SampleBoxes, load_eval_set};
pub use detection::{
    ClassMetrics, DetectionMetrics, MetricData, TpMetric, accumulate, calc_ap, calc_tp, evaluate,
};
pub use error::{Error, Result};
pub use report::{DISTANCE_BANDS, Report, evaluate_results_file, report};
pub use segmentation::{BEVFUSION_THRESHOLDS, SegmentationMetric, SegmentationSummary};
pub use submission::{Meta, PredictedBox, Results, Submission, parse_results, read_results, write_results};
