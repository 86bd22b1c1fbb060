//! The results reader on hostile input: the inputs the fuzzer found (`fuzz/regressions/results/`) replayed through
//! the target's own entry point (`fuzz/entries/eval.rs`, which also evaluates what it accepts against the tiny
//! fixture), a genuine results file of that fixture and damaged copies of it, and the bad values a results file
//! can hold, each refused by name.

use std::path::Path;

use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
use calico_eval::{Error, parse_results};
use calico_testkit::fuzz::{damaged_copies, replay_regressions};

#[allow(dead_code)]
#[path = "../../../fuzz/entries/eval.rs"]
mod entries;

#[test]
fn results_inputs_replay() {
    let dir = tempfile::tempdir().unwrap();
    write_fixture(dir.path(), &FixtureSpec::tiny()).unwrap();
    if let Err(files) = replay_regressions("results", |d| entries::results(d, dir.path())) {
        panic!("regression inputs panic again: {files:#?}");
    }
    let genuine = entries::genuine_results(dir.path());
    assert!(
        parse_results(&genuine, Path::new("genuine.json"))
            .unwrap()
            .num_boxes()
            > 0
    );
    for input in damaged_copies(&genuine) {
        entries::results(&input, dir.path());
    }
}

#[test]
fn bad_numbers_and_nesting_are_refused_by_name() {
    let good = r#"{"sample_token":"s","translation":[1,2,0],"size":[1,2,1],"rotation":[1,0,0,0],"velocity":[0,0],"detection_name":"car","detection_score":0.5,"attribute_name":""}"#;
    let file = |boxes: &str| {
        format!(
            r#"{{"meta":{{"use_camera":false,"use_lidar":true,"use_radar":false,"use_map":false,"use_external":false}},"results":{{"s":[{boxes}]}}}}"#
        )
    };
    assert!(parse_results(file(good).as_bytes(), Path::new("r.json")).is_ok());
    for (bad, what) in [
        (good.replace("0.5", "NaN"), "a NaN score"),
        (good.replace("0.5", "1e999"), "a score beyond f64"),
        (good.replace("[1,2,1]", "[1,-2,1]"), "a negative size"),
        (good.replace("[1,0,0,0]", "[0,0,0,0]"), "a zero quaternion"),
        (good.replace("[0,0]", "[Infinity,0]"), "an infinite velocity"),
    ] {
        let err = parse_results(file(&bad).as_bytes(), Path::new("bad.json")).expect_err(what);
        assert!(
            matches!(err, Error::Json { .. } | Error::BadBox { .. }),
            "{what}: {err}"
        );
        assert!(err.to_string().contains("bad.json"), "{what}: {err}");
    }
    let many = vec![good; 501].join(",");
    let err = parse_results(file(&many).as_bytes(), Path::new("many.json")).unwrap_err();
    assert!(matches!(err, Error::TooManyBoxes { count: 501, .. }), "{err}");
    // Every level of the format is typed, so deep nesting is refused at its first wrong level; an unknown
    // top-level key is refused too (deny_unknown_fields) before its value is read.
    let deep = "[".repeat(100_000);
    for doc in [
        format!(r#"{{"meta":{deep}"#),
        format!(r#"{{"results":{{"s":{deep}"#),
        format!(r#"{{"x":{deep}"#),
    ] {
        let err = parse_results(doc.as_bytes(), Path::new("deep.json")).unwrap_err();
        assert!(
            matches!(err, Error::Json { .. }) && err.to_string().contains("deep.json"),
            "{err}"
        );
    }
}
