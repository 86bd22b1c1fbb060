//! The group that batch normalisation synchronises over, and the differentiable all-reduce it is built on.
//!
//! A data-parallel trainer installs its group on the thread that runs the forward and backward passes
//! ([`install`]); while the guard lives and the group has more than one rank, [`current`] returns it and
//! calico-models' `BatchNorm2d` takes the batch statistics of the whole global batch (SyncBN), through
//! [`all_reduce`]: the sum over the ranks of a tensor, whose backward is the sum over the ranks of the
//! gradient, so the gradient of every rank's input includes what its values did to the other ranks' losses
//! through the shared statistics, exactly as one process on the global batch computes it.
//!
//! The group is per thread (like the ops mode of calico-ops), so tests may run several ranks as threads of
//! one process, each with its own group.

use std::cell::RefCell;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, Device, Layout, Shape, Tensor};

use crate::{Error, Group};

thread_local! {
    static CURRENT: RefCell<Option<Group>> = const { RefCell::new(None) };
}

/// Restores the previous group of the thread when dropped.
#[derive(Debug)]
#[must_use = "the group is synchronised over only while the guard lives"]
pub struct SyncGuard {
    previous: Option<Group>,
}

impl Drop for SyncGuard {
    fn drop(&mut self) {
        let previous = self.previous.take();
        CURRENT.with(|c| *c.borrow_mut() = previous);
    }
}

/// Makes `group` the one that batch statistics are synchronised over on this thread, until the guard drops.
pub fn install(group: &Group) -> SyncGuard {
    let previous = CURRENT.with(|c| c.borrow_mut().replace(group.clone()));
    SyncGuard { previous }
}

/// The group installed on this thread, when it has more than one rank.
pub fn current() -> Option<Group> {
    CURRENT.with(|c| c.borrow().as_ref().filter(|g| !g.is_single()).cloned())
}

/// Counts that normalise a loss (mmdet3d's `avg_factor`: the positives, the heatmap peaks), summed over the
/// ranks of the group installed on this thread, and the number of ranks: `(local, 1.0)` with no group.
///
/// Losses normalised by a count of the batch they see are not data-parallel as they stand: each rank would
/// divide by its own share's count. A rank that divides its share's loss sum by `f(total) / ranks` instead
/// (`f` the count's floor, e.g. `max(·, 1)`) has a loss whose gradient, averaged over the ranks as the
/// trainer does, is that of one process dividing the global batch's sum by `f(total)`. Every rank must call
/// this the same number of times in the same order (it is a collective).
pub fn global_counts<const K: usize>(local: [f64; K]) -> crate::Result<([f64; K], f64)> {
    match current() {
        None => Ok((local, 1.0)),
        Some(group) => {
            let mut total = local;
            group.all_reduce_f64(&mut total)?;
            Ok((total, group.world_size() as f64))
        }
    }
}

/// The element-wise sum of `x` over the ranks of `group` (f32 or f64, any shape, any device: other devices
/// go through the host), differentiable: the backward is the sum over the ranks of the gradient.
pub fn all_reduce(x: &Tensor, group: &Group) -> candle_core::Result<Tensor> {
    if group.is_single() {
        return Ok(x.clone());
    }
    let op = AllReduce { group: group.clone() };
    match x.device() {
        Device::Cpu => x.contiguous()?.apply_op1(op),
        device => x
            .to_device(&Device::Cpu)?
            .contiguous()?
            .apply_op1(op)?
            .to_device(device),
    }
}

#[derive(Debug, Clone)]
struct AllReduce {
    group: Group,
}

fn collective_err(e: Error) -> candle_core::Error {
    candle_core::Error::Msg(format!("all-reduce: {e}"))
}

impl CustomOp1 for AllReduce {
    fn name(&self) -> &'static str {
        "calico-all-reduce"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("all-reduce: input must be contiguous".into()))?;
        let out = match storage {
            CpuStorage::F32(v) => {
                let mut buf = v[start..end].to_vec();
                self.group.all_reduce_sum(&mut buf).map_err(collective_err)?;
                CpuStorage::F32(buf)
            }
            CpuStorage::F64(v) => {
                let mut buf = v[start..end].to_vec();
                self.group.all_reduce_f64(&mut buf).map_err(collective_err)?;
                CpuStorage::F64(buf)
            }
            other => {
                return Err(candle_core::Error::Msg(format!(
                    "all-reduce: only f32 and f64, not {:?}",
                    other.dtype()
                )));
            }
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        all_reduce(grad_res, &self.group).map(Some)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::ThreadGroup;
    use candle_core::Var;

    #[test]
    fn the_gradient_of_a_reduced_sum_is_the_reduced_gradient() {
        // Rank r holds x_r = [r+1, 2(r+1)] and has loss_r = (r+1) * sum(all_reduce(x)^2) / 2. The gradient of
        // the total loss sum_r loss_r with respect to x_r is sum_r'(r'+1) * all_reduce(x).
        let grads = ThreadGroup::run(3, |g| -> crate::Result<Vec<f32>> {
            let _guard = install(&g);
            assert!(current().is_some());
            let r = g.rank() as f32 + 1.0;
            let x = Var::from_vec(vec![r, 2.0 * r], 2, &Device::Cpu)?;
            let y = all_reduce(x.as_tensor(), &g)?;
            assert_eq!(y.to_vec1::<f32>()?, vec![6.0, 12.0]);
            let loss = (y.sqr()?.sum_all()? * (f64::from(r) / 2.0))?;
            let grads = loss.backward()?;
            Ok(grads
                .get(x.as_tensor())
                .ok_or_else(|| candle_core::Error::Msg("no gradient".into()))?
                .to_vec1::<f32>()?)
        })
        .unwrap_or_else(|e| panic!("{e}"));
        for g in grads {
            assert_eq!(g, vec![36.0, 72.0]);
        }
        assert!(current().is_none(), "no group outside the guard");
    }

    #[test]
    fn counts_are_summed_over_the_installed_group_only() {
        let counts = ThreadGroup::run(2, |g| -> crate::Result<([f64; 2], f64, [f64; 2], f64)> {
            let r = g.rank() as f64;
            let (alone, one) = global_counts([r, 1.0])?;
            let _guard = install(&g);
            let (total, ranks) = global_counts([r + 1.0, 10.0 * r])?;
            Ok((alone, one, total, ranks))
        })
        .unwrap_or_else(|e| panic!("{e}"));
        for (rank, (alone, one, total, ranks)) in counts.into_iter().enumerate() {
            assert_eq!((alone, one), ([rank as f64, 1.0], 1.0));
            assert_eq!((total, ranks), ([3.0, 10.0], 2.0));
        }
    }

    #[test]
    fn a_group_of_one_is_never_synchronised_over() {
        let _guard = install(&Group::single());
        assert!(current().is_none());
        let x = Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap();
        assert_eq!(
            all_reduce(&x, &Group::single())
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            vec![1.0, 2.0]
        );
    }
}
