//! Tests of the differentiable building blocks in `calico_models::nn`.
//!
//! Known values were produced with PyTorch 2.15.0 in f64, in the pinned reference environment of
//! `crates/calico-models/benches/reference/requirements.txt` (`bash scripts/ref-venv.sh ref-torch <that file>`):
//! ```python
//! x = torch.arange(6.).reshape(1,1,2,3)**2
//! F.interpolate(x, size=(4,5), mode='bilinear', align_corners=False)  # UPSAMPLE_4X5
//! F.interpolate(x, size=(3,7), mode='bilinear', align_corners=False)  # UPSAMPLE_3X7
//! y = torch.tensor(POOL_INPUT).reshape(1,1,5,5); o = F.max_pool2d(y, 3, 2, 1)      # POOL_OUT
//! (o * torch.arange(1,10.).reshape(1,1,3,3)).sum().backward(); y.grad              # POOL_GRAD
//! F.layer_norm(z, (4,), w=[1,2,3,4], b=[0,.5,0,-1], eps=1e-5)                      # LN_OUT
//! ```

use calico_models::nn::{
    BatchNorm2d, BatchNormConfig, Conv2d, DropPath, LayerNorm, max_pool2d, softmax, upsample_bilinear2d,
    vars_without_gradient,
};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

mod nn_common;

const UPSAMPLE_4X5: [f64; 20] = [
    0.0, 0.4, 1.0, 2.8, 4.0, 2.25, 3.25, 4.75, 7.45, 9.25, 6.75, 8.95, 12.25, 16.75, 19.75, 9.0, 11.8, 16.0,
    21.4, 25.0,
];
const UPSAMPLE_3X7: [f64; 21] = [
    0.0,
    0.14285714285714282,
    0.5714285714285714,
    1.0,
    2.285714285714285,
    3.571428571428571,
    4.0,
    4.499999999999999,
    5.071428571428571,
    6.785714285714285,
    8.5,
    11.071428571428568,
    13.64285714285714,
    14.499999999999998,
    9.0,
    10.0,
    13.0,
    16.0,
    19.857142857142854,
    23.714285714285715,
    25.0,
];
const POOL_INPUT: [f64; 25] = [
    3., 1., 4., 1., 5., 9., 2., 6., 5., 3., 5., 8., 9., 7., 9., 3., 2., 3., 8., 4., 6., 2., 6., 4., 3.,
];
const POOL_OUT: [f64; 9] = [9.0, 6.0, 5.0, 9.0, 9.0, 9.0, 6.0, 8.0, 8.0];
const POOL_GRAD: [f64; 25] = [
    0., 0., 0., 0., 3., 5., 0., 2., 0., 0., 0., 0., 5., 0., 6., 0., 0., 0., 17., 0., 7., 0., 0., 0., 0.,
];
const LN_OUT: [f64; 8] = [
    -1.3416354199689269,
    -0.394423613312618,
    1.3416354199689269,
    4.3665416798757075,
    0.0,
    -0.797770686009077,
    -2.919984043520423,
    5.488853430045385,
];

/// A seeded f64 tensor with values spread in [-1, 1] (no ties, so max pooling is differentiable).
fn seeded(shape: &[usize], seed: u64) -> Tensor {
    nn_common::seeded_as(shape, seed, DType::F64)
}

fn assert_close(got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol, "entry {i}: got {g}, want {w}");
    }
}

fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

