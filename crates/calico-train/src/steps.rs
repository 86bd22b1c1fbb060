//! The optimizer-step loop shared by pre-training and fine-tuning: prefetching data workers that deliver the
//! batches in step order, one `metrics.jsonl` line per step with its timing, `last` checkpoints at a fixed
//! cadence and at the stop, the NaN guard, and the loss plot and loss history read back from the log.

use std::path::Path;
use std::sync::mpsc::{Receiver, sync_channel};
use std::time::Instant;

use candle_core::{DType, Tensor};
use serde::Serialize;

use crate::error::{Error, Result};
use crate::optim::{AdamW, StepStats};
use crate::plot::{Series, plot_series};
use crate::run::{MetricsLog, RunDir};

/// The steps one invocation runs and how their batches are prefetched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepPlan {
    /// First step (0-based; > 0 after a resume).
    pub start: u64,
    /// One past the last step of this invocation.
    pub stop: u64,
    /// Steps of the whole run (drives the logged `total_steps`).
    pub total: u64,
    /// Data worker threads (at least one is used).
    pub workers: usize,
    /// Batches each worker builds ahead (at least one).
    pub prefetch_batches: usize,
    /// A `last` checkpoint after every this many completed steps (and always at `stop`).
    pub checkpoint_every_steps: u64,
    /// The device the steps run on (named in every log line).
    pub device: candle_core::DeviceLocation,
}

/// What a training step reports to the loop.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome<T> {
    /// Epoch of the step (0-based).
    pub epoch: u64,
    /// The loss.
    pub loss: f64,
    /// What the optimizer did.
    pub stats: StepStats,
    /// Keyframes in the batch.
    pub keyframes: usize,
    /// Run-specific fields of the log line (the stage, loss terms), flattened into it.
    pub extra: T,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepRecord<T> {
    /// Steps completed (this one included).
    pub step: u64,
    /// Steps of the whole run.
    pub total_steps: u64,
    /// Epoch of this step (0-based).
    pub epoch: u64,
    /// The loss.
    pub loss: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Gradient L2 norm before clipping.
    pub grad_norm: f64,
    /// Keyframes per second of this step (batch size / step wall time, data wait included).
    pub frames_per_s: f64,
    /// Seconds this step waited for its batch (0 when prefetching keeps up).
    pub data_wait_s: f64,
    /// Seconds of the step, data wait included.
    pub step_s: f64,
    /// Seconds of the step this rank spent in collectives: the gradient all-reduce, SyncBN's statistics, the
    /// loss mean, waiting for the slowest rank included (0 in one process).
    pub comm_s: f64,
    /// When the step ended, seconds since the Unix epoch (the wall time of its TensorBoard event, kept across
    /// resumes).
    pub unix_time_s: f64,
    /// The device that ran the step: `cpu`, `cuda:N` (`metal:N`).
    pub device: String,
    /// Run-specific fields.
    #[serde(flatten)]
    pub extra: T,
}

/// Runs steps `plan.start..plan.stop`: `build(step)` makes a batch (a pure function of the step, called on the
/// worker threads: worker `w` builds `start + w, start + w + W, ...` into its own bounded channel, read
/// round-robin, so batches arrive in step order), `step(state, step, batch)` trains on it, the record is
/// appended to `log` (when there is one: rank 0 of a data-parallel group) and shown to `observe`, and `checkpoint(state, done, loss)` runs after every
/// `checkpoint_every_steps` completed steps and at `stop`. `state` is what both mutate or read (the
/// optimizer). The first error (a batch, a step, a checkpoint) ends the loop.
pub fn run_steps<S, B, T, E>(
    plan: &StepPlan,
    state: &mut S,
    mut log: Option<&mut MetricsLog>,
    build: impl Fn(u64) -> std::result::Result<B, E> + Sync,
    mut step: impl FnMut(&mut S, u64, &B) -> std::result::Result<StepOutcome<T>, E>,
    mut observe: impl FnMut(&StepRecord<T>),
    mut checkpoint: impl FnMut(&mut S, u64, f64) -> std::result::Result<(), E>,
) -> std::result::Result<(), E>
where
    B: Send,
    T: Serialize,
    E: Send + From<Error>,
{
    if plan.start >= plan.stop {
        return Ok(());
    }
    std::thread::scope(|scope| {
        let receivers = spawn_workers(scope, plan, &build);
        for s in plan.start..plan.stop {
            let wait = Instant::now();
            let slot = ((s - plan.start) % receivers.len() as u64) as usize;
            let batch = receivers[slot].recv().map_err(|_| {
                E::from(Error::InvalidArgument(format!(
                    "the data worker of step {s} stopped before delivering its batch"
                )))
            })??;
            let data_wait_s = wait.elapsed().as_secs_f64();
            let out = step(state, s, &batch)?;
            let step_s = wait.elapsed().as_secs_f64();
            let rec = StepRecord {
                step: s + 1,
                total_steps: plan.total,
                epoch: out.epoch,
                loss: out.loss,
                lr: out.stats.lr,
                grad_norm: out.stats.grad_norm,
                frames_per_s: out.keyframes as f64 / step_s.max(1e-9),
                data_wait_s,
                step_s,
                comm_s: out.stats.comm_s,
                unix_time_s: calico_tensorboard::unix_time_s(),
                device: device_name(plan.device),
                extra: out.extra,
            };
            if let Some(log) = log.as_deref_mut() {
                log.append(&rec)?;
            }
            observe(&rec);
            let done = s + 1;
            if done % plan.checkpoint_every_steps.max(1) == 0 || done == plan.stop {
                checkpoint(state, done, rec.loss)?;
            }
        }
        Ok(())
    })
}

