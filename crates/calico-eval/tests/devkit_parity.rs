//! Opt-in parity with nuscenes-devkit 1.2.0 (`CALICO_PYTHON_TESTS=1`).
//!
//! Uses calico-testkit's virtualenv `target/py/devkit` (`nuscenes-devkit==1.2.0`, created on first run),
//! writes a seeded world (tables with calico-data's `Tables::write_dir`, predictions with
//! [`calico_eval::write_results`]) full of edge cases: empty classes (trailer, construction vehicle: GT none,
//! a few false positives), scores on a 0.05 / 0.1 grid (many ties), boxes exactly at the class ranges (50, 40,
//! 30 m), single-annotation instances (NaN GT velocity), annotations without attributes, bicycles and a
//! motorcycle in a bicycle rack, GT with zero points, cones and barriers, ignored categories (animal), a sample
//! without predictions, and results keys in reversed order. It runs `DetectionEval(...).main(plot_examples=0,
//! render_curves=False)` through `tests/python/devkit_eval.py` and requires mAP, NDS, every TP error, and every
//! per-class AP (per threshold too) and TP error to equal ours to 1e-6, for a `splits.json` split and for the
//! official `mini_val` split.
//!
//! `metric_time_vs_devkit` (also `--ignored`) times both on a 200-sample world, side by side in one run.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use calico_data::DetectionClass;
use calico_data::nuscenes::{NuScenes, Split};
use calico_eval::detection::TpMetric;
use calico_eval::{evaluate, evaluate_results_file, load_eval_set, read_results, write_results};
use calico_testkit::envs::NUSCENES_DEVKIT;
use calico_testkit::python_tests_enabled;
use common::{WorldSpec, write_world};
use serde_json::Value;

fn enabled() -> bool {
    python_tests_enabled("run the nuscenes-devkit DetectionEval parity test")
}