/// Checks d(sum(f(x) * r))/dx against central differences at every entry of `x` (f64).
fn check_grad(x0: &Tensor, f: impl Fn(&Tensor) -> Tensor, tol: f64) {
    let x = Var::from_tensor(x0).unwrap();
    let y = f(x.as_tensor());
    let r = seeded(y.dims(), 99);
    let loss = (y * &r).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let analytic = flat(grads.get(x.as_tensor()).expect("input has a gradient"));
    let base = flat(x0);
    let eps = 1e-6;
    for i in 0..base.len() {
        let eval = |delta: f64| {
            let mut v = base.clone();
            v[i] += delta;
            let xt = Tensor::from_vec(v, x0.dims(), &Device::Cpu).unwrap();
            (f(&xt) * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let numeric = (eval(eps) - eval(-eps)) / (2.0 * eps);
        assert!(
            (numeric - analytic[i]).abs() <= tol * (1.0 + numeric.abs()),
            "entry {i}: numeric {numeric}, analytic {}",
            analytic[i]
        );
    }
}

#[test]
fn upsample_matches_pytorch_values() {
    let x = Tensor::arange(0f64, 6.0, &Device::Cpu)
        .unwrap()
        .sqr()
        .unwrap()
        .reshape((1, 1, 2, 3))
        .unwrap();
    assert_close(
        &flat(&upsample_bilinear2d(&x, 4, 5).unwrap()),
        &UPSAMPLE_4X5,
        1e-9,
    );
    assert_close(
        &flat(&upsample_bilinear2d(&x, 3, 7).unwrap()),
        &UPSAMPLE_3X7,
        1e-9,
    );
}

#[test]
fn upsample_gradient_matches_finite_differences() {
    check_grad(
        &seeded(&[2, 3, 3, 4], 1),
        |x| upsample_bilinear2d(x, 6, 7).unwrap(),
        1e-6,
    );
}

#[test]
fn max_pool_matches_pytorch_values_and_gradient_routing() {
    let x = Var::from_vec(POOL_INPUT.to_vec(), (1, 1, 5, 5), &Device::Cpu).unwrap();
    let y = max_pool2d(x.as_tensor(), 3, 2, 1).unwrap();
    assert_close(&flat(&y), &POOL_OUT, 0.0);
    let w = Tensor::arange(1f64, 10.0, &Device::Cpu)
        .unwrap()
        .reshape((1, 1, 3, 3))
        .unwrap();
    let grads = (y * w).unwrap().sum_all().unwrap().backward().unwrap();
    assert_close(&flat(grads.get(x.as_tensor()).unwrap()), &POOL_GRAD, 0.0);
}

#[test]
fn max_pool_gradient_matches_finite_differences() {
    check_grad(
        &seeded(&[2, 2, 7, 6], 2),
        |x| max_pool2d(x, 3, 2, 1).unwrap(),
        1e-6,
    );
}

#[test]
fn max_pool_rejects_bad_windows() {
    let x = Tensor::zeros((1, 1, 2, 2), DType::F32, &Device::Cpu).unwrap();
    assert!(max_pool2d(&x, 5, 1, 0).is_err());
    assert!(max_pool2d(&x, 3, 0, 1).is_err());
}

#[test]
fn layer_norm_matches_pytorch_and_has_gradients() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let ln = LayerNorm::new(4, 1e-5, vb.clone()).unwrap();
    vm.data().lock().unwrap()["weight"]
        .set(&Tensor::new(&[1f64, 2., 3., 4.], &Device::Cpu).unwrap())
        .unwrap();
    vm.data().lock().unwrap()["bias"]
        .set(&Tensor::new(&[0f64, 0.5, 0., -1.], &Device::Cpu).unwrap())
        .unwrap();
    let z = Tensor::new(&[[1f64, 2., 3., 4.], [2., 0., -1., 7.]], &Device::Cpu).unwrap();
    assert_close(&flat(&ln.forward(&z).unwrap()), &LN_OUT, 1e-9);
    check_grad(&seeded(&[3, 4], 3), |x| ln.forward(x).unwrap(), 1e-5);
    let y = ln.forward(&seeded(&[3, 4], 4)).unwrap();
    let grads = (y * seeded(&[3, 4], 5))
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(vars_without_gradient(&vm, &grads).unwrap().is_empty());
}

#[test]
fn softmax_sums_to_one_and_gradient_matches_finite_differences() {
    let x = seeded(&[2, 3, 4], 6);
    let s = softmax(&x, 1).unwrap();
    let sums = flat(&s.sum(1).unwrap());
    assert_close(&sums, &[1.0; 8], 1e-12);
    check_grad(&x, |x| softmax(x, 1).unwrap(), 1e-6);
    check_grad(&x, |x| softmax(x, 2).unwrap(), 1e-6);
}

#[test]
fn batch_norm_trains_like_pytorch() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let bn = BatchNorm2d::new(
        3,
        BatchNormConfig {
            eps: 1e-5,
            momentum: 0.1,
        },
        vb,
    )
    .unwrap();
    let x = (seeded(&[4, 3, 5, 6], 7) * 3.0)
        .unwrap()
        .affine(1.0, 2.0)
        .unwrap();
    let y = bn.forward_t(&x, true).unwrap();
    // Train mode: zero mean, unit (biased) variance per channel.
    let yc = y.transpose(0, 1).unwrap().flatten_from(1).unwrap();
    assert_close(&flat(&yc.mean(1).unwrap()), &[0.0; 3], 1e-9);
    assert_close(&flat(&yc.sqr().unwrap().mean(1).unwrap()), &[1.0; 3], 1e-4);
    // Running stats: 0.9 * init + 0.1 * batch (unbiased variance), PyTorch's rule.
    let xc = x.transpose(0, 1).unwrap().flatten_from(1).unwrap();
    let n = xc.dim(1).unwrap() as f64;
    let mean = flat(&xc.mean(1).unwrap());
    let var = flat(
        &xc.broadcast_sub(&xc.mean_keepdim(1).unwrap())
            .unwrap()
            .sqr()
            .unwrap()
            .sum(1)
            .unwrap(),
    );
    let want_mean: Vec<f64> = mean.iter().map(|m| 0.1 * m).collect();
    let want_var: Vec<f64> = var.iter().map(|v| 0.9 + 0.1 * v / (n - 1.0)).collect();
    assert_close(&flat(bn.running_mean()), &want_mean, 1e-9);
    assert_close(&flat(bn.running_var()), &want_var, 1e-9);
    // Eval mode uses the running stats.
    let e = bn.forward_t(&x, false).unwrap();
    let want0 = (flat(&x)[0] - want_mean[0]) / (want_var[0] + 1e-5).sqrt();
    assert!((flat(&e)[0] - want0).abs() < 1e-9);
    check_grad(
        &seeded(&[3, 3, 2, 2], 8),
        |x| bn.forward_t(x, true).unwrap(),
        1e-5,
    );
}

