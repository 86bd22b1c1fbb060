//! Always-on end-to-end checks on a generated nuScenes-format world: the report's shape, a perfect submission,
//! and the strict reading / writing of results files.

mod common;

use calico_data::DetectionClass;
use calico_data::nuscenes::{NuScenes, Split};
use calico_eval::{
    Error, PredictedBox, Results, Submission, evaluate_results_file, load_eval_set, read_results,
    write_results,
};
use common::{WorldSpec, write_world};

fn gt_as_predictions(nusc: &NuScenes, sub: &Submission) -> Submission {
    let t = nusc.tables();
    let cat = |inst: &str| {
        let i = t.instance.iter().find(|i| i.token == inst).unwrap();
        t.category
            .iter()
            .find(|c| c.token == i.category_token)
            .unwrap()
            .name
            .clone()
    };
    let results = sub
        .results
        .0
        .iter()
        .map(|(token, _)| {
            let boxes = t
                .sample_annotation
                .iter()
                // Zero-point GT is not evaluated, so a prediction there would be a false positive.
                .filter(|a| &a.sample_token == token && a.num_lidar_pts + a.num_radar_pts > 0)
                .filter_map(|a| {
                    let class = DetectionClass::from_category(&cat(&a.instance_token))?;
                    Some(PredictedBox {
                        sample_token: token.clone(),
                        translation: a.translation,
                        size: a.size,
                        rotation: a.rotation,
                        velocity: [0.0, 0.0],
                        detection_name: class,
                        detection_score: 0.5,
                        attribute_name: String::new(),
                        num_pts: None,
                        ego_translation: None,
                    })
                })
                .collect();
            (token.clone(), boxes)
        })
        .collect();
    Submission {
        meta: sub.meta,
        results: Results(results),
    }
}

#[test]
fn report_has_every_key_and_a_perfect_submission_scores_one() {
    let dir = tempfile::tempdir().unwrap();
    let spec = WorldSpec::small();
    let (_, sub) = write_world(dir.path(), &spec);
    let path = dir.path().join("results.json");
    write_results(&path, &sub).unwrap();
    let report = evaluate_results_file(dir.path(), spec.version(), spec.split(), &path).unwrap();
    let json = serde_json::to_value(&report).unwrap();
    for key in ["mAP", "NDS", "tp_errors", "per_class", "per_distance"] {
        assert!(json.get(key).is_some(), "missing {key}");
    }
    for m in ["ATE", "ASE", "AOE", "AVE", "AAE"] {
        assert!(json["tp_errors"][m].is_number());
        assert!(json["per_class"]["car"][m].is_number());
    }
    assert!(
        json["per_class"]["traffic_cone"].get("AOE").is_none(),
        "skipped metrics are left out"
    );
    assert!(json["per_class"]["barrier"]["AOE"].is_number());
    for band in ["0-20", "20-30", ">30"] {
        assert!(json["per_distance"][band]["mAP"].is_number());
    }
    let bands: usize = report.per_distance.0.iter().map(|(_, b)| b.num_gt).sum();
    assert_eq!(
        bands, report.gt_boxes.after_bike_racks,
        "the bands partition the evaluated GT"
    );
    assert!(report.map > 0.05 && report.map < 0.95);

    let nusc = NuScenes::open(dir.path(), spec.version()).unwrap();
    let perfect = gt_as_predictions(&nusc, &sub);
    let (set, _, pred_counts) = load_eval_set(&nusc, &Split::parse(spec.split()), &perfect, &path).unwrap();
    assert!(
        pred_counts.after_bike_racks < pred_counts.after_points,
        "rack filter applies to predictions"
    );
    let m = calico_eval::evaluate(&set);
    for c in &m.per_class {
        let has_gt = set
            .samples
            .iter()
            .any(|s| s.gt.iter().any(|b| b.class == c.class));
        if has_gt {
            assert!((c.ap - 1.0).abs() < 1e-9, "{:?} AP {}", c.class, c.ap);
            assert!(
                c.tp_errors[0].abs() < 1e-12 && c.tp_errors[1].abs() < 1e-12,
                "{c:?}"
            );
        } else {
            assert_eq!(c.ap, 0.0, "{:?} has no GT", c.class);
        }
    }
}

