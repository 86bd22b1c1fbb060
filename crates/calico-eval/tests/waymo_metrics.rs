//! Waymo 3-D detection metrics: hand-made cases with answers worked out by hand, a permutation property, and
//! ground truth read back from a written Waymo file. Parity with the official op is in `waymo_parity.rs`.

mod waymo_common;

use calico_data::waymo::proto::{self, LabelType};
use calico_data::waymo::{DifficultyLevel, transform_from_matrix, write_frames};
use calico_data::{DatasetKind, DatasetSpec, LoadOptions, WaymoClass, open_dataset};
use calico_eval::waymo::{
    WaymoEvalConfig, WaymoFrameKey, WaymoLevel, WaymoReport, evaluate_waymo, waymo_ground_truth,
};
use calico_geometry::Box3d;
use nalgebra::{Matrix4, Point3};
use proptest::prelude::*;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use waymo_common::*;

#[test]
fn perfect_predictions_give_ap_one_everywhere() {
    let mut gts = Vec::new();
    let mut preds = Vec::new();
    for f in 0..4 {
        let boxes = [
            (car(10.0 + f as f32, 3.0, 0.2), WaymoClass::Vehicle),
            (car(-20.0, 5.0 * f as f32, -2.0), WaymoClass::Vehicle),
            (
                Box3d::new(Point3::new(5.0, -4.0, 0.9), [0.8, 0.9, 1.8], 1.0),
                WaymoClass::Pedestrian,
            ),
            (
                Box3d::new(Point3::new(8.0, 9.0, 0.8), [0.7, 1.8, 1.6], -0.5),
                WaymoClass::Cyclist,
            ),
            (
                Box3d::new(Point3::new(15.0, -9.0, 2.5), [0.6, 0.2, 0.8], 3.0),
                WaymoClass::Sign,
            ),
        ];
        for (i, (b, c)) in boxes.into_iter().enumerate() {
            gts.push(gt(f, b, c, DifficultyLevel::Unknown, 3 + 10 * i as i32));
            preds.push(pred(f, b, c, 0.3 + 0.1 * i as f32));
        }
    }
    let r = eval(&gts, &preds);
    for class in [
        WaymoClass::Vehicle,
        WaymoClass::Pedestrian,
        WaymoClass::Sign,
        WaymoClass::Cyclist,
    ] {
        for level in WaymoLevel::ALL {
            let m = r.class(class).unwrap().level(level);
            close(m.ap, 1.0, "AP");
            close(m.aph, 1.0, "APH");
        }
    }
    close(r.map_l1, 1.0, "mAP L1");
    close(r.maph_l2, 1.0, "mAPH L2");
    assert_eq!(r.num_frames, 4);
    // The first box of each frame has 3 points and an unknown level: LEVEL_2 only.
    assert_eq!(r.vehicle.as_ref().unwrap().l1.num_ground_truth, 4);
    assert_eq!(r.vehicle.as_ref().unwrap().l2.num_ground_truth, 8);
}

#[test]
fn a_false_positive_ranked_above_the_true_positive_halves_ap() {
    let gts = vec![vehicle_gt(0, car(10.0, 0.0, 0.0))];
    let fp = pred(0, car(30.0, 0.0, 0.0), WaymoClass::Vehicle, 0.9);
    let tp = pred(0, car(10.0, 0.0, 0.0), WaymoClass::Vehicle, 0.5);
    // Cutoffs <= 0.5: P 1/2, R 1. Cutoffs in (0.5, 0.9]: R 0 (P set to 1). Envelope 1/2 over [0, 1]: AP 1/2.
    let r = eval(&gts, &[fp.clone(), tp.clone()]);
    close(r.vehicle.as_ref().unwrap().l1.ap, 0.5, "FP first");
    let curve = &r.vehicle.as_ref().unwrap().l1.curve;
    assert_eq!((curve[50].tps, curve[50].fps, curve[50].fns), (1, 1, 0));
    assert_eq!((curve[51].tps, curve[51].fps, curve[51].fns), (0, 1, 1));
    assert_eq!(curve[51].precision, 1.0);
    // The other way round every cutoff has precision 1: AP 1.
    let (mut fp_low, mut tp_high) = (fp, tp);
    fp_low.score = 0.5;
    tp_high.score = 0.9;
    close(
        eval(&gts, &[fp_low, tp_high]).vehicle.unwrap().l1.ap,
        1.0,
        "TP first",
    );
}

