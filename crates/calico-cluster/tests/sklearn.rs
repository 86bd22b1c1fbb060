//! Exactness against scikit-learn itself (opt-in: `CALICO_PYTHON_TESTS=1`).
//!
//! On first run it creates its own virtualenv in `target/py/sklearn` (pinned numpy + scikit-learn from PyPI,
//! through calico-testkit), then clusters several seeded clouds with both and requires identical core points,
//! identical labels with [`BorderRule::SklearnOrder`] (ids included) and, with [`BorderRule::NearestCore`],
//! identical noise and the same partition of the core points.

use std::path::Path;
use std::process::Command;

use calico_cluster::synthetic::{SceneConfig, driving_scene};
use calico_cluster::{BorderRule, Dbscan, DbscanParams, Dims, canonical_labels};
use calico_testkit::{PythonEnv, python_tests_enabled};
use rand::{Rng, SeedableRng};

/// numpy and scikit-learn, pinned (with scipy, joblib and threadpoolctl, scikit-learn's own dependencies).
const SKLEARN: PythonEnv = PythonEnv::new(
    "sklearn",
    &[
        "numpy==2.4.6",
        "scipy==1.17.1",
        "joblib==1.6.0",
        "threadpoolctl==3.8.0",
        "scikit-learn==1.9.1",
    ],
);

fn sklearn(
    python: &Path,
    dir: &Path,
    pts: &[[f32; 3]],
    dims: Dims,
    eps: f64,
    min: usize,
) -> (Vec<i32>, Vec<bool>) {
    let (p, l, c) = (dir.join("pts.f32"), dir.join("labels.i32"), dir.join("core.u8"));
    std::fs::write(
        &p,
        pts.iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/reference/sklearn_oracle.py");
    let status = Command::new(python)
        .arg(script)
        .arg(&p)
        .arg(dims.count().to_string())
        .arg(eps.to_string())
        .arg(min.to_string())
        .arg(&l)
        .arg(&c)
        .status()
        .unwrap();
    assert!(status.success());
    let labels = std::fs::read(&l)
        .unwrap()
        .chunks_exact(4)
        .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let core = std::fs::read(&c).unwrap().iter().map(|&b| b == 1).collect();
    (labels, core)
}

fn clouds() -> Vec<(&'static str, Vec<[f32; 3]>)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let uniform: Vec<[f32; 3]> = (0..5000)
        .map(|_| {
            [
                rng.random_range(-20.0..20.0),
                rng.random_range(-20.0..20.0),
                rng.random_range(-1.0..1.0),
            ]
        })
        .collect();
    let lattice: Vec<[f32; 3]> = (0..2000)
        .map(|i| {
            [
                (i % 40) as f32 * 0.25,
                (i / 40) as f32 * 0.25,
                ((i * 7) % 3) as f32 * 0.25,
            ]
        })
        .collect();
    let sweep = driving_scene(&SceneConfig::sweep(0)).points;
    let multi: Vec<[f32; 3]> = driving_scene(&SceneConfig::ten_sweeps(4))
        .points
        .into_iter()
        .filter(|p| p[2] > -1.6 && p[0].abs() < 30.0 && p[1].abs() < 30.0)
        .collect();
    vec![
        ("uniform", uniform),
        ("lattice", lattice),
        ("sweep", sweep),
        ("multi-sweep non-ground", multi),
    ]
}

#[test]
fn identical_to_scikit_learn() {
    if !python_tests_enabled("compare with scikit-learn (creates target/py/sklearn)") {
        return;
    }
    let python = SKLEARN.python().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut compared = 0;
    for (name, pts) in clouds() {
        for (dims, eps, min) in [
            (Dims::Xyz, 0.5, 5),
            (Dims::Xy, 0.75, 5),
            (Dims::Xyz, 0.25, 3),
            (Dims::Xy, 0.5, 10),
        ] {
            let (sk_labels, sk_core) = sklearn(&python, dir.path(), &pts, dims, eps, min);
            let run = |border| {
                Dbscan::new(DbscanParams {
                    eps_m: eps,
                    min_samples: min,
                    dims,
                    border,
                })
                .unwrap()
                .run(&pts)
                .unwrap()
            };
            let ours = run(BorderRule::SklearnOrder);
            let what = format!("{name} {dims:?} eps {eps} min {min}");
            assert_eq!(ours.core, sk_core, "core points differ: {what}");
            assert_eq!(ours.labels, sk_labels, "labels differ: {what}");
            let near = run(BorderRule::NearestCore);
            assert_eq!(near.core, sk_core, "core points differ (nearest-core): {what}");
            let core_only = |l: &[i32]| -> Vec<i32> {
                canonical_labels(
                    &l.iter()
                        .zip(&sk_core)
                        .filter(|(_, c)| **c)
                        .map(|(l, _)| *l)
                        .collect::<Vec<_>>(),
                )
            };
            assert_eq!(
                core_only(&near.labels),
                core_only(&sk_labels),
                "core partition differs: {what}"
            );
            let noise = |l: &[i32]| l.iter().map(|&x| x < 0).collect::<Vec<_>>();
            assert_eq!(noise(&near.labels), noise(&sk_labels), "noise differs: {what}");
            compared += 1;
        }
    }
    assert_eq!(compared, 16);
}
