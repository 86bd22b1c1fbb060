//! The fused CPU kernels against the device-generic path (forward and every gradient, f32), the same bits on
//! 1 and 2 threads, and the index-key rules of the rulebook cache.

mod common;

use std::sync::Arc;

use calico_ops::{OpsMode, with_ops_mode};
use calico_sparse::{
    ConvGeometry, Error, IndexKey, Rulebook, RulebookCache, Sites, SparseConv3d, SparseConvConfig,
    SparseInverseConv3d, SparseTensor, SubMConv3d,
};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use common::*;

/// A three-layer stack (submanifold, strided, inverse) and its input: a few thousand sites, so every rulebook
/// has many work pieces.
struct Stack {
    vm: VarMap,
    subm: SubMConv3d,
    down: SparseConv3d,
    up: SparseInverseConv3d,
    x: Var,
    sites: Arc<Sites>,
}

fn stack(seed: u64) -> Stack {
    let dev = Device::Cpu;
    let coords = random_sites(seed, [10, 40, 40], 2, 0.12);
    assert!(coords.len() > 3000, "{} sites", coords.len());
    let sites = Arc::new(Sites::new(coords, [10, 40, 40], 2).unwrap());
    let x = random_var(seed + 1, sites.len(), 8, DType::F32);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let key = IndexKey::from("down");
    let subm = SubMConv3d::new(
        8,
        16,
        SparseConvConfig::cube(3).with_bias(),
        Some("subm".into()),
        vb.pp("a"),
    )
    .unwrap();
    let down_cfg = SparseConvConfig::cube(3).with_stride([2; 3]).with_padding([1; 3]);
    let down = SparseConv3d::new(16, 24, down_cfg, Some(key.clone()), vb.pp("b")).unwrap();
    let up = SparseInverseConv3d::new(24, 16, down_cfg.with_bias(), key, vb.pp("c")).unwrap();
    seed_varmap(&vm, seed + 2);
    Stack {
        vm,
        subm,
        down,
        up,
        x,
        sites,
    }
}

/// The stack's output features and the gradients of `Σ out ⊙ r` for the input and every variable, in `mode`.
fn run(s: &Stack, mode: OpsMode) -> Vec<(String, Vec<f64>)> {
    with_ops_mode(mode, || {
        let mut cache = RulebookCache::new();
        let x = SparseTensor::new(s.x.as_tensor().clone(), s.sites.clone()).unwrap();
        let a = s.subm.forward(&x, &mut cache).unwrap();
        let a = a.with_features(a.features().relu().unwrap()).unwrap();
        let b = s.down.forward(&a, &mut cache).unwrap();
        let c = s.up.forward(&b, &mut cache).unwrap();
        let (n, ch) = c.features().dims2().unwrap();
        let r = Tensor::from_vec(random_vec(99, n * ch), (n, ch), &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let grads = (c.features() * r).unwrap().sum_all().unwrap().backward().unwrap();
        let mut out = vec![
            ("out".to_string(), values(c.features())),
            ("dx".to_string(), values(grads.get(s.x.as_tensor()).unwrap())),
        ];
        let data = s.vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let g = grads
                .get(data[name].as_tensor())
                .unwrap_or_else(|| panic!("{name} has no gradient"));
            out.push((name.clone(), values(g)));
        }
        out
    })
}

#[test]
fn fused_and_generic_paths_agree_on_the_forward_and_every_gradient() {
    let s = stack(1);
    let (fused, generic) = (run(&s, OpsMode::Fused), run(&s, OpsMode::Generic));
    assert_eq!(fused.len(), 2 + 5, "out, dx and five variables");
    for ((name, a), (_, b)) in fused.iter().zip(&generic) {
        let e = rel_err(a, b);
        assert!(e <= 1e-4, "{name}: rel {e}");
        assert!(b.iter().any(|v| *v != 0.0), "{name} is all zero");
    }
}

#[test]
fn the_fused_path_gives_the_same_bits_on_one_and_two_threads() {
    let s = stack(2);
    let on = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| run(&s, OpsMode::Fused))
    };
    let (one, two) = (on(1), on(2));
    for ((name, a), (_, b)) in one.iter().zip(&two) {
        assert!(
            a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} differs between 1 and 2 threads"
        );
    }
    // Rulebooks too: output sites and pairs.
    let g = ConvGeometry::strided([3; 3], [2; 3], [1; 3], [1; 3]).unwrap();
    let book = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let rb = pool.install(|| Rulebook::new(&s.sites, g)).unwrap();
        (
            rb.output().coords().to_vec(),
            (0..27).map(|k| rb.pairs(k)).collect::<Vec<_>>(),
        )
    };
    assert_eq!(book(1), book(2));
}

