//! Resuming from a checkpoint gives exactly the weights of an uninterrupted run.

use calico_train::{
    AdamW, AdamWConfig, CheckpointMeta, CosineSchedule, LoadedCheckpoint, RngState, RunDir, save_checkpoint,
};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Module, VarBuilder, VarMap};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;

struct Setup {
    varmap: VarMap,
    model: candle_nn::Sequential,
}

fn setup() -> Setup {
    let device = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let model = candle_nn::seq()
        .add(candle_nn::linear(4, 8, vb.pp("fc1")).unwrap())
        .add(candle_nn::Activation::Relu)
        .add(candle_nn::linear(8, 1, vb.pp("fc2")).unwrap());
    // VarMap initialisation draws from candle's global RNG: overwrite with seeded values.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for (_, var) in calico_train::named_vars(&varmap) {
        let n = var.as_tensor().elem_count();
        let values: Vec<f32> = (0..n).map(|_| rng.random_range(-0.5..0.5)).collect();
        var.set(&Tensor::from_vec(values, var.as_tensor().shape(), &device).unwrap())
            .unwrap();
    }
    Setup { varmap, model }
}

/// One step on a batch drawn from `rng` (so the RNG position matters).
fn train_step(s: &Setup, opt: &mut AdamW, rng: &mut ChaCha8Rng, total: u64) {
    let device = Device::Cpu;
    let xs: Vec<f32> = (0..16 * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
    let x = Tensor::from_vec(xs, (16, 4), &device).unwrap();
    let y = x.sum_keepdim(1).unwrap();
    let loss = (s.model.forward(&x).unwrap() - y)
        .unwrap()
        .sqr()
        .unwrap()
        .mean_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    let schedule = CosineSchedule {
        warmup_steps: 3,
        warmup_ratio: 1.0 / 3.0,
        min_ratio: 1e-3,
    };
    let lr = opt.config().lr * schedule.factor(opt.step_count(), total);
    opt.step(&grads, lr).unwrap();
}

fn weights(varmap: &VarMap) -> Vec<f32> {
    calico_train::named_vars(varmap)
        .into_iter()
        .flat_map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())
        .collect()
}

#[test]
fn k_steps_stop_resume_k_steps_equals_2k_steps() {
    let cfg = AdamWConfig {
        lr: 1e-2,
        ..AdamWConfig::calico_pretrain()
    };
    let k = 6;
    // Uninterrupted.
    let s = setup();
    let mut opt = AdamW::new(&s.varmap, cfg.clone()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..2 * k {
        train_step(&s, &mut opt, &mut rng, 2 * k);
    }
    let straight = weights(&s.varmap);

    // k steps, checkpoint, fresh process state, resume.
    let dir = tempfile::tempdir().unwrap();
    let run = RunDir::create(dir.path()).unwrap();
    let s1 = setup();
    let mut opt1 = AdamW::new(&s1.varmap, cfg.clone()).unwrap();
    let mut rng1 = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..k {
        train_step(&s1, &mut opt1, &mut rng1, 2 * k);
    }
    let meta = CheckpointMeta {
        step: k,
        epoch: 0,
        rng: RngState::of(&rng1),
        extra: serde_json::json!({}),
    };
    save_checkpoint(&run.checkpoint_path("last"), &s1.varmap, Some(&opt1), &meta).unwrap();
    drop((s1, opt1, rng1));

    let s2 = setup();
    let mut opt2 = AdamW::new(&s2.varmap, cfg).unwrap();
    let ckpt = LoadedCheckpoint::read(&run.checkpoint_path("last"), &Device::Cpu).unwrap();
    ckpt.restore_model(&s2.varmap).unwrap();
    ckpt.restore_optimizer(&mut opt2).unwrap();
    let mut rng2 = ckpt.meta.rng.restore();
    assert_eq!(opt2.step_count(), k);
    for _ in 0..k {
        train_step(&s2, &mut opt2, &mut rng2, 2 * k);
    }
    let resumed = weights(&s2.varmap);
    assert_eq!(
        straight, resumed,
        "resumed weights differ from the uninterrupted run"
    );
    assert_ne!(straight, weights(&setup().varmap), "training changed nothing");
}

#[test]
fn a_checkpoint_for_another_model_is_refused_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.safetensors");
    let device = Device::Cpu;
    let other = VarMap::new();
    let _ = candle_nn::linear(
        3,
        3,
        VarBuilder::from_varmap(&other, DType::F32, &device).pp("fc1"),
    )
    .unwrap();
    let meta = CheckpointMeta {
        step: 1,
        epoch: 0,
        rng: RngState::of(&ChaCha8Rng::seed_from_u64(0)),
        extra: serde_json::json!(null),
    };
    save_checkpoint(&path, &other, None, &meta).unwrap();
    let ckpt = LoadedCheckpoint::read(&path, &device).unwrap();
    let err = ckpt.restore_model(&setup().varmap).unwrap_err().to_string();
    assert!(
        err.contains("other.safetensors") && err.contains("shape"),
        "{err}"
    );
    std::fs::write(&path, b"not a safetensors file").unwrap();
    let err = LoadedCheckpoint::read(&path, &device).unwrap_err().to_string();
    assert!(err.contains("other.safetensors"), "{err}");
}

