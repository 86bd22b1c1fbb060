//! Guards against candle's silent no-gradient ops: which trainable variables got no gradient.

use candle_core::backprop::GradStore;
use candle_nn::VarMap;

use crate::Result;

/// Whether a `VarMap` entry is a batch-norm running statistic (never trained by gradient).
pub fn is_running_stat(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var") || name.ends_with("num_batches_tracked")
}

/// The sorted names of the trainable variables of `varmap` whose gradient in `grads` is missing or
/// identically zero (batch-norm running statistics are skipped).
pub fn vars_without_gradient(varmap: &VarMap, grads: &GradStore) -> Result<Vec<String>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| crate::Error::Poisoned { what: "var map" })?;
    let mut missing = Vec::new();
    for (name, var) in data.iter() {
        if is_running_stat(name) {
            continue;
        }
        let nonzero = match grads.get(var.as_tensor()) {
            None => false,
            Some(g) => {
                g.abs()?
                    .sum_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_scalar::<f64>()?
                    > 0.0
            }
        };
        if !nonzero {
            missing.push(name.clone());
        }
    }
    missing.sort();
    Ok(missing)
}