#[test]
fn output_sites_do_not_depend_on_the_input_order() {
    let coords = random_sites(3, [8, 12, 12], 2, 0.1);
    let mut reversed = coords.clone();
    reversed.reverse();
    let g = ConvGeometry::strided([3, 3, 2], [2, 2, 1], [1, 0, 1], [1; 3]).unwrap();
    let a = Rulebook::new(&Arc::new(Sites::new(coords, [8, 12, 12], 2).unwrap()), g).unwrap();
    let b = Rulebook::new(
        &Arc::new(Sites::new(reversed.clone(), [8, 12, 12], 2).unwrap()),
        g,
    )
    .unwrap();
    assert_eq!(a.output().coords(), b.output().coords());
    let sorted = a.output().coords().windows(2).all(|w| w[0] < w[1]);
    assert!(sorted, "sorted by (batch, d0, d1, d2)");
    // The same pairs, up to the input rows' renumbering.
    let n = reversed.len();
    for k in 0..18 {
        let pb: Vec<(usize, usize)> = b.pairs(k).into_iter().map(|(i, o)| (n - 1 - i, o)).collect();
        let mut pa = a.pairs(k);
        let mut pb = pb;
        pa.sort_unstable();
        pb.sort_unstable();
        assert_eq!(pa, pb);
    }
}

#[test]
fn index_keys_share_rulebooks_and_refuse_misuse() {
    let dev = Device::Cpu;
    let coords = random_sites(4, [6, 6, 6], 1, 0.3);
    let x = SparseTensor::from_coords(
        Tensor::ones((coords.len(), 2), DType::F32, &dev).unwrap(),
        coords,
        [6; 3],
        1,
    )
    .unwrap();
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let k = || Some(IndexKey::from("subm1"));
    let a = SubMConv3d::new(2, 2, SparseConvConfig::cube(3), k(), vb.pp("a")).unwrap();
    let b = SubMConv3d::new(2, 2, SparseConvConfig::cube(3), k(), vb.pp("b")).unwrap();
    let wide = SubMConv3d::new(2, 2, SparseConvConfig::cube(5), k(), vb.pp("c")).unwrap();
    let mut cache = RulebookCache::new();
    let y = a.forward(&x, &mut cache).unwrap();
    let first = cache.get(&IndexKey::from("subm1")).unwrap().clone();
    b.forward(&y, &mut cache).unwrap();
    assert!(
        Arc::ptr_eq(&first, cache.get(&IndexKey::from("subm1")).unwrap()),
        "reused, not rebuilt"
    );
    assert_eq!(cache.len(), 1);
    let err = wide.forward(&y, &mut cache).unwrap_err();
    assert!(matches!(err, Error::IndexKey { .. }), "{err}");
    // Other sites under the same key (a cache kept across batches) are refused.
    let other = SparseTensor::from_coords(
        Tensor::ones((1, 2), DType::F32, &dev).unwrap(),
        vec![[0, 1, 1, 1]],
        [6; 3],
        1,
    )
    .unwrap();
    let err = b.forward(&other, &mut cache).unwrap_err().to_string();
    assert!(
        err.contains("subm1") && err.contains("new RulebookCache"),
        "{err}"
    );
    // A strided layer needs a key of its own; an inverse layer needs a strided layer's key and its sites.
    let cfg = SparseConvConfig::cube(3).with_stride([2; 3]);
    let clash = SparseConv3d::new(2, 2, cfg, k(), vb.pp("d")).unwrap();
    assert!(matches!(
        clash.forward(&y, &mut cache),
        Err(Error::IndexKey { .. })
    ));
    let down = SparseConv3d::new(2, 2, cfg, Some("down".into()), vb.pp("e")).unwrap();
    let inv =
        |key: &str| SparseInverseConv3d::new(2, 2, cfg, key.into(), vb.pp(format!("inv_{key}"))).unwrap();
    assert!(
        matches!(inv("down").forward(&y, &mut cache), Err(Error::IndexKey { .. })),
        "no such key yet"
    );
    let z = down.forward(&y, &mut cache).unwrap();
    assert!(
        matches!(inv("subm1").forward(&z, &mut cache), Err(Error::IndexKey { .. })),
        "a submanifold key"
    );
    assert!(
        matches!(inv("down").forward(&y, &mut cache), Err(Error::IndexKey { .. })),
        "not the output sites"
    );
    let back = inv("down").forward(&z, &mut cache).unwrap();
    assert!(Arc::ptr_eq(back.sites(), x.sites()));
    // Channels must match the layer.
    let three = x
        .with_features(Tensor::ones((x.sites().len(), 3), DType::F32, &dev).unwrap())
        .unwrap();
    assert!(matches!(a.forward(&three, &mut cache), Err(Error::Shape(_))));
    assert!(
        SubMConv3d::new(2, 2, cfg, None, vb.pp("f")).is_err(),
        "a submanifold layer takes no stride"
    );
}