#[test]
fn heading_errors_weight_aph() {
    // Two cars, one found facing backwards: precision_ha = (1 + 0) / 2 on a recall-1 curve, so APH 1/2.
    let a = car(10.0, 0.0, 0.4);
    let b = car(-10.0, 5.0, -1.0);
    let mut flipped = b;
    flipped.yaw_rad += PI;
    let gts = vec![vehicle_gt(0, a), vehicle_gt(0, b)];
    let r = eval(
        &gts,
        &[
            pred(0, a, WaymoClass::Vehicle, 0.8),
            pred(0, flipped, WaymoClass::Vehicle, 0.8),
        ],
    );
    let v = r.vehicle.unwrap();
    close(v.l1.ap, 1.0, "AP");
    assert!((v.l1.aph - 0.5).abs() < 1e-5, "APH {}", v.l1.aph);
    // A square pedestrian turned by π/2 keeps IoU 1 and gets heading accuracy 1/2.
    let p = Box3d::new(Point3::new(3.0, 3.0, 0.9), [0.8, 0.8, 1.8], 0.1);
    let mut turned = p;
    turned.yaw_rad += PI / 2.0;
    let gts = vec![gt(1, p, WaymoClass::Pedestrian, DifficultyLevel::Level1, 50)];
    let r = eval(&gts, &[pred(1, turned, WaymoClass::Pedestrian, 0.7)]);
    let ped = r.pedestrian.unwrap();
    close(ped.l1.ap, 1.0, "pedestrian AP");
    assert!((ped.l1.aph - 0.5).abs() < 1e-5, "pedestrian APH {}", ped.l1.aph);
}

#[test]
fn level_1_and_level_2_split_as_the_official_tool() {
    let a = car(10.0, 0.0, 0.0); // LEVEL_1
    let b = car(20.0, 0.0, 0.0); // stored LEVEL_2 with many points
    let c = car(30.0, 0.0, 0.0); // unknown, 3 points: LEVEL_2
    let d = car(40.0, 0.0, 0.0); // no points: dropped
    let e = car(50.0, 0.0, 0.0); // unknown, 6 points: LEVEL_1
    let v = WaymoClass::Vehicle;
    let gts = vec![
        gt(0, a, v, DifficultyLevel::Level1, 100),
        gt(0, b, v, DifficultyLevel::Level2, 50),
        gt(0, c, v, DifficultyLevel::Unknown, 3),
        gt(0, d, v, DifficultyLevel::Level1, 0),
        gt(0, e, v, DifficultyLevel::Unknown, 6),
    ];
    let preds = vec![pred(0, a, v, 0.8), pred(0, b, v, 0.7)];
    let r = eval(&gts, &preds);
    let m = r.vehicle.as_ref().unwrap();
    // L1: cutoffs <= 0.7 give TP 2 (the LEVEL_2 match counts), FN 1 (e; c is LEVEL_2): R 2/3, P 1; cutoffs in
    // (0.7, 0.8] R 1/2. Envelope 1 up to 2/3: AP 2/3.
    close(m.l1.ap, 2.0 / 3.0, "L1 AP");
    assert_eq!((m.l1.curve[0].tps, m.l1.curve[0].fns), (2, 1));
    // L2: FN 2 (c, e) then 3: R 1/2 and 1/4. AP 1/2.
    close(m.l2.ap, 0.5, "L2 AP");
    assert_eq!((m.l2.curve[0].tps, m.l2.curve[0].fns), (2, 2));
    assert_eq!((m.l1.num_ground_truth, m.l2.num_ground_truth), (2, 4));
    // A prediction on the box without points is a false positive (that box is not evaluated at all).
    let mut with_d = preds;
    with_d.push(pred(0, d, v, 0.9));
    let m = eval(&gts, &with_d).vehicle.unwrap();
    // L1: (P 2/3, R 2/3), (P 1/2, R 1/2), (R 0): envelope 2/3 on [0, 2/3]: AP 4/9.
    close(m.l1.ap, 4.0 / 9.0, "L1 AP with a prediction on an empty box");
}

