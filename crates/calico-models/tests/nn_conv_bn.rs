//! The fused conv + batch norm [+ ReLU] op (`Conv2d::forward_bn_t`) against the two layers run in
//! turn (`Conv2d::forward` then `BatchNorm2d::forward_t` / `forward_relu_t`: bit-identical outputs,
//! gradients and running statistics) and against candle's own composed ops (`conv2d` +
//! candle-nn's `BatchNorm`), in train and eval mode, with and without the ReLU, for 3x3 / strided /
//! 1x1 convs on short and long planes; 1 vs 2 threads bit-identical; the precise-BN momentum
//! override applies to it.

use calico_models::model::seeded_var_builder;
use calico_models::nn::{Activation, BatchNorm2d, BatchNormConfig, Conv2d, MomentumOverride};
use candle_core::{DType, Device, ModuleT, Tensor, Var};
use candle_nn::{Conv2dConfig, VarBuilder, VarMap};

mod nn_common;

/// The shared seeded input as f32.
fn seeded(shape: &[usize], seed: u64) -> Tensor {
    nn_common::seeded_as(shape, seed, DType::F32)
}

fn vals(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    vals(a)
        .iter()
        .zip(vals(b))
        .map(|(x, y)| (*x as f64 - y as f64).abs())
        .fold(0.0, f64::max)
}

fn max_abs(t: &Tensor) -> f64 {
    vals(t).iter().map(|v| v.abs() as f64).fold(0.0, f64::max)
}

#[derive(Clone, Copy, Debug)]
struct Case {
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    hw: [usize; 2],
}

/// A conv (no bias) + BN block under `conv` / `bn`, identically initialised for the same `case`,
/// with non-trivial BN parameters and running statistics.
fn block(case: Case) -> (VarMap, Conv2d, BatchNorm2d) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 3, DType::F32, &dev);
    let cfg = Conv2dConfig {
        stride: case.stride,
        padding: case.k / 2,
        ..Default::default()
    };
    let conv = Conv2d::new_no_bias(case.c_in, case.c_out, case.k, cfg, vb.pp("conv")).unwrap();
    let bn = BatchNorm2d::new(case.c_out, BatchNormConfig::bev(), vb.pp("bn")).unwrap();
    let c = case.c_out;
    let set = |name: &str, t: Tensor| vm.data().lock().unwrap()[name].set(&t).unwrap();
    set("bn.weight", seeded(&[c], 1).affine(1.0, 1.5).unwrap());
    set("bn.bias", seeded(&[c], 2));
    set("bn.running_mean", seeded(&[c], 3));
    set("bn.running_var", seeded(&[c], 4).affine(0.4, 1.0).unwrap());
    (vm, conv, bn)
}

fn var(vm: &VarMap, name: &str) -> Tensor {
    vm.data().lock().unwrap()[name].as_tensor().clone()
}

const TRAINED: [&str; 3] = ["conv.weight", "bn.weight", "bn.bias"];