fn spawn_workers<'s, 'e: 's, B: Send + 'e, E: Send + 'e>(
    scope: &'s std::thread::Scope<'s, 'e>,
    plan: &StepPlan,
    build: &'e (impl Fn(u64) -> std::result::Result<B, E> + Sync),
) -> Vec<Receiver<std::result::Result<B, E>>> {
    let workers = plan.workers.max(1) as u64;
    let (start, stop) = (plan.start, plan.stop);
    (0..workers)
        .map(|w| {
            let (tx, rx) = sync_channel(plan.prefetch_batches.max(1));
            scope.spawn(move || {
                let mut s = start + w;
                while s < stop {
                    let batch = build(s);
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        break;
                    }
                    s += workers;
                }
            });
            rx
        })
        .collect()
}

/// The optimizer half of a step: the loss value, averaged over the ranks of `group` (an
/// [`Error::NonFiniteLoss`] at `step` on every rank when it is not finite on one, before any gradient), the
/// backward pass, the gradients averaged over the ranks ([`crate::average_gradients`]) and one AdamW step at
/// `lr`. Returns the (mean) loss and the step's stats.
pub fn backward_step(
    opt: &mut AdamW,
    loss: &Tensor,
    lr: f64,
    step: u64,
    group: &calico_dist::Group,
) -> Result<(f64, StepStats)> {
    let value = group.mean_f64(f64::from(loss.to_dtype(DType::F32)?.to_scalar::<f32>()?))?;
    let non_finite = |value| Error::NonFiniteLoss {
        phase: None,
        step,
        value,
        checkpoint: None,
    };
    if !value.is_finite() {
        return Err(non_finite(value));
    }
    let mut grads = loss.backward()?;
    crate::dist::average_gradients(group, opt, &mut grads)?;
    let stats = opt.step(&grads, lr).map_err(|e| match e {
        Error::NonFiniteLoss { value, .. } => non_finite(value),
        other => other,
    })?;
    Ok((value, stats))
}

/// `(step, loss)` of every line of a metrics log (empty when there is none).
pub fn logged_losses(path: &Path) -> Result<Vec<(f64, f64)>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    Ok(MetricsLog::read_all(path)?
        .iter()
        .filter_map(|v| Some((v.get("step")?.as_f64()?, v.get("loss")?.as_f64()?)))
        .collect())
}

/// `<run>/loss.png`: every logged step of the run (across resumes) as one series named `series_name`.
pub fn plot_logged_loss(dir: &RunDir, title: &str, series_name: &str) -> Result<()> {
    let series = [Series {
        name: series_name.to_string(),
        points: logged_losses(&dir.metrics_path())?,
    }];
    plot_series(&dir.path().join("loss.png"), title, &series, (800, 480))
}

