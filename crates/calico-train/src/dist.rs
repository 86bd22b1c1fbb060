//! The data-parallel half of a step (calico-dist's [`Group`]): the weights of rank 0 on every rank at the
//! start of a phase, and the gradients averaged over the ranks before the optimizer step, in a fixed order
//! (variables by name, packed into buckets), so the result never depends on timing and every rank applies
//! the same AdamW update.

use candle_core::{DType, Tensor, Var, backprop::GradStore};
use candle_nn::VarMap;

use crate::error::Result;
use crate::optim::{AdamW, named_vars};
use calico_dist::Group;

/// Floats per all-reduce of gradients (16 MiB of f32).
pub const BUCKET_FLOATS: usize = 1 << 22;

/// Rank 0's value of every variable of `varmap` on every rank (name order; a no-op in a group of one).
pub fn broadcast_vars(group: &Group, varmap: &VarMap) -> Result<()> {
    if group.is_single() {
        return Ok(());
    }
    for (_, var) in named_vars(varmap) {
        let t = var.as_tensor();
        let mut buf = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        group.broadcast_f32(&mut buf, 0)?;
        let new = Tensor::from_vec(buf, t.shape(), t.device())?.to_dtype(t.dtype())?;
        var.set(&new)?;
    }
    Ok(())
}

/// Replaces every gradient of `opt`'s variables in `grads` by its mean over the ranks. A variable that has a
/// gradient on some rank only counts as zero on the others (and gets one everywhere); one that has none on
/// any rank keeps none (AdamW then leaves it alone, as in one process). Gradients are reduced in `f32`.
pub fn average_gradients(group: &Group, opt: &AdamW, grads: &mut GradStore) -> Result<()> {
    if group.is_single() {
        return Ok(());
    }
    let vars: Vec<&Var> = opt.vars().collect();
    let mut present: Vec<f32> = vars
        .iter()
        .map(|v| f32::from(u8::from(grads.get(v.as_tensor()).is_some())))
        .collect();
    group.all_reduce_sum(&mut present)?;
    let scale = 1.0 / group.world_size() as f64;
    let mut bucket: Vec<f32> = Vec::new();
    let mut members: Vec<&Var> = Vec::new();
    for (var, &p) in vars.iter().zip(&present) {
        if p == 0.0 {
            continue;
        }
        let t = var.as_tensor();
        match grads.get(t) {
            Some(g) => bucket.extend(g.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?),
            None => bucket.resize(bucket.len() + t.elem_count(), 0.0),
        }
        members.push(var);
        if bucket.len() >= BUCKET_FLOATS {
            reduce_bucket(group, &mut bucket, &mut members, grads, scale)?;
        }
    }
    reduce_bucket(group, &mut bucket, &mut members, grads, scale)
}

fn reduce_bucket(
    group: &Group,
    bucket: &mut Vec<f32>,
    members: &mut Vec<&Var>,
    grads: &mut GradStore,
    scale: f64,
) -> Result<()> {
    if members.is_empty() {
        return Ok(());
    }
    group.all_reduce_sum(bucket)?;
    let mut at = 0;
    for var in members.drain(..) {
        let t = var.as_tensor();
        let n = t.elem_count();
        let g = Tensor::from_slice(&bucket[at..at + n], t.shape(), t.device())?;
        grads.insert(t, (g * scale)?.to_dtype(t.dtype())?);
        at += n;
    }
    bucket.clear();
    Ok(())
}
