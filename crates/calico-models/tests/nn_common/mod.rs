//! Seeded inputs shared by the `nn` op tests.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;

/// A deterministic tensor of `shape` with values in [-1, 1) (an LCG hash of the index and `seed`, computed in
/// f64), converted to `dtype`.
pub fn seeded_as(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|i| {
            let h = (i as u64 + 1)
                .wrapping_mul(6364136223846793005)
                .wrapping_add(seed.wrapping_mul(1442695040888963407));
            2.0 * ((h >> 11) as f64 / (1u64 << 53) as f64) - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// The trainable variables of `vm` (not the batch-norm running statistics), sorted by name.
#[allow(dead_code)]
pub fn trainable(vm: &VarMap) -> Vec<(String, Var)> {
    let data = vm.data().lock().unwrap();
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(n, _)| !calico_models::nn::is_running_stat(n))
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}