/// `cpu`, `cuda:N` or `metal:N`, as `--device` writes them.
pub fn device_name(location: candle_core::DeviceLocation) -> String {
    match location {
        candle_core::DeviceLocation::Cpu => "cpu".to_string(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(start: u64, stop: u64, workers: usize) -> StepPlan {
        StepPlan {
            start,
            stop,
            total: 10,
            workers,
            prefetch_batches: 2,
            checkpoint_every_steps: 4,
            device: candle_core::DeviceLocation::Cpu,
        }
    }

    #[derive(Debug, PartialEq, Serialize)]
    struct Extra {
        tag: u8,
    }

    fn outcome(loss: f64) -> StepOutcome<Extra> {
        StepOutcome {
            epoch: 0,
            loss,
            stats: StepStats {
                grad_norm: 1.0,
                lr: 0.1,
                comm_s: 0.0,
            },
            keyframes: 2,
            extra: Extra { tag: 7 },
        }
    }

    struct Driven {
        result: Result<()>,
        /// `(step, batch)` as the step closure saw them.
        seen: Vec<(u64, u64)>,
        checkpoints: Vec<u64>,
        log_lines: usize,
        observed: usize,
    }

    /// Runs the loop with `build(step) = step * 10` (an error at `fail_batch_at`).
    fn drive(p: &StepPlan, fail_batch_at: Option<u64>) -> Driven {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(dir.path()).unwrap();
        let mut log = run.metrics_log(None).unwrap();
        let (mut seen, mut observed) = (Vec::new(), 0);
        let mut checkpoints = Vec::new();
        let result = run_steps(
            p,
            &mut seen,
            Some(&mut log),
            |s| match fail_batch_at {
                Some(f) if f == s => Err(Error::InvalidArgument(format!("batch {s}"))),
                _ => Ok(s * 10),
            },
            |seen, s, b| {
                seen.push((s, *b));
                Ok(outcome(s as f64))
            },
            |rec| {
                assert_eq!(rec.extra, Extra { tag: 7 });
                observed += 1;
            },
            |_, done, loss| {
                assert_eq!(loss, (done - 1) as f64);
                checkpoints.push(done);
                Ok(())
            },
        );
        let lines = MetricsLog::read_all(&run.metrics_path()).unwrap_or_default();
        assert!(
            lines
                .iter()
                .all(|v| v["tag"] == 7 && v["total_steps"] == 10 && v["device"] == "cpu")
        );
        let log_lines = logged_losses(&run.metrics_path()).unwrap().len();
        Driven {
            result,
            seen,
            checkpoints,
            log_lines,
            observed,
        }
    }

    #[test]
    fn batches_arrive_in_step_order_and_checkpoints_follow_the_cadence() {
        for workers in [1, 3] {
            let d = drive(&plan(2, 9, workers), None);
            d.result.unwrap();
            assert_eq!(d.seen, (2..9).map(|s| (s, s * 10)).collect::<Vec<_>>());
            assert_eq!(d.checkpoints, vec![4, 8, 9]);
            assert_eq!((d.log_lines, d.observed), (7, 7));
        }
    }

    #[test]
    fn a_failing_batch_stops_the_loop_after_the_steps_before_it() {
        let d = drive(&plan(0, 10, 2), Some(5));
        assert!(matches!(d.result, Err(Error::InvalidArgument(m)) if m == "batch 5"));
        assert_eq!(d.seen.len(), 5);
        assert_eq!(d.checkpoints, vec![4]);
        assert_eq!(d.log_lines, 5);
    }

    #[test]
    fn devices_are_named_as_the_device_flag_names_them() {
        use candle_core::DeviceLocation as L;
        assert_eq!(device_name(L::Cpu), "cpu");
        assert_eq!(device_name(L::Cuda { gpu_id: 3 }), "cuda:3");
        assert_eq!(device_name(L::Metal { gpu_id: 1 }), "metal:1");
    }

    #[test]
    fn an_empty_range_runs_nothing() {
        let d = drive(&plan(6, 6, 2), None);
        d.result.unwrap();
        assert!(d.seen.is_empty() && d.checkpoints.is_empty());
        assert_eq!((d.log_lines, d.observed), (0, 0));
    }

    #[test]
    fn a_non_finite_loss_is_refused_before_any_update() {
        let varmap = candle_nn::VarMap::new();
        let w = varmap
            .get(
                (1,),
                "w",
                candle_nn::Init::Const(1.0),
                DType::F32,
                &candle_core::Device::Cpu,
            )
            .unwrap();
        let mut opt = AdamW::new(&varmap, crate::AdamWConfig::calico_pretrain()).unwrap();
        let loss = (w.sum_all().unwrap() * f64::NAN).unwrap();
        let single = calico_dist::Group::single();
        let err = backward_step(&mut opt, &loss, 0.1, 3, &single).unwrap_err();
        assert!(matches!(err, Error::NonFiniteLoss { step: 3, .. }));
        assert_eq!(w.to_vec1::<f32>().unwrap(), vec![1.0]);
        let (value, stats) = backward_step(&mut opt, &w.sum_all().unwrap(), 0.1, 4, &single).unwrap();
        assert_eq!((value, stats.lr), (1.0, 0.1));
        assert!(w.to_vec1::<f32>().unwrap()[0] < 1.0);
    }
}
