//! Opt-in parity of the Waymo 3-D detection metrics with the official `detection_metrics` TensorFlow op
//! (`CALICO_PYTHON_TESTS=1`): seeded random scenes and edge cases, AP / APH and every P/R point to 1e-6.

mod waymo_common;

use std::path::Path;
use std::process::Command;

use calico_data::WaymoClass;
use calico_eval::waymo::{WaymoFrameKey, WaymoGroundTruth, WaymoLevel, WaymoPrediction, WaymoReport};
use calico_geometry::Box3d;
use calico_testkit::envs::WAYMO_METRICS;
use calico_testkit::python_tests_enabled;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use waymo_common::*;

fn enabled() -> bool {
    python_tests_enabled("run the Waymo detection_metrics op parity test")
}

fn box_json(b: &Box3d) -> Value {
    // The op's layout: [cx, cy, cz, length, width, height, heading].
    json!([
        b.center.x,
        b.center.y,
        b.center.z,
        b.size_wlh_m[1],
        b.size_wlh_m[0],
        b.size_wlh_m[2],
        b.yaw_rad
    ])
}

fn type_id(c: WaymoClass) -> u8 {
    match c {
        WaymoClass::Vehicle => 1,
        WaymoClass::Pedestrian => 2,
        WaymoClass::Sign => 3,
        WaymoClass::Cyclist => 4,
    }
}

fn case_json(gts: &[WaymoGroundTruth], preds: &[WaymoPrediction]) -> Value {
    let mut keys: Vec<&WaymoFrameKey> = gts
        .iter()
        .map(|g| &g.frame)
        .chain(preds.iter().map(|p| &p.frame))
        .collect();
    keys.sort();
    keys.dedup();
    let id = |k: &WaymoFrameKey| keys.binary_search(&k).unwrap();
    let gt: Vec<Value> = gts
        .iter()
        .map(|g| {
            json!({"frame": id(&g.frame), "box": box_json(&g.box_in_vehicle), "type": type_id(g.class),
                   "difficulty": g.difficulty as i32, "points": g.num_lidar_points})
        })
        .collect();
    let pred: Vec<Value> = preds
        .iter()
        .map(|p| {
            json!({"frame": id(&p.frame), "box": box_json(&p.box_in_vehicle), "type": type_id(p.class),
                   "score": p.score, "nlz": p.overlap_with_nlz})
        })
        .collect();
    json!({"gt": gt, "pred": pred})
}

/// Asserts parity of one case; returns the largest |AP − official| and |APH − official|.
fn compare(ours: &WaymoReport, theirs: &Value, case: usize) -> f64 {
    let mut worst = 0.0f64;
    for row in theirs.as_array().unwrap() {
        let shard = row["shard"].as_u64().unwrap() as usize;
        let class = [
            WaymoClass::Vehicle,
            WaymoClass::Pedestrian,
            WaymoClass::Sign,
            WaymoClass::Cyclist,
        ][shard];
        let level = if row["level"].as_u64() == Some(1) {
            WaymoLevel::L1
        } else {
            WaymoLevel::L2
        };
        let m = ours.class(class).unwrap().level(level);
        let what = format!("case {case} {class:?} {level:?}");
        let (ap, aph) = (row["ap"].as_f64().unwrap(), row["aph"].as_f64().unwrap());
        assert!((m.ap - ap).abs() <= 1e-6, "{what} AP ours {} official {ap}", m.ap);
        assert!(
            (m.aph - aph).abs() <= 1e-6,
            "{what} APH ours {} official {aph}",
            m.aph
        );
        worst = worst.max((m.ap - ap).abs()).max((m.aph - aph).abs());
        for (k, p) in m.curve.iter().enumerate() {
            let at = |name: &str| row[name][k].as_f64().unwrap();
            assert_eq!(
                (p.tps as f64, p.fps as f64, p.fns as f64),
                (at("tps"), at("fps"), at("fns")),
                "{what} cutoff {k}"
            );
            assert!(
                (f64::from(p.precision) - at("precision")).abs() <= 1e-6,
                "{what} precision {k}"
            );
            assert!(
                (f64::from(p.recall) - at("recall")).abs() <= 1e-6,
                "{what} recall {k}"
            );
            assert!(
                (f64::from(p.precision_ha) - at("precision_ha")).abs() <= 1e-6,
                "{what} precision_ha {k}"
            );
        }
    }
    worst
}

#[test]
fn metrics_equal_the_official_op_on_random_cases() {
    if !enabled() {
        return;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let mut cases: Vec<(Vec<WaymoGroundTruth>, Vec<WaymoPrediction>)> = (0..40)
        .map(|i| random_case(&mut rng, 1 + i % 6, i % 3 == 0, None))
        .collect();
    // Crowded frames (many overlapping candidates per box: the assignment matters).
    cases.extend((0..6).map(|i| random_case(&mut rng, 2, i % 2 == 0, Some((60, 12.0)))));
    // Hand-made edge cases, too.
    let b = car(10.0, 0.0, 0.3);
    let mut flipped = b;
    flipped.yaw_rad += PI;
    cases.push((
        vec![vehicle_gt(0, b)],
        vec![
            pred(0, b, WaymoClass::Vehicle, 0.5),
            pred(0, flipped, WaymoClass::Vehicle, 0.5),
        ],
    ));
    cases.push((
        vec![vehicle_gt(0, b)],
        vec![
            pred(0, flipped, WaymoClass::Vehicle, 0.5),
            pred(0, b, WaymoClass::Vehicle, 0.5),
        ],
    ));
    cases.push((
        vec![
            vehicle_gt(0, car(0.0, 0.0, 0.0)),
            vehicle_gt(0, car(0.75, 0.0, 0.0)),
        ],
        vec![
            pred(0, car(0.2, 0.0, 0.0), WaymoClass::Vehicle, 0.9),
            pred(0, car(-0.6, 0.0, 0.0), WaymoClass::Vehicle, 0.6),
        ],
    ));
    cases.push((vec![], vec![]));
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("cases.json");
    let payload: Vec<Value> = cases.iter().map(|(g, p)| case_json(g, p)).collect();
    std::fs::write(&input, serde_json::to_vec(&payload).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/waymo_metrics_oracle.py");
    let out = Command::new(WAYMO_METRICS.python().unwrap())
        .arg(&script)
        .arg(&input)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "official op failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let official: Value = serde_json::from_str(stdout.trim()).expect("the script prints one json list");
    let official = official.as_array().unwrap();
    assert_eq!(official.len(), cases.len());
    let (mut matched, mut worst, mut nonzero) = (0, 0.0f64, 0);
    for (i, ((g, p), theirs)) in cases.iter().zip(official).enumerate() {
        worst = worst.max(compare(&eval(g, p), theirs, i));
        matched += p.len();
        nonzero += theirs
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["ap"].as_f64() != Some(0.0))
            .count();
    }
    eprintln!(
        "{} cases, {matched} predictions, {nonzero} non-zero official APs; max |ours - official| = {worst:e}",
        cases.len()
    );
    assert!(nonzero > 100, "too few non-trivial APs: {nonzero}");
    assert!(
        matched > 200,
        "the random cases should hold a few hundred predictions, got {matched}"
    );
}