#[test]
fn iou_threshold_is_inclusive() {
    // Pedestrians 1.5 long, 1 wide, 2 high, shifted 0.5 along x: intersection 1 × 1 × 2, union 4: IoU 1/2.
    let p = Box3d::new(Point3::new(0.0, 5.0, 1.0), [1.0, 1.5, 2.0], 0.0);
    let mut at = p;
    at.center.x += 0.5;
    let mut past = p;
    past.center.x += 0.5 + 1e-3;
    let gts = vec![gt(0, p, WaymoClass::Pedestrian, DifficultyLevel::Level1, 30)];
    close(
        eval(&gts, &[pred(0, at, WaymoClass::Pedestrian, 0.6)])
            .pedestrian
            .unwrap()
            .l1
            .ap,
        1.0,
        "IoU = 0.5",
    );
    close(
        eval(&gts, &[pred(0, past, WaymoClass::Pedestrian, 0.6)])
            .pedestrian
            .unwrap()
            .l1
            .ap,
        0.0,
        "IoU < 0.5",
    );
    // Vehicles need 0.7: a shift of dx along the length gives IoU (4 − dx) / (4 + dx), 0.7 at dx ≈ 0.7059.
    let gts = vec![vehicle_gt(0, car(0.0, 0.0, 0.0))];
    close(
        eval(&gts, &[pred(0, car(0.70, 0.0, 0.0), WaymoClass::Vehicle, 0.6)])
            .vehicle
            .unwrap()
            .l1
            .ap,
        1.0,
        "0.702",
    );
    close(
        eval(&gts, &[pred(0, car(0.72, 0.0, 0.0), WaymoClass::Vehicle, 0.6)])
            .vehicle
            .unwrap()
            .l1
            .ap,
        0.0,
        "0.695",
    );
    // A pedestrian-class prediction on a vehicle never matches.
    close(
        eval(&gts, &[pred(0, car(0.0, 0.0, 0.0), WaymoClass::Pedestrian, 0.6)])
            .vehicle
            .unwrap()
            .l1
            .ap,
        0.0,
        "class",
    );
}

#[test]
fn empty_classes_have_ap_zero_and_count_in_the_mean() {
    let gts = vec![
        vehicle_gt(0, car(10.0, 0.0, 0.0)),
        gt(
            0,
            car(0.0, 9.0, 0.0),
            WaymoClass::Sign,
            DifficultyLevel::Level1,
            9,
        ),
    ];
    let preds = vec![
        pred(0, car(10.0, 0.0, 0.0), WaymoClass::Vehicle, 0.9),
        pred(0, car(0.0, -9.0, 0.0), WaymoClass::Cyclist, 0.9),
    ];
    let r = evaluate_waymo(&gts, &preds, &WaymoEvalConfig::official()).unwrap();
    assert!(r.sign.is_none(), "signs are not in the official preset");
    let ped = r.pedestrian.as_ref().unwrap();
    assert_eq!((ped.l1.ap, ped.l2.aph, ped.l2.num_ground_truth), (0.0, 0.0, 0));
    let cyc = r.cyclist.as_ref().unwrap(); // predictions only
    assert_eq!((cyc.l1.ap, cyc.l1.num_predictions), (0.0, 1));
    close(r.map_l1, 1.0 / 3.0, "mAP L1");
    // No input at all: every AP 0, no panic.
    let r = evaluate_waymo(&[], &[], &WaymoEvalConfig::official()).unwrap();
    assert_eq!((r.map_l1, r.maph_l2, r.num_frames), (0.0, 0.0, 0));
    // A class with ground truth and no predictions.
    let r = evaluate_waymo(&gts, &[], &WaymoEvalConfig::official()).unwrap();
    assert_eq!(r.vehicle.unwrap().l2.ap, 0.0);
}