#[test]
fn batch_norm_weights_get_gradients_and_running_stats_are_skipped() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let bn = BatchNorm2d::new(2, BatchNormConfig::default(), vb).unwrap();
    let x = seeded(&[2, 2, 3, 3], 9).to_dtype(DType::F32).unwrap();
    let y = bn.forward_t(&x, true).unwrap();
    let r = seeded(&[2, 2, 3, 3], 10).to_dtype(DType::F32).unwrap();
    let grads = (y * r).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(vars_without_gradient(&vm, &grads).unwrap().is_empty());
    // A module whose weight gets no gradient is reported.
    let vm2 = VarMap::new();
    let vb2 = VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu);
    let ln = candle_nn::layer_norm(3, 1e-5, vb2).unwrap();
    let x = Var::from_tensor(&seeded(&[2, 3], 11).to_dtype(DType::F32).unwrap()).unwrap();
    let y = candle_core::Module::forward(&ln, x.as_tensor()).unwrap();
    let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    assert!(
        grads.get(x.as_tensor()).is_none(),
        "candle-nn's fused layer norm gives no input gradient (if this fails, candle fixed it)"
    );
    assert_eq!(
        vars_without_gradient(&vm2, &grads).unwrap(),
        vec!["bias".to_string(), "weight".to_string()]
    );
}

#[test]
fn drop_path_is_seeded_scaled_and_identity_in_eval() {
    let x = Tensor::ones((64, 3), DType::F32, &Device::Cpu).unwrap();
    let a = DropPath::new(0.25, 5).unwrap().forward_t(&x, true).unwrap();
    let b = DropPath::new(0.25, 5).unwrap().forward_t(&x, true).unwrap();
    assert_eq!(flat(&a), flat(&b));
    let rows = flat(&a.max(1).unwrap());
    let kept = rows.iter().filter(|&&v| v > 0.0).count();
    assert!(rows.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.75).abs() < 1e-6));
    assert!((32..64).contains(&kept), "kept {kept} of 64");
    let e = DropPath::new(0.25, 5).unwrap().forward_t(&x, false).unwrap();
    assert_eq!(flat(&e), flat(&x));
    assert!(DropPath::new(1.0, 0).is_err());
}

