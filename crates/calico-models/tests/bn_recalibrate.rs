//! Precise-BN recalibration: after `recalibrate_batch_norm`, the running statistics are the plain average
//! of the batch statistics, on the fused CPU path (f32) and on the tensor-op path (f64), and the override
//! does not outlive its guard.

use calico_models::nn::{BatchNorm2d, BatchNormConfig, MomentumOverride, recalibrate_batch_norm};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

fn batch(k: usize, dtype: DType) -> Tensor {
    // Per-channel offsets that differ by batch, so a wrong average is visible.
    let (b, c, h, w) = (2, 3, 4, 5);
    let v: Vec<f64> = (0..b * c * h * w)
        .map(|i| {
            let ch = (i / (h * w)) % c;
            let noise = ((i * 7919 + k * 104_729) % 1000) as f64 / 1000.0 - 0.5;
            (k as f64 + 1.0) * (ch as f64 + 1.0) + 3.0 * noise
        })
        .collect();
    Tensor::from_vec(v, (b, c, h, w), &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

fn channel_stats(x: &Tensor) -> (Vec<f64>, Vec<f64>) {
    let x = x.to_dtype(DType::F64).unwrap();
    let c = x.dim(1).unwrap();
    let per = x
        .transpose(0, 1)
        .unwrap()
        .contiguous()
        .unwrap()
        .reshape((c, ()))
        .unwrap();
    let n = per.dim(1).unwrap() as f64;
    let rows = per.to_vec2::<f64>().unwrap();
    let means: Vec<f64> = rows.iter().map(|r| r.iter().sum::<f64>() / n).collect();
    let vars = rows
        .iter()
        .zip(&means)
        .map(|(r, m)| r.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (n - 1.0))
        .collect();
    (means, vars)
}

fn check(dtype: DType, tol: f64) {
    let vm = VarMap::new();
    let bn = BatchNorm2d::new(
        3,
        BatchNormConfig::bev(),
        VarBuilder::from_varmap(&vm, dtype, &Device::Cpu),
    )
    .unwrap();
    let batches: Vec<Tensor> = (0..4).map(|k| batch(k, dtype)).collect();
    recalibrate_batch_norm(batches.len(), |k| -> calico_models::Result<()> {
        bn.forward_t(&batches[k], true)?;
        Ok(())
    })
    .unwrap();
    let (mut want_m, mut want_v) = (vec![0.0; 3], vec![0.0; 3]);
    for x in &batches {
        let (m, v) = channel_stats(x);
        for c in 0..3 {
            want_m[c] += m[c] / batches.len() as f64;
            want_v[c] += v[c] / batches.len() as f64;
        }
    }
    let got_m = bn
        .running_mean()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let got_v = bn
        .running_var()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    for c in 0..3 {
        assert!(
            (got_m[c] - want_m[c]).abs() < tol * want_m[c].abs().max(1.0),
            "{dtype:?} mean {c}: {got_m:?} vs {want_m:?}"
        );
        assert!(
            (got_v[c] - want_v[c]).abs() < tol * want_v[c].abs().max(1.0),
            "{dtype:?} var {c}: {got_v:?} vs {want_v:?}"
        );
    }
    // Without recalibration momentum 0.01 would leave the running mean near 0: the averages are far from it.
    assert!(want_m.iter().all(|m| *m > 2.0));
    // The override is gone: a further training step moves the statistics by the configured 0.01 only.
    assert_eq!(MomentumOverride::current(), None);
    let before = got_m.clone();
    bn.forward_t(&batch(9, dtype), true).unwrap();
    let after = bn
        .running_mean()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let (m9, _) = channel_stats(&batch(9, dtype));
    for c in 0..3 {
        let expect = 0.99 * before[c] + 0.01 * m9[c];
        assert!(
            (after[c] - expect).abs() < tol * expect.abs().max(1.0),
            "{dtype:?} after {c}"
        );
    }
}

#[test]
fn recalibration_averages_batch_statistics_on_the_fused_path() {
    check(DType::F32, 1e-5);
}

#[test]
fn recalibration_averages_batch_statistics_on_the_tensor_path() {
    // The batch statistics pass through f32 in `update_running`, whatever the dtype.
    check(DType::F64, 1e-6);
}

#[test]
fn overrides_nest_and_reject_bad_momenta() {
    assert!(MomentumOverride::set(0.0).is_err());
    assert!(MomentumOverride::set(1.5).is_err());
    let outer = MomentumOverride::set(0.5).unwrap();
    {
        let _inner = MomentumOverride::set(0.25).unwrap();
        assert_eq!(MomentumOverride::current(), Some(0.25));
    }
    assert_eq!(MomentumOverride::current(), Some(0.5));
    drop(outer);
    assert_eq!(MomentumOverride::current(), None);
}