#[test]
fn equal_scores_match_in_input_order() {
    // Two identical boxes with equal scores on one car: the first in input order takes the match.
    let b = car(10.0, 0.0, 0.3);
    let mut flipped = b;
    flipped.yaw_rad += PI;
    let gts = vec![vehicle_gt(0, b)];
    let (good, bad) = (
        pred(0, b, WaymoClass::Vehicle, 0.5),
        pred(0, flipped, WaymoClass::Vehicle, 0.5),
    );
    let first_good = eval(&gts, &[good.clone(), bad.clone()]).vehicle.unwrap();
    let first_bad = eval(&gts, &[bad, good]).vehicle.unwrap();
    // One TP, one FP either way: P 1/2 at R 1, AP 1/2; APH follows the heading of the matched one.
    close(first_good.l1.ap, 0.5, "AP");
    close(first_bad.l1.ap, 0.5, "AP");
    assert!((first_good.l1.aph - 0.5).abs() < 1e-5, "{}", first_good.l1.aph);
    assert!(first_bad.l1.aph < 1e-5, "{}", first_bad.l1.aph);
    // Scores exactly at a cutoff are included in it.
    let r = eval(&gts, &[pred(0, b, WaymoClass::Vehicle, 0.5)])
        .vehicle
        .unwrap();
    assert_eq!((r.l1.curve[50].tps, r.l1.curve[51].tps), (1, 0));
}

#[test]
fn hungarian_matching_beats_greedy_by_score() {
    // P1 (high score) overlaps G1 (0.905) and G2 (0.758); P2 overlaps only G1 (0.739). The maximum total
    // matches P1–G2 and P2–G1, so both are found; a greedy matcher would give P1–G1 and leave P2 unmatched.
    let gts = vec![
        vehicle_gt(0, car(0.0, 0.0, 0.0)),
        vehicle_gt(0, car(0.75, 0.0, 0.0)),
    ];
    let preds = vec![
        pred(0, car(0.2, 0.0, 0.0), WaymoClass::Vehicle, 0.9),
        pred(0, car(-0.6, 0.0, 0.0), WaymoClass::Vehicle, 0.6),
    ];
    let v = eval(&gts, &preds).vehicle.unwrap();
    assert_eq!(
        (v.l1.curve[0].tps, v.l1.curve[0].fps, v.l1.curve[0].fns),
        (2, 0, 0)
    );
    // Above 0.6 P1 alone takes its best, G1: R 1/2, P 1. AP 1.
    assert_eq!((v.l1.curve[70].tps, v.l1.curve[70].fns), (1, 1));
    close(v.l1.ap, 1.0, "AP");
}

#[test]
fn no_label_zone_predictions_are_not_false_positives() {
    let gts = vec![vehicle_gt(0, car(10.0, 0.0, 0.0))];
    let mut nlz = pred(0, car(40.0, 0.0, 0.0), WaymoClass::Vehicle, 0.9);
    nlz.overlap_with_nlz = true;
    let r = eval(
        &gts,
        &[nlz, pred(0, car(10.0, 0.0, 0.0), WaymoClass::Vehicle, 0.5)],
    )
    .vehicle
    .unwrap();
    close(r.l1.ap, 1.0, "AP");
    assert_eq!(r.l1.curve[0].fps, 0);
}

#[test]
fn report_json_has_the_documented_keys_and_config_is_strict() {
    let gts = vec![vehicle_gt(0, car(10.0, 0.0, 0.0))];
    let r = evaluate_waymo(
        &gts,
        &[pred(0, car(10.0, 0.0, 0.0), WaymoClass::Vehicle, 0.9)],
        &WaymoEvalConfig::official(),
    )
    .unwrap();
    let v: Value = serde_json::to_value(&r).unwrap();
    assert!(v["vehicle"]["L1"]["AP"].as_f64().is_some());
    assert!(v["cyclist"]["L2"]["APH"].as_f64().is_some());
    for k in ["mAP_L1", "mAPH_L1", "mAP_L2", "mAPH_L2"] {
        assert!(v[k].as_f64().is_some(), "{k}");
    }
    assert!(v.get("sign").is_none());
    let back: WaymoReport = serde_json::from_value(v).unwrap();
    assert_eq!(back.map_l2, r.map_l2);

    let mut cfg = serde_json::to_value(WaymoEvalConfig::official()).unwrap();
    cfg["typo"] = json!(1);
    assert!(serde_json::from_value::<WaymoEvalConfig>(cfg).is_err());
    let mut bad = WaymoEvalConfig::official();
    bad.iou_thresholds.vehicle = 1.5;
    assert!(evaluate_waymo(&gts, &[], &bad).is_err());
    bad = WaymoEvalConfig::official();
    bad.classes.push(WaymoClass::Vehicle);
    assert!(bad.validate().is_err());
    let mut nan = pred(0, car(10.0, 0.0, 0.0), WaymoClass::Vehicle, 0.9);
    nan.score = f32::NAN;
    let err = evaluate_waymo(&gts, &[nan], &WaymoEvalConfig::official()).unwrap_err();
    assert!(err.to_string().contains("segment-00_1000000"), "{err}");
}

