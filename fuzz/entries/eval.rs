//! The fuzz entry point of calico-eval's results reader, shared by the `results` cargo-fuzz target and the replay
//! test (`crates/calico-eval/tests/fuzz_regressions.rs`): arbitrary bytes as a nuScenes `results.json`, parsed
//! and validated, written back and read again, then evaluated against the tiny fixture's ground truth. Errors
//! are expected and must name the file; a panic is a bug.

use std::path::Path;
use std::sync::OnceLock;

use calico_data::nuscenes::fixture::FixtureSpec;
use calico_data::nuscenes::{NuScenes, Split};
use calico_eval::{Meta, PredictedBox, Results, Submission, evaluate, load_eval_set, parse_results};

/// The name errors must carry.
const ORIGIN: &str = "fuzz-results.json";

fn fixture(root: &Path) -> Option<&'static NuScenes> {
    static NUSC: OnceLock<Option<NuScenes>> = OnceLock::new();
    NUSC.get_or_init(|| NuScenes::open(root, &FixtureSpec::tiny().version).ok())
        .as_ref()
}

/// A results file, evaluated on the fixture's `fixture_val` split when it covers it.
pub fn results(data: &[u8], root: &Path) {
    let origin = Path::new(ORIGIN);
    let sub = match parse_results(data, origin) {
        Ok(sub) => sub,
        Err(e) => {
            assert!(
                e.to_string().contains(ORIGIN),
                "error does not name the file: {e}"
            );
            return;
        }
    };
    let written = serde_json::to_vec(&sub).expect("a valid submission serialises");
    let again = parse_results(&written, origin).expect("what was accepted reads back");
    assert_eq!(again, sub, "a submission reads back as written");
    let Some(nusc) = fixture(root) else {
        return;
    };
    if let Ok((set, _, _)) = load_eval_set(nusc, &Split::parse("fixture_val"), &sub, origin) {
        let m = evaluate(&set);
        assert!(
            (0.0..=1.0).contains(&m.nds) && (0.0..=1.0).contains(&m.mean_ap),
            "{m:?}"
        );
    }
}

/// The fixture's ground truth of `fixture_val` as a results file (every box a score-1 prediction): the seed.
pub fn genuine_results(root: &Path) -> Vec<u8> {
    let nusc = NuScenes::open(root, &FixtureSpec::tiny().version).unwrap();
    let samples = calico_eval::boxes::split_samples(&nusc, &Split::parse("fixture_val")).unwrap();
    let t = nusc.tables();
    let results = samples
        .iter()
        .map(|&s| {
            let token = t.sample[s].token.clone();
            let boxes = t
                .sample_annotation
                .iter()
                .filter(|a| a.sample_token == token)
                .filter_map(|a| {
                    let inst = t.instance.iter().find(|i| i.token == a.instance_token)?;
                    let cat = t.category.iter().find(|c| c.token == inst.category_token)?;
                    Some(PredictedBox {
                        sample_token: token.clone(),
                        translation: a.translation,
                        size: a.size,
                        rotation: a.rotation,
                        velocity: [0.0, 0.0],
                        detection_name: calico_data::DetectionClass::from_category(&cat.name)?,
                        detection_score: 1.0,
                        attribute_name: String::new(),
                        num_pts: None,
                        ego_translation: None,
                    })
                })
                .collect();
            (token, boxes)
        })
        .collect();
    let sub = Submission {
        meta: Meta::lidar(),
        results: Results(results),
    };
    serde_json::to_vec(&sub).unwrap()
}