#[test]
fn metrics_log_drops_lines_past_the_checkpoint_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let run = RunDir::create(dir.path()).unwrap();
    let mut log = run.metrics_log(None).unwrap();
    for step in 1..=5u64 {
        log.append(&serde_json::json!({"step": step, "loss": 1.0 / step as f64}))
            .unwrap();
    }
    drop(log);
    let mut log = run.metrics_log(Some(3)).unwrap();
    log.append(&serde_json::json!({"step": 4, "loss": 0.3})).unwrap();
    let steps: Vec<u64> = calico_train::MetricsLog::read_all(&run.metrics_path())
        .unwrap()
        .iter()
        .map(|v| v["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, vec![1, 2, 3, 4]);
}

#[test]
fn step_events_equal_the_metrics_log_after_a_resume() {
    let dir = tempfile::tempdir().unwrap();
    let run = RunDir::create(dir.path()).unwrap();
    let line = |step: u64, loss: f64| {
        serde_json::json!({"step": step, "total_steps": 6, "loss": loss, "lr": 0.1 / step as f64,
            "grad_norm": 2.0, "frames_per_s": 4.0, "unix_time_s": 1.7e9 + step as f64, "stage": "prc", "plrc": loss / 2.0})
    };
    let mut log = run.metrics_log(None).unwrap();
    for step in 1..=5 {
        log.append(&line(step, 1.0 / step as f64)).unwrap();
    }
    drop(log);
    // A kill after step 5 with the checkpoint at step 3, and a torn last event.
    let events = run.step_events_path();
    let bytes = std::fs::read(&events).unwrap();
    std::fs::write(&events, &bytes[..bytes.len() - 3]).unwrap();
    let mut log = run.metrics_log(Some(3)).unwrap();
    log.append(&line(4, 0.3)).unwrap();
    drop(log);
    let lines = calico_train::MetricsLog::read_all(&run.metrics_path()).unwrap();
    let scalars = calico_tensorboard::scalars_of(&events).unwrap();
    let mut want = Vec::new();
    for l in &lines {
        for (field, tag) in [("loss", "loss/total"), ("lr", "train/lr"), ("plrc", "loss/plrc")] {
            want.push((
                l["step"].as_i64().unwrap(),
                tag.to_string(),
                l[field].as_f64().unwrap() as f32,
            ));
        }
    }
    let mut got: Vec<(i64, String, f32)> = scalars
        .iter()
        .filter(|s| ["loss/total", "train/lr", "loss/plrc"].contains(&s.tag.as_str()))
        .map(|s| (s.step, s.tag.clone(), s.value))
        .collect();
    got.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.cmp(&b.1)));
    want.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.cmp(&b.1)));
    assert_eq!(got, want);
    let times: Vec<f64> = scalars
        .iter()
        .filter(|s| s.tag == "loss/total")
        .map(|s| s.wall_time)
        .collect();
    assert_eq!(
        times,
        [1.0, 2.0, 3.0, 4.0].map(|s| 1.7e9 + s),
        "the recorded times"
    );
    let first = &calico_tensorboard::read_events(&events).unwrap()[0];
    assert_eq!(first.file_version, calico_tensorboard::FILE_VERSION);
}

#[test]
fn plots_a_png() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("loss.png");
    let series = vec![calico_train::Series {
        name: "prc".into(),
        points: (0..50).map(|i| (i as f64, (-(i as f64) / 10.0).exp())).collect(),
    }];
    calico_train::plot_series(&path, "loss", &series, (480, 320)).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
}