fn assert_same_report(a: &WaymoReport, b: &WaymoReport) {
    for class in [
        WaymoClass::Vehicle,
        WaymoClass::Pedestrian,
        WaymoClass::Sign,
        WaymoClass::Cyclist,
    ] {
        for level in WaymoLevel::ALL {
            let (x, y) = (
                a.class(class).unwrap().level(level),
                b.class(class).unwrap().level(level),
            );
            assert_eq!(x.ap, y.ap, "{class:?} {level:?} AP");
            assert!(
                (x.aph - y.aph).abs() < 1e-6,
                "{class:?} {level:?} APH {} vs {}",
                x.aph,
                y.aph
            );
            for (p, q) in x.curve.iter().zip(&y.curve) {
                assert_eq!((p.tps, p.fps, p.fns), (q.tps, q.fps, q.fns));
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn permuting_inputs_with_distinct_scores_keeps_the_result(seed in 0u64..10_000, frames in 1usize..5) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut gts, mut preds) = random_case(&mut rng, frames, true, None);
        let before = eval(&gts, &preds);
        preds.shuffle(&mut rng);
        gts.shuffle(&mut rng);
        assert_same_report(&before, &eval(&gts, &preds));
    }
}

fn label(x: f64, t: LabelType, level: Option<DifficultyLevel>, points: i32, id: &str) -> proto::Label {
    proto::Label {
        r#box: Some(proto::LabelBox {
            center_x: Some(x),
            center_y: Some(1.0),
            center_z: Some(0.5),
            width: Some(2.0),
            length: Some(4.0),
            height: Some(1.5),
            heading: Some(0.25),
        }),
        r#type: Some(t as i32),
        id: Some(id.into()),
        detection_difficulty_level: level.map(|l| l as i32),
        num_lidar_points_in_box: Some(points),
        ..Default::default()
    }
}

#[test]
fn ground_truth_comes_from_a_written_waymo_file() {
    let dir = tempfile::tempdir().unwrap();
    let identity = transform_from_matrix(&Matrix4::identity());
    let frame = |t_us: i64, labels: Vec<proto::Label>| proto::Frame {
        context: Some(proto::Context {
            name: Some("seg-a".into()),
            ..Default::default()
        }),
        timestamp_micros: Some(t_us),
        pose: Some(identity.clone()),
        laser_labels: labels,
        ..Default::default()
    };
    let frames = vec![
        frame(
            10,
            vec![
                label(5.0, LabelType::Vehicle, Some(DifficultyLevel::Level2), 40, "a"),
                label(9.0, LabelType::Unknown, None, 40, "skip"),
            ],
        ),
        frame(20, vec![label(7.0, LabelType::Pedestrian, None, 3, "b")]),
    ];
    write_frames(dir.path().join("segment-seg-a.tfrecord"), &frames).unwrap();
    let spec = DatasetSpec {
        kind: DatasetKind::Waymo,
        root: dir.path().to_path_buf(),
        version: String::new(),
        split: None,
        load: LoadOptions {
            sweeps: 1,
            min_distance_m: 0.0,
            load_images: false,
        },
    };
    let ds = open_dataset(&spec).unwrap();
    let gts = waymo_ground_truth(&ds).unwrap();
    assert_eq!(gts.len(), 2);
    assert_eq!(gts[0].frame, WaymoFrameKey::new("seg-a", 10));
    assert_eq!(
        (gts[0].class, gts[0].difficulty, gts[0].num_lidar_points),
        (WaymoClass::Vehicle, DifficultyLevel::Level2, 40)
    );
    assert_eq!(gts[0].box_in_vehicle.size_wlh_m, [2.0, 4.0, 1.5]);
    assert_eq!(gts[0].effective_level(), Some(WaymoLevel::L2));
    assert_eq!(
        gts[1].effective_level(),
        Some(WaymoLevel::L2),
        "unknown with 3 points"
    );
    // The sample of the same frame names the same key.
    let sample = ds.sample(1, &spec.load).unwrap();
    assert_eq!(WaymoFrameKey::of_sample(&sample), gts[1].frame);
}
