//! The fused CPU ops of the map head and the losses against candle's composed ops: the bilinear
//! grid resample (forward bit-identical, input gradient) and the sigmoid / Gaussian focal losses
//! (value and logit gradient), plus finite differences in f64 of the fused gradients and 1-thread
//! vs 2-thread bit-identity.

use calico_models::heads::{
    gaussian_focal_loss_sum, gaussian_focal_loss_sum_composed, sigmoid_focal_loss_per_class,
    sigmoid_focal_loss_sum, sigmoid_focal_loss_sum_composed,
};
use calico_models::nn::GridResample;
use candle_core::{DType, Device, Tensor, Var};

mod nn_common;

/// The shared seeded input as f32.
fn seeded(shape: &[usize], seed: u64) -> Tensor {
    nn_common::seeded_as(shape, seed, DType::F32)
}

fn vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn max_rel_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

/// An output grid of 0.8 input cells, shifted so that some corners fall outside (zero padding).
fn resample() -> GridResample {
    GridResample::from_fn(
        (13, 11),
        (17, 15),
        |ox, oy| (ox as f32 * 0.8 - 0.7, oy as f32 * 0.75 - 0.4),
        &Device::Cpu,
    )
    .unwrap()
}

#[test]
fn grid_resample_matches_composed_forward_and_gradient() {
    let r = resample();
    let x = Var::from_tensor(&seeded(&[2, 3, 13, 11], 1)).unwrap();
    let gy = seeded(&[2, 3, 17, 15], 2);
    let fused = r.forward(x.as_tensor()).unwrap();
    let composed = r.forward_composed(x.as_tensor()).unwrap();
    assert_eq!(fused.dims(), &[2, 3, 17, 15]);
    assert_eq!(vec(&fused), vec(&composed), "forward is the composed sum order");
    let g1 = (fused * &gy).unwrap().sum_all().unwrap().backward().unwrap();
    let g2 = (composed * &gy).unwrap().sum_all().unwrap().backward().unwrap();
    let (a, b) = (vec(g1.get(&x).unwrap()), vec(g2.get(&x).unwrap()));
    assert!(a.iter().any(|v| *v != 0.0));
    assert!(max_rel_diff(&a, &b) < 1e-6, "{}", max_rel_diff(&a, &b));
    // Cells far outside the sampled area get no gradient; the sampled area does.
    assert!(a.iter().filter(|v| **v == 0.0).count() < a.len() / 2);
}

#[test]
fn grid_resample_gradient_is_the_adjoint() {
    // <R x, y> = <x, Rᵀ y> for the fused forward and backward, in f64 sums.
    let r = resample();
    let x = Var::from_tensor(&seeded(&[1, 2, 13, 11], 3)).unwrap();
    let y = seeded(&[1, 2, 17, 15], 4);
    let rx = r.forward(x.as_tensor()).unwrap();
    let lhs: f64 = vec(&rx)
        .iter()
        .zip(vec(&y))
        .map(|(a, b)| *a as f64 * b as f64)
        .sum();
    let g = (rx * &y).unwrap().sum_all().unwrap().backward().unwrap();
    let rty = vec(g.get(&x).unwrap());
    let rhs: f64 = vec(x.as_tensor())
        .iter()
        .zip(rty)
        .map(|(a, b)| *a as f64 * b as f64)
        .sum();
    assert!((lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0), "{lhs} vs {rhs}");
}

/// Logits over `[-4, 4]` and targets: exact 0/1 for the sigmoid focal loss, Gaussian values in
/// `[0, 1)` with some exact peaks for the Gaussian focal loss.
fn focal_inputs(shape: &[usize], gaussian: bool) -> (Tensor, Tensor) {
    let x = (seeded(shape, 5) * 4.0).unwrap();
    let u = vec(&seeded(shape, 6));
    let t: Vec<f32> = u
        .iter()
        .map(|&u| match (gaussian, u > 0.8) {
            (false, hit) => f32::from(u8::from(hit)),
            (true, true) => 1.0,
            (true, false) => ((u + 1.0) / 2.0).powi(3),
        })
        .collect();
    (x, Tensor::from_vec(t, shape, &Device::Cpu).unwrap())
}

fn loss_and_grad(x: &Tensor, f: impl Fn(&Tensor) -> Tensor) -> (f32, Vec<f32>) {
    let v = Var::from_tensor(x).unwrap();
    let l = f(v.as_tensor());
    let g = l.backward().unwrap();
    (l.to_scalar::<f32>().unwrap(), vec(g.get(&v).unwrap()))
}