#[test]
fn strided_conv_on_mixed_parity_input_matches_candle_forward_and_has_a_backward() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let cfg = candle_nn::Conv2dConfig {
        stride: 2,
        padding: 1,
        ..Default::default()
    };
    let conv = Conv2d::new(2, 3, 3, cfg, vb).unwrap();
    // 4x11 (height remainder 1, width remainder 0): candle's own backward fails here.
    let x = seeded(&[1, 2, 4, 11], 12);
    let ours = conv.forward(&x).unwrap();
    let theirs = candle_core::Module::forward(conv.inner(), &x).unwrap();
    assert_eq!(ours.dims(), &[1, 3, 2, 6]);
    assert_close(&flat(&ours), &flat(&theirs), 1e-12);
    let xv = Var::from_tensor(&x).unwrap();
    let raw = candle_core::Module::forward(conv.inner(), xv.as_tensor()).unwrap();
    assert!(
        raw.sum_all().unwrap().backward().is_err(),
        "candle fixed its conv2d backward; the workaround can go"
    );
    check_grad(&x, |x| conv.forward(x).unwrap(), 1e-6);
    check_grad(&seeded(&[1, 2, 5, 8], 13), |x| conv.forward(x).unwrap(), 1e-6);
}

#[test]
fn fast_conv_backward_matches_candle_and_finite_differences() {
    // (c_in, c_out, kernel, stride, padding, h, w): stems, 3x3, 1x1 downsample, odd sizes.
    let cases = [
        (3, 4, 7, 2, 3, 13, 18),
        (4, 5, 3, 1, 1, 6, 7),
        (4, 6, 3, 2, 1, 9, 12),
        (5, 3, 1, 2, 0, 7, 9),
        (2, 3, 3, 2, 0, 8, 8),
    ];
    for (i, &(ci, co, k, s, p, h, w)) in cases.iter().enumerate() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
        let cfg = candle_nn::Conv2dConfig {
            stride: s,
            padding: p,
            ..Default::default()
        };
        let conv = Conv2d::new(ci, co, k, cfg, vb).unwrap();
        let x = Var::from_tensor(&seeded(&[2, ci, h, w], 20 + i as u64)).unwrap();
        let ours = conv.forward(x.as_tensor()).unwrap();
        let theirs = conv.forward_candle(x.as_tensor()).unwrap();
        assert_close(&flat(&ours), &flat(&theirs), 1e-10);
        let r = seeded(ours.dims(), 40 + i as u64);
        let g_ours = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_theirs = (&theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for var in vm.all_vars().iter().chain(std::iter::once(&x)) {
            let a = flat(g_ours.get(var.as_tensor()).expect("gradient"));
            let b = flat(g_theirs.get(var.as_tensor()).expect("gradient"));
            assert_close(&a, &b, 1e-9);
        }
        check_grad(x.as_tensor(), |x| conv.forward(x).unwrap(), 1e-6);
    }
}