fn check(case: Case, train: bool, act: Activation) {
    let label = format!("{case:?} train {train} {act:?}");
    let x = Var::from_tensor(
        &seeded(&[2, case.c_in, case.hw[0], case.hw[1]], 5)
            .affine(2.0, 0.3)
            .unwrap(),
    )
    .unwrap();
    let (vm_f, conv_f, bn_f) = block(case);
    let (vm_u, conv_u, bn_u) = block(case);
    let (vm_c, _, _) = block(case);
    let y_f = conv_f.forward_bn_t(x.as_tensor(), &bn_f, act, train).unwrap();
    let z_u = conv_u.forward(x.as_tensor()).unwrap();
    let y_u = bn_u.forward_act_t(&z_u, train, act).unwrap();
    assert_eq!(vals(&y_f), vals(&y_u), "{label}: forward vs the unfused ops");
    let r = seeded(y_f.dims(), 6);
    let g_f = (&y_f * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g_u = (&y_u * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gx_f = g_f.get(x.as_tensor()).unwrap();
    assert_eq!(vals(gx_f), vals(g_u.get(x.as_tensor()).unwrap()), "{label}: dx");
    for name in TRAINED {
        let (a, b) = (var(&vm_f, name), var(&vm_u, name));
        assert_eq!(
            vals(g_f.get(&a).unwrap()),
            vals(g_u.get(&b).unwrap()),
            "{label}: d {name}"
        );
    }
    for name in ["bn.running_mean", "bn.running_var"] {
        assert_eq!(
            vals(&var(&vm_f, name)),
            vals(&var(&vm_u, name)),
            "{label}: {name}"
        );
    }
    if train {
        assert!(max_diff(&var(&vm_f, "bn.running_mean"), &var(&vm_c, "bn.running_mean")) > 0.0);
    }

    // candle's composed ops: conv2d + candle-nn's BatchNorm on the same variables.
    let bn_ref = candle_nn::batch_norm(
        case.c_out,
        candle_nn::BatchNormConfig {
            eps: BatchNormConfig::bev().eps,
            remove_mean: true,
            affine: true,
            momentum: BatchNormConfig::bev().momentum,
        },
        VarBuilder::from_varmap(&vm_c, DType::F32, &Device::Cpu).pp("bn"),
    )
    .unwrap();
    let w_c = var(&vm_c, "conv.weight");
    let z_c = x.as_tensor().conv2d(&w_c, case.k / 2, case.stride, 1, 1).unwrap();
    let y_c = bn_ref.forward_t(&z_c, train).unwrap();
    let y_c = if act == Activation::Relu {
        y_c.relu().unwrap()
    } else {
        y_c
    };
    assert!(
        max_diff(&y_f, &y_c) < 1e-4,
        "{label}: forward vs candle {}",
        max_diff(&y_f, &y_c)
    );
    let g_c = (&y_c * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gx_c = g_c.get(x.as_tensor()).unwrap();
    assert!(
        max_diff(gx_f, gx_c) < 1e-4 * (1.0 + max_abs(gx_c)),
        "{label}: dx vs candle"
    );
    for name in TRAINED {
        let (a, c) = (
            g_f.get(&var(&vm_f, name)).unwrap().clone(),
            g_c.get(&var(&vm_c, name)).unwrap().clone(),
        );
        assert!(max_abs(&c) > 0.0, "{label}: candle's d {name} is zero");
        assert!(
            max_diff(&a, &c) < 1e-4 * (1.0 + max_abs(&c)),
            "{label}: d {name} vs candle {}",
            max_diff(&a, &c)
        );
    }
    if train {
        for name in ["bn.running_mean", "bn.running_var"] {
            let d = max_diff(&var(&vm_f, name), &var(&vm_c, name));
            assert!(d < 1e-5, "{label}: {name} vs candle {d}");
        }
    }
}

const CASES: [Case; 4] = [
    Case {
        c_in: 3,
        c_out: 8,
        k: 3,
        stride: 1,
        hw: [48, 50],
    }, // long planes
    Case {
        c_in: 4,
        c_out: 6,
        k: 3,
        stride: 2,
        hw: [9, 13],
    }, // strided, short planes
    Case {
        c_in: 5,
        c_out: 7,
        k: 1,
        stride: 1,
        hw: [6, 5],
    }, // pointwise
    Case {
        c_in: 4,
        c_out: 5,
        k: 1,
        stride: 2,
        hw: [64, 66],
    }, // strided 1x1 (ResNet downsample)
];

#[test]
fn fused_conv_bn_matches_the_unfused_ops_and_candle() {
    for case in CASES {
        for train in [true, false] {
            for act in [Activation::Relu, Activation::Identity] {
                check(case, train, act);
            }
        }
    }
}

#[test]
fn fused_conv_bn_is_the_same_for_one_and_many_threads() {
    let case = Case {
        c_in: 16,
        c_out: 32,
        k: 3,
        stride: 1,
        hw: [64, 64],
    };
    let x = Var::from_tensor(&seeded(&[1, 16, 64, 64], 7)).unwrap();
    let run = |threads: usize| {
        let (vm, conv, bn) = block(case);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let y = conv
                .forward_bn_t(x.as_tensor(), &bn, Activation::Relu, true)
                .unwrap();
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let mut out = vec![vals(&y), vals(g.get(x.as_tensor()).unwrap())];
            for name in TRAINED {
                out.push(vals(g.get(&var(&vm, name)).unwrap()));
            }
            out.push(vals(&var(&vm, "bn.running_var")));
            out
        })
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn momentum_override_applies_to_the_fused_op() {
    let case = CASES[1];
    let x = seeded(&[2, case.c_in, case.hw[0], case.hw[1]], 8);
    let (vm_f, conv_f, bn_f) = block(case);
    let (vm_u, conv_u, bn_u) = block(case);
    {
        let _guard = MomentumOverride::set(1.0).unwrap();
        conv_f.forward_bn_t(&x, &bn_f, Activation::Relu, true).unwrap();
        bn_u.forward_relu_t(&conv_u.forward(&x).unwrap(), true).unwrap();
    }
    // Momentum 1: the running mean is the batch mean of the conv output.
    let z = conv_u.forward(&x).unwrap();
    let mean = z
        .transpose(0, 1)
        .unwrap()
        .flatten_from(1)
        .unwrap()
        .mean(1)
        .unwrap();
    assert!(max_diff(&var(&vm_f, "bn.running_mean"), &mean) < 1e-5);
    for name in ["bn.running_mean", "bn.running_var"] {
        assert_eq!(vals(&var(&vm_f, name)), vals(&var(&vm_u, name)), "{name}");
    }
}

#[test]
fn f64_and_biased_convs_take_the_unfused_path() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 1, DType::F64, &dev);
    let cfg = Conv2dConfig {
        padding: 1,
        ..Default::default()
    };
    let conv = Conv2d::new(3, 4, 3, cfg, vb.pp("conv")).unwrap();
    let bn = BatchNorm2d::new(4, BatchNormConfig::default(), vb.pp("bn")).unwrap();
    let x = seeded(&[1, 3, 6, 7], 9).to_dtype(DType::F64).unwrap();
    let y = conv.forward_bn_t(&x, &bn, Activation::Identity, false).unwrap();
    let y_ref = bn.forward_t(&conv.forward(&x).unwrap(), false).unwrap();
    assert_eq!(y.dtype(), DType::F64);
    assert_eq!(
        y.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
        y_ref.flatten_all().unwrap().to_vec1::<f64>().unwrap()
    );
}
