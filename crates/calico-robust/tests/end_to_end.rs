//! The whole harness on a real (tiny) fine-tuned model: a small synthetic world, a short LiDAR fine-tune, then
//! the attack and a corruption sweep through the run folder, with every file written.

use calico_train::RunConfig as _;
use std::path::Path;

use calico_finetune::{DeviceSpec, FinetuneConfig, RunOptions, Silent};
use calico_robust::Detector;
use calico_robust::finetuned::{FinetunedDetector, attack_dir, corrupt_dir};
use calico_robust::spoof::AttackConfig;
use calico_robust::{CorruptConfig, Corruption};

fn world(root: &Path) {
    let mut sim = calico_sim::SimConfig::tiny();
    sim.scenes = 3;
    sim.keyframes_per_scene = 2;
    sim.val_every = 3;
    sim.cameras.enabled = false;
    calico_sim::generate(&sim, root, &|_| {}).unwrap();
}

fn finetune(world: &Path, run: &Path, steps: u64) {
    let mut cfg = FinetuneConfig::tiny()
        .with_overrides(&[
            "train.epochs=1",
            "train.min_steps=0",
            &format!("train.max_steps={steps}"),
        ])
        .unwrap();
    cfg.data.root = world.to_path_buf();
    calico_finetune::run(
        &cfg,
        run,
        &RunOptions::default(),
        calico_finetune::Evaluation::Run,
        &mut Silent,
    )
    .unwrap();
}

#[test]
fn harness_runs_on_a_tiny_fine_tuned_model() {
    let dir = tempfile::tempdir().unwrap();
    let (root, run, reference) = (
        dir.path().join("world"),
        dir.path().join("run"),
        dir.path().join("rand"),
    );
    world(&root);
    finetune(&root, &run, 2);
    finetune(&root, &reference, 1);

    let attack = attack_dir(&run, &[60, 200], &AttackConfig::paper(), None).unwrap();
    assert_eq!(attack.budgets.len(), 2);
    assert!(attack.library_traces > 0);
    assert_eq!(
        attack.frames_used.len() + attack.skipped_occupied.len() + attack.skipped_clean_detection.len(),
        2,
        "the one val scene has 2 keyframes"
    );
    assert!(
        attack
            .budgets
            .iter()
            .all(|b| (0.0..=1.0).contains(&b.asr) && b.frames == attack.frames_used.len())
    );
    // The LiDAR model says how many spoofed points its pillarisation keeps: some, at most K.
    for b in &attack.budgets {
        let kept = b.mean_spoofed_points_kept.unwrap();
        assert!(kept > 0.0 && kept <= b.budget as f64, "K {}: {kept}", b.budget);
    }
    // Kept points agree with pillarize: as many as the pillars hold in total.
    let det = FinetunedDetector::load(&run).unwrap();
    // Another device than the run's: the CPU given explicitly predicts the same boxes; a CUDA device without the
    // `cuda` feature is a clear error, not a fallback.
    let on_cpu = FinetunedDetector::load_on(&run, Some(DeviceSpec::Cpu)).unwrap();
    let first = &det.eval_samples().unwrap()[..1];
    assert_eq!(
        format!("{:?}", on_cpu.predict(first).unwrap()),
        format!("{:?}", det.predict(first).unwrap())
    );
    if !cfg!(feature = "cuda") {
        let err = FinetunedDetector::load_on(&run, Some(DeviceSpec::Cuda(0))).unwrap_err();
        assert!(err.to_string().contains("`cuda` feature"), "{err}");
    }
    let s0 = &det.eval_samples().unwrap()[0];
    let kept = det.kept_points(s0).unwrap().unwrap();
    let rows: Vec<[f32; 5]> = s0
        .lidar
        .points
        .iter()
        .map(|p| [p.x_m, p.y_m, p.z_m, p.intensity, p.time_lag_s])
        .collect();
    let voxelize = &det.model().config().model.lidar.as_ref().unwrap().voxelize;
    let pillars = calico_models::lidar::pillarize(voxelize, &rows).unwrap();
    assert_eq!(kept.len(), s0.lidar.len());
    assert_eq!(
        kept.iter().filter(|&&k| k).count(),
        pillars.counts.iter().sum::<usize>()
    );

    let mut cfg = CorruptConfig::full();
    cfg.corruptions = vec![Corruption::BeamDropping, Corruption::Darkness];
    cfg.severities = vec![1, 5];
    let (sweep, ce) = corrupt_dir(&run, Some(&reference), &cfg, None, None, &|_, _, _, _| {}).unwrap();
    assert_eq!(
        sweep.not_applicable,
        [Corruption::Darkness],
        "a LiDAR-only model has no images"
    );
    assert_eq!(sweep.results.len(), 1);
    assert!(sweep.results[0].nds.iter().all(|v| (0.0..=1.0).contains(v)));
    let ce = ce.unwrap();
    assert_eq!(ce.rows.len(), 1);
    assert!(ce.mce.is_finite() && ce.mce > 0.0);
    // The harness's NDS equals the fine-tune crate's evaluation on the whole split, and works on a part of it.
    let samples = det.eval_samples().unwrap();
    let dets = det.predict(&samples).unwrap();
    let whole = det
        .model()
        .evaluate(&det.model().submission(&samples, &dets).unwrap())
        .unwrap()
        .nds;
    assert_eq!(det.nds(&samples, &dets).unwrap(), whole);
    assert!((0.0..=1.0).contains(&det.nds(&samples[..1], &dets[..1]).unwrap()));
    for f in [
        "attack.json",
        "attack.md",
        "attack.png",
        "corrupt.json",
        "corrupt.md",
        "corrupt.png",
    ] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    assert!(run.join("corrupt_reference.json").is_file() && !reference.join("corrupt.json").exists());
}
