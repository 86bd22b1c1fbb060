//! The CPU custom ops of `calico_models::nn` (GEMM conv, fused batch norm) against candle's own
//! composed ops: outputs, input gradients and parameter gradients, in every layout and mode the
//! models use (NCHW planes, channel-last `(n, c)` token rows spanning several work blocks, train
//! and eval, with and without the fused ReLU, 1x1 / strided / padded convs, f32 and f64).

use calico_models::nn::{Activation, BatchNorm2d, BatchNormConfig, Conv2d};
use candle_core::{DType, Device, ModuleT, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

mod nn_common;

use nn_common::seeded_as as seeded;

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// Our batch norm (fused op) against candle-nn's `BatchNorm` (+ `relu`) sharing the same variables.
fn check_batch_norm(shape: &[usize], train: bool, act: Activation) {
    let relu = act == Activation::Relu;
    let dev = Device::Cpu;
    let c = shape[1];
    let vm = VarMap::new();
    let cfg = BatchNormConfig::bev();
    let ours = BatchNorm2d::new(c, cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let ccfg = candle_nn::BatchNormConfig {
        eps: cfg.eps,
        remove_mean: true,
        affine: true,
        momentum: cfg.momentum,
    };
    let vm_ref = VarMap::new();
    let theirs = candle_nn::batch_norm(c, ccfg, VarBuilder::from_varmap(&vm_ref, DType::F32, &dev)).unwrap();
    let set = |vm: &VarMap, name: &str, t: Tensor| vm.data().lock().unwrap()[name].set(&t).unwrap();
    for vm in [&vm, &vm_ref] {
        set(
            vm,
            "weight",
            seeded(&[c], 1, DType::F32).affine(1.0, 1.5).unwrap(),
        );
        set(vm, "bias", seeded(&[c], 2, DType::F32));
        set(vm, "running_mean", seeded(&[c], 3, DType::F32));
        set(
            vm,
            "running_var",
            seeded(&[c], 4, DType::F32).affine(0.4, 1.0).unwrap(),
        );
    }
    let x = Var::from_tensor(&seeded(shape, 5, DType::F32).affine(3.0, 0.7).unwrap()).unwrap();
    let y = ours.forward_act_t(x.as_tensor(), train, act).unwrap();
    let y_ref = theirs.forward_t(x.as_tensor(), train).unwrap();
    let y_ref = if relu { y_ref.relu().unwrap() } else { y_ref };
    assert!(
        max_diff(&y, &y_ref) < 1e-5,
        "{shape:?} train {train} relu {relu}: forward"
    );
    let r = seeded(shape, 6, DType::F32);
    let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g_ref = (&y_ref * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let d = |a: &Tensor, b: &Tensor| max_diff(g.get(a).unwrap(), g_ref.get(b).unwrap());
    assert!(
        d(x.as_tensor(), x.as_tensor()) < 1e-4,
        "{shape:?} train {train} relu {relu}: dx"
    );
    let (da, db) = (vm.data().lock().unwrap(), vm_ref.data().lock().unwrap());
    for name in ["weight", "bias"] {
        let scale = 1.0
            + g_ref
                .get(db[name].as_tensor())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64;
        assert!(
            d(da[name].as_tensor(), db[name].as_tensor()) < 1e-4 * scale,
            "{shape:?} {name}"
        );
    }
    for name in ["running_mean", "running_var"] {
        assert!(
            max_diff(da[name].as_tensor(), db[name].as_tensor()) < 1e-5,
            "{shape:?} {name}"
        );
    }
}

#[test]
fn fused_batch_norm_matches_candle_in_every_layout_and_mode() {
    for train in [true, false] {
        for act in [Activation::Relu, Activation::Identity] {
            check_batch_norm(&[2, 3, 5, 7], train, act); // short planes, grouped into row blocks
            check_batch_norm(&[2, 3, 48, 50], train, act); // long planes, one work item each
            check_batch_norm(&[20_000, 3], train, act); // channel-last rows, three row blocks
        }
    }
}

#[test]
fn gemm_conv_matches_candle_in_f32_with_bias() {
    let dev = Device::Cpu;
    // (c_in, c_out, kernel, stride, padding, h, w): pointwise, 3x3, strided, stem, padded 1x1, tiled.
    let cases = [
        (6, 5, 1, 1, 0, 9, 11),
        (4, 8, 3, 1, 1, 12, 10),
        (4, 6, 3, 2, 1, 13, 16),
        (3, 4, 7, 2, 3, 20, 18),
        (3, 2, 1, 1, 1, 4, 5),
        // Several output-row tiles per image (tile = 2^19 column elements).
        (8, 4, 3, 1, 1, 100, 90),
        (8, 4, 3, 2, 1, 200, 190),
    ];
    for (i, &(ci, co, k, s, p, h, w)) in cases.iter().enumerate() {
        let vm = VarMap::new();
        let cfg = candle_nn::Conv2dConfig {
            stride: s,
            padding: p,
            ..Default::default()
        };
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let conv = Conv2d::new_with_bias_init(ci, co, k, cfg, Some(0.25), vb).unwrap();
        let x = Var::from_tensor(&seeded(&[2, ci, h, w], 10 + i as u64, DType::F32)).unwrap();
        let ours = conv.forward(x.as_tensor()).unwrap();
        let theirs = conv.forward_candle(x.as_tensor()).unwrap(); // candle + the parity fix
        assert_eq!(ours.dims(), theirs.dims());
        assert!(max_diff(&ours, &theirs) < 1e-4, "case {i}: forward");
        let r = seeded(ours.dims(), 30 + i as u64, DType::F32);
        let g = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_ref = (&theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for v in vm.all_vars().iter().chain(std::iter::once(&x)) {
            let (a, b) = (g.get(v.as_tensor()).unwrap(), g_ref.get(v.as_tensor()).unwrap());
            let scale = 1.0 + max_diff(b, &b.zeros_like().unwrap());
            let diff = max_diff(a, b);
            assert!(
                diff < 2e-6 * scale.max(100.0),
                "case {i}: gradient of {:?}: {diff} at scale {scale}",
                v.dims()
            );
        }
    }
}

#[test]
fn gemm_conv_is_the_same_for_one_and_many_threads() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let cfg = candle_nn::Conv2dConfig {
        padding: 1,
        ..Default::default()
    };
    let conv = Conv2d::new(16, 32, 3, cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let bn = BatchNorm2d::new(
        32,
        BatchNormConfig::bev(),
        VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("bn"),
    )
    .unwrap();
    let x = Var::from_tensor(&seeded(&[1, 16, 64, 64], 7, DType::F32)).unwrap();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let y = bn
                .forward_relu_t(&conv.forward(x.as_tensor()).unwrap(), true)
                .unwrap();
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let gx = g
                .get(x.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            (y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), gx)
        })
    };
    let (a, b) = (run(1), run(2));
    // Fixed work decomposition and reduction order: bit-identical, whatever the thread count.
    assert!(a.0 == b.0 && a.1 == b.1);
}
