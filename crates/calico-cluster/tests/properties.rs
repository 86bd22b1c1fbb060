//! Invariants: permutation invariance of the partition, degenerate inputs, input views.

use calico_cluster::reference::dbscan_brute_force;
use calico_cluster::{
    BorderRule, Dbscan, DbscanParams, Dims, Error, PoolingConfig, SemanticPooling, StridedPoints,
    canonical_labels,
};
use nalgebra::Point3;
use proptest::prelude::*;

fn params(eps_m: f64, min_samples: usize, dims: Dims) -> DbscanParams {
    DbscanParams {
        eps_m,
        min_samples,
        dims,
        border: BorderRule::NearestCore,
    }
}

/// Clouds with clumps and exact duplicates, where border points with several candidate clusters occur.
fn cloud() -> impl Strategy<Value = Vec<[f32; 3]>> {
    let pt = (-40i32..40, -40i32..40, -4i32..4)
        .prop_map(|(x, y, z)| [x as f32 * 0.1, y as f32 * 0.1, z as f32 * 0.1]);
    prop::collection::vec(pt, 0..250)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn partition_is_invariant_to_the_input_order(
        pts in cloud(),
        seed in any::<u64>(),
        eps in 0.1f64..0.6,
        min in 1usize..8,
        three in any::<bool>(),
    ) {
        let dims = if three { Dims::Xyz } else { Dims::Xy };
        let mut dbscan = Dbscan::new(params(eps, min, dims)).unwrap();
        let base = dbscan.run(&pts).unwrap();
        // A seeded permutation (Fisher-Yates with a splitmix sequence).
        let mut perm: Vec<usize> = (0..pts.len()).collect();
        let mut s = seed;
        for i in (1..perm.len()).rev() {
            s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            perm.swap(i, (z ^ (z >> 31)) as usize % (i + 1));
        }
        let shuffled: Vec<[f32; 3]> = perm.iter().map(|&i| pts[i]).collect();
        let out = dbscan.run(&shuffled).unwrap();
        let expected: Vec<i32> = perm.iter().map(|&i| base.labels[i]).collect();
        prop_assert_eq!(canonical_labels(&out.labels), canonical_labels(&expected));
        let expected_core: Vec<bool> = perm.iter().map(|&i| base.core[i]).collect();
        prop_assert_eq!(&out.core, &expected_core);
        // Ids are ordered by each cluster's smallest core-point index.
        let mut first_core = vec![usize::MAX; out.n_clusters];
        for (i, (&l, &c)) in out.labels.iter().zip(&out.core).enumerate() {
            if c && first_core[l as usize] == usize::MAX {
                first_core[l as usize] = i;
            }
        }
        prop_assert!(first_core.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn grid_matches_brute_force(pts in cloud(), eps in 0.05f64..0.7, min in 1usize..10, three in any::<bool>()) {
        let dims = if three { Dims::Xyz } else { Dims::Xy };
        let p = DbscanParams { border: BorderRule::SklearnOrder, ..params(eps, min, dims) };
        let grid = Dbscan::new(p.clone()).unwrap().run(&pts).unwrap();
        let brute = dbscan_brute_force(&pts, &p).unwrap();
        prop_assert_eq!(grid, brute);
    }
}

#[test]
fn empty_and_single_point() {
    for dims in [Dims::Xy, Dims::Xyz] {
        let mut d = Dbscan::new(params(0.5, 5, dims)).unwrap();
        let empty = d.run(&Vec::<[f32; 3]>::new()).unwrap();
        assert!(empty.labels.is_empty() && empty.n_clusters == 0);
        let one = d.run(&vec![[1.0f32, 2.0, 3.0]]).unwrap();
        assert_eq!((one.labels, one.core), (vec![-1], vec![false]));
        let mut d1 = Dbscan::new(params(0.5, 1, dims)).unwrap();
        let one = d1.run(&vec![[1.0f32, 2.0, 3.0]]).unwrap();
        assert_eq!((one.labels, one.core, one.n_clusters), (vec![0], vec![true], 1));
    }
}

#[test]
fn identical_points_are_one_cluster_or_noise() {
    let pts = vec![[3.5f32, -2.0, 1.0]; 1000];
    for dims in [Dims::Xy, Dims::Xyz] {
        let out = Dbscan::new(params(0.1, 5, dims)).unwrap().run(&pts).unwrap();
        assert!(out.labels.iter().all(|&l| l == 0) && out.core.iter().all(|&c| c) && out.n_clusters == 1);
        let out = Dbscan::new(params(0.1, 1001, dims)).unwrap().run(&pts).unwrap();
        assert!(out.labels.iter().all(|&l| l == -1) && out.n_clusters == 0);
    }
}

#[test]
fn non_finite_points_are_rejected() {
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let pts = vec![[0.0f32, 0.0, 0.0], [1.0, bad, 0.0]];
        let err = Dbscan::new(params(0.5, 2, Dims::Xyz))
            .unwrap()
            .run(&pts)
            .unwrap_err();
        assert!(matches!(err, Error::NonFinitePoint { index: 1, .. }), "{err}");
        assert!(
            SemanticPooling::new(PoolingConfig::nuscenes())
                .unwrap()
                .run(&pts)
                .is_err()
        );
    }
    // A NaN z is rejected in 2-D too, although (x, y) clustering never reads it: validity does not depend on dims.
    let pts = vec![[0.0f32, 0.0, f32::NAN]];
    assert!(Dbscan::new(params(0.5, 2, Dims::Xy)).unwrap().run(&pts).is_err());
}

#[test]
fn bad_parameters_are_rejected() {
    assert!(Dbscan::new(params(0.0, 5, Dims::Xy)).is_err());
    assert!(Dbscan::new(params(f64::NAN, 5, Dims::Xy)).is_err());
    assert!(Dbscan::new(params(0.5, 0, Dims::Xy)).is_err());
    // An extent of 1e30 m at eps 1e-6 m would need more than 2^62 cells.
    let pts = vec![[-1e30f32, 0.0, 0.0], [1e30, 1e30, 1e30]];
    let err = Dbscan::new(params(1e-6, 2, Dims::Xyz))
        .unwrap()
        .run(&pts)
        .unwrap_err();
    assert!(matches!(err, Error::ExtentTooLarge { .. }), "{err}");
}

#[test]
fn input_views_agree() {
    let xyz: Vec<[f32; 3]> = (0..300)
        .map(|i| [(i % 17) as f32 * 0.3, (i / 17) as f32 * 0.3, 0.0])
        .collect();
    let p3: Vec<Point3<f32>> = xyz.iter().map(|p| Point3::new(p[0], p[1], p[2])).collect();
    let flat: Vec<f32> = xyz.iter().flat_map(|p| [p[0], p[1], p[2], 7.0, 1.0]).collect();
    let mut d = Dbscan::new(params(0.35, 3, Dims::Xy)).unwrap();
    let a = d.run(&xyz).unwrap();
    assert_eq!(a, d.run(&p3).unwrap());
    assert_eq!(a, d.run(&StridedPoints::new(&flat, 5).unwrap()).unwrap());
    assert!(a.n_clusters >= 1);
}
