//! Shared helpers of the Waymo metric tests: frame keys, boxes, and seeded random scenes.
#![allow(dead_code)]

use calico_data::WaymoClass;
use calico_data::waymo::DifficultyLevel;
use calico_eval::waymo::{
    WaymoEvalConfig, WaymoFrameKey, WaymoGroundTruth, WaymoPrediction, WaymoReport, evaluate_waymo,
};
use calico_geometry::Box3d;
use nalgebra::Point3;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

pub const PI: f32 = std::f32::consts::PI;

pub fn key(i: usize) -> WaymoFrameKey {
    WaymoFrameKey::new(
        format!("segment-{:02}", i / 3),
        1_000_000 + 100_000 * (i % 3) as i64,
    )
}

/// A car-sized box: length 4 along its heading, width 2, height 1.5.
pub fn car(x: f32, y: f32, yaw: f32) -> Box3d {
    Box3d::new(Point3::new(x, y, 1.0), [2.0, 4.0, 1.5], yaw)
}

pub fn gt(
    frame: usize,
    b: Box3d,
    class: WaymoClass,
    difficulty: DifficultyLevel,
    points: i32,
) -> WaymoGroundTruth {
    WaymoGroundTruth {
        frame: key(frame),
        box_in_vehicle: b,
        class,
        difficulty,
        num_lidar_points: points,
    }
}

pub fn vehicle_gt(frame: usize, b: Box3d) -> WaymoGroundTruth {
    gt(frame, b, WaymoClass::Vehicle, DifficultyLevel::Level1, 100)
}

pub fn pred(frame: usize, b: Box3d, class: WaymoClass, score: f32) -> WaymoPrediction {
    WaymoPrediction::new(key(frame), b, class, score)
}

pub fn eval(gts: &[WaymoGroundTruth], preds: &[WaymoPrediction]) -> WaymoReport {
    evaluate_waymo(gts, preds, &WaymoEvalConfig::official_with_sign()).unwrap()
}

pub fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() < 1e-6, "{what}: got {a}, expected {b}");
}

/// A random scene: ground truth of all classes and levels, predictions jittered around it plus false
/// positives, scores on a 0.001 grid (so some fall on cutoffs), some headings flipped. `dense`: up to `n`
/// boxes per frame within `±extent` m (default 8 within ±30 m).
pub fn random_case(
    rng: &mut ChaCha8Rng,
    frames: usize,
    distinct_scores: bool,
    dense: Option<(usize, f32)>,
) -> (Vec<WaymoGroundTruth>, Vec<WaymoPrediction>) {
    let extent_m = dense.map_or(30.0, |(_, e)| e);
    let classes = [
        WaymoClass::Vehicle,
        WaymoClass::Pedestrian,
        WaymoClass::Sign,
        WaymoClass::Cyclist,
    ];
    let sizes = [
        [2.0f32, 4.5, 1.7],
        [0.8, 0.9, 1.8],
        [0.6, 0.3, 0.8],
        [0.8, 1.9, 1.7],
    ];
    let levels = [
        DifficultyLevel::Unknown,
        DifficultyLevel::Level1,
        DifficultyLevel::Level2,
    ];
    let (mut gts, mut preds) = (Vec::new(), Vec::new());
    for f in 0..frames {
        for _ in 0..rng.random_range(0..=dense.map_or(8, |(n, _)| n)) {
            let c = rng.random_range(0..4);
            let s = sizes[c].map(|v| v * rng.random_range(0.8..1.2));
            let b = Box3d::new(
                Point3::new(
                    rng.random_range(-extent_m..extent_m),
                    rng.random_range(-extent_m..extent_m),
                    rng.random_range(0.0..2.0),
                ),
                s,
                rng.random_range(-PI..PI),
            );
            gts.push(gt(
                f,
                b,
                classes[c],
                levels[rng.random_range(0..3)],
                rng.random_range(0..12),
            ));
            for _ in 0..rng.random_range(0..3) {
                let mut p = b;
                let j = rng.random_range(0.0..0.25);
                p.center.x += rng.random_range(-j..=j) * s[1];
                p.center.y += rng.random_range(-j..=j) * s[0];
                p.center.z += rng.random_range(-j..=j) * s[2];
                p.size_wlh_m = s.map(|v| v * rng.random_range(0.85..1.15));
                p.yaw_rad += if rng.random_bool(0.15) {
                    PI
                } else {
                    rng.random_range(-0.4..0.4)
                };
                let c_pred = if rng.random_bool(0.1) {
                    rng.random_range(0..4)
                } else {
                    c
                };
                preds.push((f, p, classes[c_pred]));
            }
        }
        for _ in 0..rng.random_range(0..3) {
            let c = rng.random_range(0..4);
            let b = Box3d::new(
                Point3::new(
                    rng.random_range(-extent_m..extent_m),
                    rng.random_range(-extent_m..extent_m),
                    1.0,
                ),
                sizes[c],
                rng.random_range(-PI..PI),
            );
            preds.push((f, b, classes[c]));
        }
    }
    let mut scores: Vec<usize> = (0..preds.len()).map(|_| rng.random_range(0..=1000)).collect();
    if distinct_scores {
        scores = (0..preds.len()).map(|i| i * 1000 / preds.len().max(1)).collect();
        scores.shuffle(rng);
    }
    let preds = preds
        .into_iter()
        .zip(scores)
        .map(|((f, b, c), s)| {
            let mut p = pred(f, b, c, s as f32 / 1000.0);
            p.overlap_with_nlz = rng.random_bool(0.05);
            p
        })
        .collect();
    (gts, preds)
}
