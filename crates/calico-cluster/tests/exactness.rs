//! The grid DBSCAN against the brute-force, scikit-learn-faithful reference on seeded clouds.

use calico_cluster::reference::dbscan_brute_force;
use calico_cluster::synthetic::{SceneConfig, driving_scene};
use calico_cluster::{BorderRule, Dbscan, DbscanParams, Dims, canonical_labels};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn params(eps_m: f64, min_samples: usize, dims: Dims, border: BorderRule) -> DbscanParams {
    DbscanParams {
        eps_m,
        min_samples,
        dims,
        border,
    }
}

/// Random blobs plus uniform noise, some points duplicated.
fn blobs(seed: u64, n: usize) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centers: Vec<[f32; 3]> = (0..8)
        .map(|_| {
            [
                rng.random_range(-10.0..10.0),
                rng.random_range(-10.0..10.0),
                rng.random_range(-2.0..2.0),
            ]
        })
        .collect();
    let mut pts = Vec::with_capacity(n);
    while pts.len() < n {
        let r: f32 = rng.random();
        let p = if r < 0.7 {
            let c = centers[rng.random_range(0..centers.len())];
            let s = rng.random_range(0.2..1.0f32);
            [
                c[0] + s * rng.random_range(-1.0..1.0f32),
                c[1] + s * rng.random_range(-1.0..1.0f32),
                c[2] + s * rng.random_range(-1.0..1.0f32),
            ]
        } else if r < 0.95 || pts.is_empty() {
            [
                rng.random_range(-12.0..12.0),
                rng.random_range(-12.0..12.0),
                rng.random_range(-3.0..3.0),
            ]
        } else {
            pts[rng.random_range(0..pts.len())]
        };
        pts.push(p);
    }
    pts
}

/// An integer lattice: many pairs exactly eps apart, the boundary case of `<= eps`.
fn lattice() -> Vec<[f32; 3]> {
    let mut pts = Vec::new();
    for i in 0..12 {
        for j in 0..9 {
            if (i * 7 + j * 3) % 5 != 0 {
                pts.push([i as f32 * 0.5, j as f32 * 0.5, ((i + j) % 2) as f32 * 0.5]);
            }
        }
    }
    pts
}

fn check_exact(pts: &[[f32; 3]], eps: f64, min: usize, dims: Dims) {
    let reference = dbscan_brute_force(pts, &params(eps, min, dims, BorderRule::SklearnOrder)).unwrap();
    let sk = Dbscan::new(params(eps, min, dims, BorderRule::SklearnOrder))
        .unwrap()
        .run(pts)
        .unwrap();
    assert_eq!(
        sk.core, reference.core,
        "core points (eps {eps}, min {min}, {dims:?})"
    );
    assert_eq!(
        sk.labels, reference.labels,
        "sklearn-order labels (eps {eps}, min {min}, {dims:?})"
    );
    assert_eq!(sk.n_clusters, reference.n_clusters);
    let near = Dbscan::new(params(eps, min, dims, BorderRule::NearestCore))
        .unwrap()
        .run(pts)
        .unwrap();
    assert_eq!(near.core, reference.core);
    // Core points: the same partition and ids; borders: some core neighbour's cluster; noise identical.
    let d = dims.count();
    for i in 0..pts.len() {
        if reference.core[i] || reference.labels[i] < 0 {
            assert_eq!(near.labels[i], reference.labels[i], "point {i}");
            continue;
        }
        let ok = (0..pts.len()).any(|j| {
            let d2: f64 = (0..d)
                .map(|k| (pts[i][k] as f64 - pts[j][k] as f64).powi(2))
                .sum();
            reference.core[j] && d2 <= eps * eps && reference.labels[j] == near.labels[i]
        });
        assert!(
            ok,
            "border point {i} got cluster {} with no core neighbour in it",
            near.labels[i]
        );
    }
}

#[test]
fn matches_reference_on_blobs() {
    for (seed, n) in [(0u64, 300usize), (1, 1500), (2, 3000)] {
        let pts = blobs(seed, n);
        for (eps, min) in [(0.3, 3), (0.5, 5), (1.0, 10), (0.2, 1)] {
            check_exact(&pts, eps, min, Dims::Xyz);
            check_exact(&pts, eps, min, Dims::Xy);
        }
    }
}

#[test]
fn matches_reference_on_a_lattice_at_exact_eps() {
    let pts = lattice();
    for min in [2, 3, 5, 7] {
        check_exact(&pts, 0.5, min, Dims::Xyz);
        check_exact(&pts, 0.5, min, Dims::Xy);
        check_exact(&pts, 0.5 * 2f64.sqrt(), min, Dims::Xy);
    }
}

#[test]
fn matches_reference_on_a_lidar_crop() {
    let cloud = driving_scene(&SceneConfig::sweep(3));
    let pts: Vec<[f32; 3]> = cloud
        .points
        .iter()
        .copied()
        .filter(|p| p[0].abs() < 14.0 && p[1].abs() < 14.0)
        .take(4000)
        .collect();
    check_exact(&pts, 0.5, 5, Dims::Xyz);
    check_exact(&pts, 0.75, 5, Dims::Xy);
}

#[test]
fn threads_do_not_change_the_result() {
    let cloud = driving_scene(&SceneConfig::sweep(5));
    let run = |threads: usize, dims: Dims| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            Dbscan::new(params(0.5, 5, dims, BorderRule::NearestCore))
                .unwrap()
                .run(&cloud.points)
                .unwrap()
        })
    };
    for dims in [Dims::Xy, Dims::Xyz] {
        let one = run(1, dims);
        assert_eq!(one, run(2, dims));
        assert_eq!(one, run(3, dims));
        assert!(one.n_clusters > 10);
        assert_eq!(
            canonical_labels(&one.labels),
            one.labels,
            "ids ordered by smallest index"
        );
    }
}