fn run_devkit(root: &Path, version: &str, split: &str, results: &Path) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/devkit_eval.py");
    let out = Command::new(NUSCENES_DEVKIT.python().unwrap())
        .arg(&script)
        .arg(root)
        .arg(version)
        .arg(split)
        .arg(results)
        .arg(root.join("devkit-out"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "devkit failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.trim()).expect("the script prints one json object")
}

fn close(ours: f64, theirs: &Value, what: &str) {
    match theirs.as_f64() {
        Some(t) => assert!((ours - t).abs() <= 1e-6, "{what}: ours {ours} devkit {t}"),
        None => assert!(
            ours.is_nan() && theirs.is_null(),
            "{what}: ours {ours} devkit {theirs}"
        ),
    }
}

fn check_world(spec: &WorldSpec) {
    let dir = tempfile::tempdir().unwrap();
    let (_, sub) = write_world(dir.path(), spec);
    let results = dir.path().join("results.json");
    write_results(&results, &sub).unwrap();
    let (version, split) = (spec.version(), spec.split());
    let nusc = NuScenes::open(dir.path(), version).unwrap();
    let read = read_results(&results).unwrap();
    assert_eq!(read, sub, "write_results / read_results round trip");
    let (set, gt_counts, pred_counts) = load_eval_set(&nusc, &Split::parse(split), &read, &results).unwrap();
    let ours = evaluate(&set);
    let theirs = run_devkit(dir.path(), version, split, &results);
    eprintln!(
        "devkit: mAP {} NDS {} {:?}",
        theirs["mean_ap"], theirs["nd_score"], theirs["filter_counts"]
    );
    eprintln!(
        "ours:   mAP {} NDS {} gt {gt_counts:?} pred {pred_counts:?}",
        ours.mean_ap, ours.nds
    );
    // The devkit prints predictions' counts first, then GT's.
    let counts =
        |c: calico_eval::FilterCounts| [c.total, c.after_distance, c.after_points, c.after_bike_racks];
    let printed: Vec<usize> = theirs["filter_counts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_str().unwrap().rsplit(' ').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(printed, [counts(pred_counts), counts(gt_counts)].concat());
    assert!(gt_counts.after_distance < gt_counts.total && gt_counts.after_points < gt_counts.after_distance);
    assert!(
        gt_counts.after_bike_racks < gt_counts.after_points,
        "the rack filter must bite"
    );
    close(ours.mean_ap, &theirs["mean_ap"], "mAP");
    close(ours.nds, &theirs["nd_score"], "NDS");
    for m in TpMetric::ALL {
        close(
            ours.tp_errors[m as usize],
            &theirs["tp_errors"][m.devkit_name()],
            m.short_name(),
        );
    }
    for c in &ours.per_class {
        let name = c.class.name();
        close(c.ap, &theirs["mean_dist_aps"][name], &format!("{name} AP"));
        for (t, th) in ["0.5", "1.0", "2.0", "4.0"].iter().enumerate() {
            close(
                c.ap_per_threshold[t],
                &theirs["label_aps"][name][th],
                &format!("{name} AP@{th}"),
            );
        }
        for m in TpMetric::ALL {
            let t = &theirs["label_tp_errors"][name][m.devkit_name()];
            close(c.tp_errors[m as usize], t, &format!("{name} {}", m.short_name()));
        }
    }
    // The world must actually exercise the metrics: some classes detected well, empty classes at 0.
    assert!(ours.mean_ap > 0.1 && ours.mean_ap < 0.9, "mAP {}", ours.mean_ap);
    assert_eq!(ours.per_class[DetectionClass::Trailer.index()].ap, 0.0);
    let report = evaluate_results_file(dir.path(), version, split, &results).unwrap();
    assert_eq!(report.map, ours.mean_ap);
}

#[test]
fn detection_metrics_equal_devkit_on_a_custom_split() {
    if enabled() {
        check_world(&WorldSpec::small());
    }
}

#[test]
fn detection_metrics_equal_devkit_on_mini_val_in_results_order() {
    if enabled() {
        check_world(&WorldSpec {
            scenes: 2,
            mini: true,
            seed: 8,
            ..WorldSpec::small()
        });
    }
}

fn uptime() -> String {
    Command::new("uptime")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

#[test]
#[ignore = "timing figure: CALICO_PYTHON_TESTS=1 cargo test -p calico-eval --test devkit_parity -- --ignored --nocapture"]
fn metric_time_vs_devkit() {
    if !enabled() {
        return;
    }
    let spec = WorldSpec {
        scenes: 4,
        samples_per_scene: 50,
        objects_per_scene: 240,
        false_positives: 15,
        seed: 3,
        mini: false,
    };
    let dir = tempfile::tempdir().unwrap();
    let (tables, sub) = write_world(dir.path(), &spec);
    let results = dir.path().join("results.json");
    write_results(&results, &sub).unwrap();
    eprintln!(
        "world: {} samples, {} annotations, {} predictions ({:.1} per sample)",
        tables.sample.len(),
        tables.sample_annotation.len(),
        sub.num_boxes(),
        sub.num_boxes() as f64 / tables.sample.len() as f64
    );
    eprintln!("uptime before: {}", uptime());
    let mut ours_headline = Vec::new();
    let mut ours_full = Vec::new();
    let mut ours_metrics = None;
    for _ in 0..3 {
        let t0 = Instant::now();
        let nusc = NuScenes::open(dir.path(), common::VERSION).unwrap();
        let read = read_results(&results).unwrap();
        let (set, _, _) = load_eval_set(&nusc, &Split::parse(common::SPLIT), &read, &results).unwrap();
        let m = evaluate(&set);
        ours_headline.push(t0.elapsed().as_secs_f64());
        ours_metrics = Some(m);
        let t0 = Instant::now();
        let r = evaluate_results_file(dir.path(), common::VERSION, common::SPLIT, &results).unwrap();
        ours_full.push(t0.elapsed().as_secs_f64());
        std::hint::black_box(r);
    }
    let t0 = Instant::now();
    let theirs = run_devkit(dir.path(), common::VERSION, common::SPLIT, &results);
    let devkit_wall = t0.elapsed().as_secs_f64();
    eprintln!("uptime after: {}", uptime());
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let dk = |k: &str| theirs[k].as_f64().unwrap();
    eprintln!(
        "FIGURE calico-eval open+read+load+metrics: {:.3} s (min of 3: {:?}); with per_distance bands: {:.3} s",
        min(&ours_headline),
        ours_headline,
        min(&ours_full)
    );
    eprintln!(
        "FIGURE devkit NuScenes(): {:.3} s, DetectionEval.__init__ (load+filter): {:.3} s, main() (metrics): {:.3} s, \
         total {:.3} s; process wall incl. python start and imports {:.3} s",
        dk("time_open_s"),
        dk("time_load_filter_s"),
        dk("time_main_s"),
        dk("time_open_s") + dk("time_load_filter_s") + dk("time_main_s"),
        devkit_wall
    );
    let ours = ours_metrics.unwrap();
    eprintln!(
        "devkit mAP {} NDS {}; ours mAP {} NDS {}",
        theirs["mean_ap"], theirs["nd_score"], ours.mean_ap, ours.nds
    );
    close(ours.mean_ap, &theirs["mean_ap"], "mAP");
    close(ours.nds, &theirs["nd_score"], "NDS");
}