/// A learning-rate scale of `s` on a group moves its variables `s` times as far in the first step (the
/// AdamW update of step 1 does not depend on the learning rate; the decoupled decay scales with it too).
#[test]
fn lr_scale_moves_a_group_proportionally_and_zero_freezes_it() {
    let device = Device::Cpu;
    let cfg = AdamWConfig {
        weight_decay: 0.1,
        ..AdamWConfig::calico_pretrain()
    };
    let mut deltas = Vec::new();
    for scale in [1.0, 0.25, 0.0] {
        let s = setup();
        let before: Vec<Vec<f32>> = calico_train::named_vars(&s.varmap)
            .iter()
            .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
            .collect();
        let mut opt = AdamW::new(&s.varmap, cfg.clone()).unwrap();
        assert_eq!(
            opt.set_lr_scale("fc1.", scale).unwrap(),
            2,
            "fc1.weight and fc1.bias"
        );
        let x = Tensor::from_vec(
            (0..16 * 4).map(|i| (i as f32 * 0.37).sin()).collect(),
            (16, 4),
            &device,
        )
        .unwrap();
        let loss = s.model.forward(&x).unwrap().sqr().unwrap().mean_all().unwrap();
        opt.step(&loss.backward().unwrap(), 1e-2).unwrap();
        let d: Vec<(String, f32)> = calico_train::named_vars(&s.varmap)
            .iter()
            .zip(&before)
            .map(|((name, v), b)| {
                let now: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                let moved = now.iter().zip(b).map(|(a, b)| (a - b).abs()).sum::<f32>();
                (name.clone(), moved)
            })
            .collect();
        deltas.push(d);
    }
    for (i, (name, full)) in deltas[0].iter().enumerate() {
        let (quarter, frozen) = (deltas[1][i].1, deltas[2][i].1);
        assert!(*full > 0.0, "{name} moved");
        if name.starts_with("fc1.") {
            assert!(
                (quarter / full - 0.25).abs() < 1e-3,
                "{name}: {quarter} vs {full}"
            );
            assert_eq!(frozen, 0.0, "{name} frozen at scale 0");
        } else {
            assert_eq!((quarter, frozen), (*full, *full), "{name} is not in the group");
        }
    }
    let s = setup();
    let mut opt = AdamW::new(&s.varmap, cfg).unwrap();
    assert!(opt.set_lr_scale("fc1.", -1.0).is_err());
    assert!(opt.set_lr_scale("fc1.", f64::NAN).is_err());
}

#[test]
fn the_same_state_gives_the_same_checkpoint_bytes_with_sorted_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let device = Device::Cpu;
    let s = setup();
    let mut opt = AdamW::new(&s.varmap, AdamWConfig::calico_pretrain()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    train_step(&s, &mut opt, &mut rng, 4);
    let meta = CheckpointMeta {
        step: 1,
        epoch: 0,
        rng: RngState::of(&rng),
        extra: serde_json::json!({"stage": "prc", "best": 0.5}),
    };
    // The metadata used to go through a HashMap, whose order differs between maps: eight saves would have
    // disagreed with near certainty.
    let files: Vec<Vec<u8>> = (0..8)
        .map(|i| {
            let path = dir.path().join(format!("c{i}.safetensors"));
            save_checkpoint(&path, &s.varmap, Some(&opt), &meta).unwrap();
            std::fs::read(&path).unwrap()
        })
        .collect();
    assert!(files.iter().all(|f| f == &files[0]));
    let n = u64::from_le_bytes(files[0][..8].try_into().unwrap()) as usize;
    assert_eq!(n % 8, 0);
    let header = std::str::from_utf8(&files[0][8..8 + n]).unwrap();
    assert!(
        header.starts_with(r#"{"__metadata__":{"calico.crc32c":""#)
            && header.contains(r#"","calico.epoch":"0","calico.extra":"#),
        "{header}"
    );
    let keys: Vec<usize> = ["calico.epoch", "calico.extra", "calico.rng", "calico.step"]
        .iter()
        .map(|k| header.find(k).unwrap())
        .collect();
    assert!(keys.windows(2).all(|w| w[0] < w[1]), "{header}");
    // The independent reader accepts the rewritten header and finds every tensor's bytes.
    let st = safetensors::SafeTensors::deserialize(&files[0]).unwrap();
    assert_eq!(st.len(), 3 * calico_train::named_vars(&s.varmap).len());
    // And ours restores the exact weights and metadata.
    let path = dir.path().join("c0.safetensors");
    let ckpt = LoadedCheckpoint::read(&path, &device).unwrap();
    assert_eq!(ckpt.meta, meta);
    let back = setup();
    for (_, var) in calico_train::named_vars(&back.varmap) {
        var.set(&var.as_tensor().zeros_like().unwrap()).unwrap();
    }
    ckpt.restore_model(&back.varmap).unwrap();
    assert_eq!(weights(&back.varmap), weights(&s.varmap));
    // A model with no variables still gives a readable file.
    let empty = dir.path().join("empty.safetensors");
    save_checkpoint(&empty, &VarMap::new(), None, &meta).unwrap();
    assert_eq!(LoadedCheckpoint::read(&empty, &device).unwrap().meta, meta);
}
