//! SyncBN: a conv + batch norm + ReLU block on two ranks of an in-process group (one sample each) computes
//! what one process computes on both samples: the outputs, the running statistics and, averaged over the
//! ranks, the gradient of every weight and of the input. Without the group installed the ranks' statistics
//! are their own and the outputs differ, so the test can fail.

use calico_dist::testing::ThreadGroup;
use calico_dist::{Group, sync};
use calico_models::model::seeded_var_builder;
use calico_models::nn::{BatchNormConfig, ConvModule};
use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{Conv2dConfig, VarMap};

struct Step {
    out: Vec<f32>,
    running: Vec<f32>,
    grads: Vec<Vec<f32>>,
}

fn input(samples: std::ops::Range<usize>) -> Tensor {
    let v: Vec<f32> = samples
        .flat_map(|s| (0..3 * 6 * 6).map(move |i| ((s * 131 + i * 37) % 97) as f32 / 48.0 - 1.0))
        .collect();
    let n = v.len() / (3 * 6 * 6);
    Tensor::from_vec(v, (n, 3, 6, 6), &Device::Cpu).unwrap()
}

/// One training forward and backward of the block on `samples` of a two-sample batch, under `group`.
fn step(samples: std::ops::Range<usize>, group: Option<&Group>) -> calico_models::Result<Step> {
    let _guard = group.map(sync::install);
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 5, DType::F32, &Device::Cpu);
    let conv = Conv2dConfig {
        padding: 1,
        ..Default::default()
    };
    let block = ConvModule::new(3, 4, 3, conv, BatchNormConfig::bev(), vb.pp("block"))?;
    let x = Var::from_tensor(&input(samples))?;
    let y = block.forward_t(x.as_tensor(), true)?;
    // A per-sample loss averaged over the samples: the ranks' mean equals the mean over the whole batch.
    let weights = Tensor::arange(0f32, 4.0, &Device::Cpu)?.reshape((1, 4, 1, 1))?;
    let per_sample = y
        .sqr()?
        .broadcast_mul(&weights)?
        .flatten_from(1)?
        .mean(D::Minus1)?;
    let loss = per_sample.mean_all()?;
    let grads = loss.backward()?;
    let mut named: Vec<(String, Var)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let mut out_grads = vec![
        grads
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()?
            .to_vec1::<f32>()?,
    ];
    let mut running = Vec::new();
    for (name, var) in &named {
        match grads.get(var.as_tensor()) {
            Some(g) => out_grads.push(g.flatten_all()?.to_vec1::<f32>()?),
            None if name.contains("running") => {
                running.extend(var.as_tensor().flatten_all()?.to_vec1::<f32>()?)
            }
            None => panic!("no gradient for {name}"),
        }
    }
    Ok(Step {
        out: y.flatten_all()?.to_vec1::<f32>()?,
        running,
        grads: out_grads,
    })
}

fn assert_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= 1e-5 * scale,
            "{what}[{i}]: {x} vs {y} (scale {scale})"
        );
    }
}

#[test]
fn two_ranks_of_one_sample_equal_one_process_of_two() {
    let whole = step(0..2, None).unwrap();
    let ranks = ThreadGroup::run(2, |g| step(g.rank()..g.rank() + 1, Some(&g))).unwrap();
    let out: Vec<f32> = ranks.iter().flat_map(|r| r.out.clone()).collect();
    assert_close(&out, &whole.out, "output");
    for r in &ranks {
        assert_close(&r.running, &whole.running, "running statistics");
    }
    // Rank r's loss is its sample's term; the whole loss is the mean of the two terms, so the whole gradient of
    // sample r is half of rank r's (which, through the SyncBN backward, includes the other rank's term).
    let input: Vec<f32> = ranks
        .iter()
        .flat_map(|r| r.grads[0].iter().map(|g| g / 2.0))
        .collect();
    assert_close(&input, &whole.grads[0], "input gradient");
    for k in 1..whole.grads.len() {
        let mean: Vec<f32> = (0..whole.grads[k].len())
            .map(|i| (ranks[0].grads[k][i] + ranks[1].grads[k][i]) / 2.0)
            .collect();
        assert_close(&mean, &whole.grads[k], &format!("weight gradient {k}"));
    }
}

#[test]
fn without_the_group_the_ranks_normalise_on_their_own() {
    let whole = step(0..2, None).unwrap();
    let ranks = ThreadGroup::run(2, |g| {
        step(g.rank()..g.rank() + 1, None::<&Group>).map(|s| (g.rank(), s))
    })
    .unwrap();
    let out: Vec<f32> = ranks.iter().flat_map(|r| r.1.out.clone()).collect();
    let differ = out.iter().zip(&whole.out).any(|(a, b)| (a - b).abs() > 1e-3);
    assert!(differ, "local statistics should change the outputs");
}