fn write_raw(dir: &std::path::Path, text: &str) -> std::path::PathBuf {
    let p = dir.join("raw.json");
    std::fs::write(&p, text).unwrap();
    p
}

const META: &str = r#""meta": {"use_camera": false, "use_lidar": true, "use_radar": false, "use_map": false, "use_external": false}"#;

fn one_box(fields: &str) -> String {
    format!(
        r#"{{{META}, "results": {{"s1": [{{"sample_token": "s1", "translation": [1, 2, 3], "size": [1, 2, 1],
        "rotation": [1, 0, 0, 0], "velocity": [0, 0], "detection_name": "car", "detection_score": 0.5{fields}}}]}}}}"#
    )
}

#[test]
fn strict_reading_names_the_file_and_the_box() {
    let dir = tempfile::tempdir().unwrap();
    let ok = write_raw(dir.path(), &one_box(r#", "attribute_name": """#));
    assert_eq!(read_results(&ok).unwrap().num_boxes(), 1);
    let missing = write_raw(dir.path(), &one_box(""));
    let err = read_results(&missing).unwrap_err();
    assert!(
        matches!(err, Error::Json { .. }) && err.to_string().contains("attribute_name"),
        "{err}"
    );
    assert!(
        err.to_string().contains("raw.json") && err.to_string().contains("line"),
        "{err}"
    );
    let bad_attr = write_raw(dir.path(), &one_box(r#", "attribute_name": "vehicle.flying""#));
    let err = read_results(&bad_attr).unwrap_err();
    assert!(
        matches!(err, Error::BadBox { ref sample_token, index: 0, .. } if sample_token == "s1"),
        "{err}"
    );
    let null_vel = write_raw(
        dir.path(),
        &one_box(r#", "attribute_name": "", "velocity": null"#),
    );
    assert!(read_results(&null_vel).is_err());
    let text = one_box(r#", "attribute_name": """#)
        .replace(r#""detection_name": "car""#, r#""detection_name": "tram""#);
    let err = read_results(&write_raw(dir.path(), &text)).unwrap_err();
    assert!(err.to_string().contains("tram"), "{err}");
    let text = one_box(r#", "attribute_name": """#).replace(r#""size": [1, 2, 1]"#, r#""size": [1, 0, 1]"#);
    assert!(matches!(
        read_results(&write_raw(dir.path(), &text)),
        Err(Error::BadBox { .. })
    ));
}

#[test]
fn writer_refuses_nan_and_split_mismatches_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let spec = WorldSpec::small();
    let (_, mut sub) = write_world(dir.path(), &spec);
    let path = dir.path().join("results.json");
    let good = sub.clone();
    let (token, boxes) = sub.results.0.iter_mut().find(|(_, b)| !b.is_empty()).unwrap();
    boxes[0].velocity[1] = f64::NAN;
    let token = token.clone();
    let err = write_results(&path, &sub).unwrap_err();
    assert!(
        matches!(err, Error::BadBox { ref sample_token, .. } if *sample_token == token),
        "{err}"
    );
    assert!(!path.exists(), "nothing written");

    let mut short = good.clone();
    let (dropped, _) = short.results.0.pop().unwrap();
    write_results(&path, &short).unwrap();
    let err = evaluate_results_file(dir.path(), spec.version(), spec.split(), &path).unwrap_err();
    assert!(err.to_string().contains(&dropped), "{err}");
    let err = evaluate_results_file(dir.path(), spec.version(), "nope", &path).unwrap_err();
    assert!(err.to_string().contains("nope"), "{err}");
}