#[test]
fn sigmoid_focal_matches_composed() {
    let (x, t) = focal_inputs(&[2, 3, 20, 30], false);
    for alpha in [None, Some(0.25)] {
        let (l1, g1) = loss_and_grad(&x, |x| sigmoid_focal_loss_sum(x, &t, 2.0, alpha).unwrap());
        let (l2, g2) = loss_and_grad(&x, |x| {
            sigmoid_focal_loss_sum_composed(x, &t, 2.0, alpha).unwrap()
        });
        assert!((l1 - l2).abs() < 1e-5 * l2.abs(), "{l1} vs {l2}");
        assert!(
            max_rel_diff(&g1, &g2) < 1e-5,
            "{alpha:?}: {}",
            max_rel_diff(&g1, &g2)
        );
    }
    // Per class (the map head): k sums, each the composed loss of one channel.
    let per = sigmoid_focal_loss_per_class(&x, &t, 2.0, None).unwrap();
    assert_eq!(per.dims(), &[3]);
    for (c, v) in vec(&per).into_iter().enumerate() {
        let r = sigmoid_focal_loss_sum_composed(
            &x.narrow(1, c, 1).unwrap(),
            &t.narrow(1, c, 1).unwrap(),
            2.0,
            None,
        )
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
        assert!((v - r).abs() < 1e-5 * r.abs(), "class {c}: {v} vs {r}");
    }
    // Gradient of a weighted sum of the per-class losses vs the composed per-class losses.
    let w = Tensor::new(&[0.5f32, -1.0, 2.0], &Device::Cpu).unwrap();
    let (_, g1) = loss_and_grad(&x, |x| {
        (sigmoid_focal_loss_per_class(x, &t, 2.0, None).unwrap() * &w)
            .unwrap()
            .sum_all()
            .unwrap()
    });
    let (_, g2) = loss_and_grad(&x, |x| {
        let per: Vec<Tensor> = (0..3)
            .map(|c| {
                sigmoid_focal_loss_sum_composed(
                    &x.narrow(1, c, 1).unwrap(),
                    &t.narrow(1, c, 1).unwrap(),
                    2.0,
                    None,
                )
                .unwrap()
            })
            .collect();
        (Tensor::stack(&per, 0).unwrap() * &w).unwrap().sum_all().unwrap()
    });
    assert!(max_rel_diff(&g1, &g2) < 1e-5, "{}", max_rel_diff(&g1, &g2));
}

#[test]
fn gaussian_focal_matches_composed() {
    let (x, t) = focal_inputs(&[1, 4, 33, 17], true);
    // Push a few logits beyond the clamp (|x| > 9.2): zero gradient on both sides.
    let x = (x.clone() + (x.ge(3.9).unwrap().to_dtype(DType::F32).unwrap() * 10.0).unwrap()).unwrap();
    let (l1, g1) = loss_and_grad(&x, |x| gaussian_focal_loss_sum(x, &t).unwrap());
    let (l2, g2) = loss_and_grad(&x, |x| gaussian_focal_loss_sum_composed(x, &t).unwrap());
    assert!((l1 - l2).abs() < 1e-5 * l2.abs(), "{l1} vs {l2}");
    assert!(max_rel_diff(&g1, &g2) < 1e-5, "{}", max_rel_diff(&g1, &g2));
    let clamped = vec(&x)
        .iter()
        .zip(&g1)
        .filter(|(x, g)| **x > 9.5 && **g == 0.0)
        .count();
    assert!(clamped > 0, "some logits beyond the clamp, with zero gradient");
}

#[test]
fn fused_focal_gradients_match_finite_differences() {
    // Central differences of the fused forward (f64 partial sums) at a few logits.
    let (x, t) = focal_inputs(&[1, 1, 8, 8], true);
    let (xs, ts) = (vec(&x), vec(&t));
    let ts01: Vec<f32> = ts.iter().map(|&v| f32::from(u8::from(v > 0.5))).collect();
    let t01 = Tensor::from_vec(ts01, (1, 1, 8, 8), &Device::Cpu).unwrap();
    type LossFn = Box<dyn Fn(&Tensor) -> Tensor>;
    let cases: Vec<(&str, LossFn)> = vec![
        (
            "gaussian",
            Box::new(move |x| gaussian_focal_loss_sum(x, &t).unwrap()),
        ),
        (
            "sigmoid",
            Box::new(move |x| sigmoid_focal_loss_sum(x, &t01, 2.0, Some(0.25)).unwrap()),
        ),
    ];
    for (name, f) in cases {
        let (_, g) = loss_and_grad(&x, &f);
        for i in [0usize, 7, 20, 41, 63] {
            let h = 1e-2f32;
            let at = |d: f32| {
                let mut v = xs.clone();
                v[i] += d;
                f(&Tensor::from_vec(v, (1, 1, 8, 8), &Device::Cpu).unwrap())
                    .to_scalar::<f32>()
                    .unwrap() as f64
            };
            let fd = (at(h) - at(-h)) / (2.0 * h as f64);
            assert!(
                (fd - g[i] as f64).abs() < 2e-3 * (1.0 + fd.abs()),
                "{name} [{i}]: fd {fd} vs {}",
                g[i]
            );
        }
    }
}

#[test]
fn fused_ops_are_the_same_for_one_and_two_threads() {
    let r = resample();
    let x = seeded(&[1, 8, 13, 11], 9);
    let (lx, lt) = focal_inputs(&[1, 6, 100, 100], true);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let v = Var::from_tensor(&x).unwrap();
            let y = r.forward(v.as_tensor()).unwrap();
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let (l, gl) = loss_and_grad(&lx, |x| {
                (gaussian_focal_loss_sum(x, &lt).unwrap()
                    + sigmoid_focal_loss_per_class(
                        x,
                        &lt.ge(1.0).unwrap().to_dtype(DType::F32).unwrap(),
                        2.0,
                        None,
                    )
                    .unwrap()
                    .sum_all()
                    .unwrap())
                .unwrap()
            });
            (vec(&y), vec(g.get(&v).unwrap()), l, gl)
        })
    };
    let (a, b) = (run(1), run(2));
    assert_eq!(a.0, b.0);
    assert_eq!(a.1, b.1);
    assert_eq!(a.2.to_bits(), b.2.to_bits());
    assert_eq!(a.3, b.3);
}