#[test]
fn dense_places_every_feature_at_its_site_and_has_a_gradient() {
    let dev = Device::Cpu;
    let coords = vec![[1, 0, 2, 1], [0, 1, 0, 0], [1, 1, 1, 2]];
    let f = Var::from_tensor(&Tensor::new(&[[1f32, 2.], [3., 4.], [5., 6.]], &dev).unwrap()).unwrap();
    let x = SparseTensor::from_coords(f.as_tensor().clone(), coords.clone(), [2, 3, 3], 2).unwrap();
    let d = x.dense().unwrap();
    assert_eq!(d.dims(), &[2, 2, 2, 3, 3]);
    let v: Vec<f32> = d.flatten_all().unwrap().to_vec1().unwrap();
    let at = |b: usize, c: usize, p: [usize; 3]| v[(((b * 2 + c) * 2 + p[0]) * 3 + p[1]) * 3 + p[2]];
    assert_eq!(at(1, 0, [0, 2, 1]), 1.0);
    assert_eq!(at(1, 1, [0, 2, 1]), 2.0);
    assert_eq!(at(0, 1, [1, 0, 0]), 4.0);
    assert_eq!(at(1, 0, [1, 1, 2]), 5.0);
    assert_eq!(v.iter().sum::<f32>(), 21.0, "zero elsewhere");
    let w = Tensor::arange(0f32, d.elem_count() as f32, &dev)
        .unwrap()
        .reshape(d.shape())
        .unwrap();
    let g = (d * &w).unwrap().sum_all().unwrap().backward().unwrap();
    let g: Vec<Vec<f32>> = g.get(f.as_tensor()).unwrap().to_vec2().unwrap();
    let wv: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
    let w_at = |b: usize, c: usize, p: [usize; 3]| wv[(((b * 2 + c) * 2 + p[0]) * 3 + p[1]) * 3 + p[2]];
    assert_eq!(g[0], vec![w_at(1, 0, [0, 2, 1]), w_at(1, 1, [0, 2, 1])]);
    assert_eq!(g[1], vec![w_at(0, 0, [1, 0, 0]), w_at(0, 1, [1, 0, 0])]);
}

mod rulebook_properties {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// Output sites and every pair of a random strided geometry equal the brute-force definition.
        #[test]
        fn pairs_equal_the_brute_force_taps(
            seed in 0u64..1000,
            kernel in proptest::array::uniform3(1usize..4),
            stride in proptest::array::uniform3(1usize..3),
            padding in proptest::array::uniform3(0usize..2),
            dilation in proptest::array::uniform3(1usize..3),
            submanifold in any::<bool>(),
        ) {
            let shape = [5, 6, 4];
            let g = if submanifold {
                ConvGeometry::submanifold(kernel.map(|k| k | 1), dilation).unwrap()
            } else {
                match ConvGeometry::strided(kernel, stride, padding, dilation) {
                    Ok(g) if g.output_shape(shape).is_ok() => g,
                    _ => return Ok(()),
                }
            };
            let coords = random_sites(seed, shape, 2, 0.2);
            let input = Dense::from_sparse(&coords, &vec![0.0; coords.len()], 1, shape, 2);
            let sites = Arc::new(Sites::new(coords.clone(), shape, 2).unwrap());
            let rb = Rulebook::new(&sites, g).unwrap();
            let outs = if submanifold { coords.clone() } else { dense_output_sites(&g, &input) };
            prop_assert_eq!(rb.output().coords(), &outs[..]);
            let mut total = 0;
            for k in 0..g.kernel_volume() {
                let want: Vec<(usize, usize)> = outs.iter().enumerate().filter_map(|(o_row, &o)| {
                    let i = tap(&g, o, g.offset(k), shape)?;
                    coords.iter().position(|&c| c == i).map(|i_row| (i_row, o_row))
                }).collect();
                total += want.len();
                prop_assert_eq!(rb.pairs(k), want);
            }
            prop_assert_eq!(rb.num_pairs(), total);
        }
    }
}
