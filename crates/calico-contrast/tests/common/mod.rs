//! Shared helpers of the integration tests: seeded features and gradient extraction.
#![allow(dead_code)]

use calico_contrast::{NceSpec, Result, masked_nce};
use calico_ops::{OpsMode, with_ops_mode};
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `p x d` L2-normalised Gaussian rows, f64, seeded.
pub fn features(p: usize, d: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v: Vec<f64> = (0..p * d).map(|_| rng.random::<f64>() * 2.0 - 1.0).collect();
    for row in v.chunks_mut(d) {
        let n = row.iter().map(|x| x * x).sum::<f64>().sqrt();
        row.iter_mut().for_each(|x| *x /= n);
    }
    v
}

/// [`masked_nce`] with the fused CPU op, whatever `CALICO_OPS` says.
pub fn fused_nce_only(a: &Tensor, b: &Tensor, spec: NceSpec) -> Result<Tensor> {
    with_ops_mode(OpsMode::Fused, || masked_nce(a, b, spec))
}

/// A variable from row-major data.
pub fn var(data: &[f64], p: usize, d: usize, dtype: DType) -> Var {
    let t = Tensor::from_vec(data.to_vec(), (p, d), &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
    Var::from_tensor(&t).unwrap()
}

/// The loss value and the gradients of `loss_fn(a, b)` w.r.t. `a` and `b` (zeros when absent).
pub fn value_and_grads(
    a: &[f64],
    b: &[f64],
    p: usize,
    d: usize,
    dtype: DType,
    loss_fn: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
) -> (f64, Vec<f64>, Vec<f64>) {
    let (va, vb) = (var(a, p, d, dtype), var(b, p, d, dtype));
    let loss = loss_fn(va.as_tensor(), vb.as_tensor()).unwrap();
    let grads = loss.backward().unwrap();
    let get = |v: &Var| match grads.get(v.as_tensor()) {
        Some(g) => g
            .to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap(),
        None => vec![0.0; p * d],
    };
    let value = loss.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
    (value, get(&va), get(&vb))
}

/// Largest absolute difference.
pub fn max_abs_diff(x: &[f64], y: &[f64]) -> f64 {
    assert_eq!(x.len(), y.len());
    x.iter().zip(y).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max)
}

/// Regions with big, small, singleton regions and semantic-less points.
pub fn mixed_regions(p: usize) -> Vec<i32> {
    (0..p)
        .map(|i| match i % 10 {
            0..=3 => 0,
            4 | 5 => 1 + (i % 3) as i32,
            6 => 100 + i as i32,
            _ => -1,
        })
        .collect()
}