#[test]
fn fused_f32_batch_norm_matches_the_f64_reference_path() {
    for relu in [false, true] {
        let (vm32, vm64) = (VarMap::new(), VarMap::new());
        let cfg = BatchNormConfig {
            eps: 1e-5,
            momentum: 0.1,
        };
        let bn32 =
            BatchNorm2d::new(3, cfg, VarBuilder::from_varmap(&vm32, DType::F32, &Device::Cpu)).unwrap();
        let bn64 =
            BatchNorm2d::new(3, cfg, VarBuilder::from_varmap(&vm64, DType::F64, &Device::Cpu)).unwrap();
        for (name, v) in [("weight", [0.5, 1.5, -2.0]), ("bias", [0.1, -0.3, 0.7])] {
            let t = Tensor::new(&v, &Device::Cpu).unwrap();
            vm64.data().lock().unwrap()[name].set(&t).unwrap();
            vm32.data().lock().unwrap()[name]
                .set(&t.to_dtype(DType::F32).unwrap())
                .unwrap();
        }
        let x64 = (seeded(&[4, 3, 5, 7], 50) * 2.0)
            .unwrap()
            .affine(1.0, 0.5)
            .unwrap();
        let x32 = Var::from_tensor(&x64.to_dtype(DType::F32).unwrap()).unwrap();
        let x64 = Var::from_tensor(&x64).unwrap();
        let fwd = |bn: &BatchNorm2d, x: &Tensor| {
            if relu {
                bn.forward_relu_t(x, true)
            } else {
                bn.forward_t(x, true)
            }
        };
        let y32 = fwd(&bn32, x32.as_tensor()).unwrap();
        let y64 = fwd(&bn64, x64.as_tensor()).unwrap();
        assert_close(&flat(&y32), &flat(&y64), 1e-5);
        assert_close(&flat(bn32.running_mean()), &flat(bn64.running_mean()), 1e-6);
        assert_close(&flat(bn32.running_var()), &flat(bn64.running_var()), 1e-5);
        let r = seeded(y64.dims(), 51);
        let g32 = (y32 * r.to_dtype(DType::F32).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g64 = (y64 * &r).unwrap().sum_all().unwrap().backward().unwrap();
        assert_close(
            &flat(g32.get(x32.as_tensor()).unwrap()),
            &flat(g64.get(x64.as_tensor()).unwrap()),
            1e-4,
        );
        for name in ["weight", "bias"] {
            let a = flat(g32.get(vm32.data().lock().unwrap()[name].as_tensor()).unwrap());
            let b = flat(g64.get(vm64.data().lock().unwrap()[name].as_tensor()).unwrap());
            assert_close(&a, &b, 1e-4);
        }
    }
}

/// Output and gradients (input and parameters) of an f32 run against the f64 (composed) run.
fn compare_f32_with_f64(
    f32_run: impl Fn(&Tensor) -> Tensor,
    f64_run: impl Fn(&Tensor) -> Tensor,
    shape: &[usize],
) {
    let x64 = Var::from_tensor(&seeded(shape, 60)).unwrap();
    let x32 = Var::from_tensor(&x64.as_tensor().to_dtype(DType::F32).unwrap()).unwrap();
    let (y32, y64) = (f32_run(x32.as_tensor()), f64_run(x64.as_tensor()));
    assert_close(&flat(&y32), &flat(&y64), 1e-5);
    let r = seeded(y64.dims(), 61);
    let g32 = (y32 * r.to_dtype(DType::F32).unwrap())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g64 = (y64 * r).unwrap().sum_all().unwrap().backward().unwrap();
    assert_close(
        &flat(g32.get(x32.as_tensor()).unwrap()),
        &flat(g64.get(x64.as_tensor()).unwrap()),
        1e-4,
    );
}

#[test]
fn fused_f32_softmax_matches_the_f64_composed_path() {
    compare_f32_with_f64(|x| softmax(x, 2).unwrap(), |x| softmax(x, 2).unwrap(), &[3, 4, 9]);
}

#[test]
fn fused_f32_layer_norm_matches_the_f64_composed_path() {
    let (vm32, vm64) = (VarMap::new(), VarMap::new());
    let ln32 = LayerNorm::new(6, 1e-5, VarBuilder::from_varmap(&vm32, DType::F32, &Device::Cpu)).unwrap();
    let ln64 = LayerNorm::new(6, 1e-5, VarBuilder::from_varmap(&vm64, DType::F64, &Device::Cpu)).unwrap();
    let w = Tensor::new(&[0.5f64, 1.5, -2.0, 1.0, 0.3, 2.0], &Device::Cpu).unwrap();
    vm64.data().lock().unwrap()["weight"].set(&w).unwrap();
    vm32.data().lock().unwrap()["weight"]
        .set(&w.to_dtype(DType::F32).unwrap())
        .unwrap();
    compare_f32_with_f64(
        |x| ln32.forward(x).unwrap(),
        |x| ln64.forward(x).unwrap(),
        &[2, 5, 6],
    );
    // Parameter gradients.
    let x = seeded(&[2, 5, 6], 62);
    let r = seeded(&[2, 5, 6], 63);
    let g64 = (ln64.forward(&x).unwrap() * &r)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let x32 = x.to_dtype(DType::F32).unwrap();
    let g32 = (ln32.forward(&x32).unwrap() * r.to_dtype(DType::F32).unwrap())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for name in ["weight", "bias"] {
        let a = flat(g32.get(vm32.data().lock().unwrap()[name].as_tensor()).unwrap());
        let b = flat(g64.get(vm64.data().lock().unwrap()[name].as_tensor()).unwrap());
        assert_close(&a, &b, 1e-4);
    }
}
