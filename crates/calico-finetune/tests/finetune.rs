//! End-to-end tests on a very small synthetic world: encoder loading from a pre-training checkpoint, the
//! label fraction, determinism and exact resume, a fine-tune that learns, the submission, and segmentation; a
//! VoxelNet LiDAR branch (gradients with either head, init from a VoxelNet pre-training run).

use calico_train::RunConfig as _;
use std::path::Path;
use std::sync::OnceLock;

use calico_data::SceneDataset;
use calico_finetune::{
    CAMERA_PREFIX, Error, FinetuneConfig, FinetuneData, FinetunedModel, LIDAR_PREFIX, Network, Preset,
    RunOptions, Silent, Task, build_batch, label_detections, load_init, schedule_steps,
};
use calico_models::config::{DetectionHeadKind, Modality};
use calico_models::lidar::{LidarBackbone, LidarEncoder, PointOrder};
use calico_models::model::BevFusionTargets;
use calico_models::model::seeded_var_builder;
use calico_pretrain::PretrainConfig;
use calico_train::{CheckpointMeta, LoadedCheckpoint, RngState, named_vars, save_checkpoint};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use rand::SeedableRng;

/// Five scenes of two keyframes (scene 3 is `synth_val`), sparse LiDAR, 100 x 56 images.
fn dataset() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let mut sim = calico_sim::SimConfig::tiny();
        sim.scenes = 5;
        sim.keyframes_per_scene = 2;
        sim.lidar.lead_in_sweeps = 0;
        sim.lidar.azimuth_steps = 360;
        sim.cameras.image_scale = 0.0625;
        calico_sim::generate(&sim, &dir.path().join("world"), &|_| {}).unwrap();
        dir
    })
    .path()
    .join("world")
    .leak()
}

/// A fine-tune config sized for tests: 32 x 32 BEV cells of 1.6 m, batch 2.
fn small(task: Task, modality: Modality) -> FinetuneConfig {
    let mut cfg = FinetuneConfig::preset(Preset::Tiny, task, modality)
        .unwrap()
        .with_overrides(&[
            "model.lidar.voxelize.x_range_m=[-25.6, 25.6]",
            "model.lidar.voxelize.y_range_m=[-25.6, 25.6]",
            "model.lidar.voxelize.pillar_m=1.6",
            "train.epochs=1",
            "train.min_steps=0",
            "train.checkpoint_every_steps=1",
            "data.workers=2",
        ])
        .unwrap();
    if let Some(map) = cfg.model.heads.map.as_mut() {
        map.output_grid = calico_models::lidar::OutGrid {
            x_range_m: [-24.0, 24.0],
            y_range_m: [-24.0, 24.0],
            cell_m: 1.5,
            nx: 32,
            ny: 32,
        };
    }
    cfg.data.root = dataset().to_path_buf();
    cfg.validate().unwrap();
    cfg
}

/// A fake pre-training run folder (method `prc`) whose LiDAR encoder config is the model's and whose PRC
/// checkpoint holds a seeded LiDAR encoder plus a projection-head tensor.
fn fake_pretrain_run(dir: &Path, cfg: &FinetuneConfig) -> VarMap {
    let mut pre = PretrainConfig::tiny()
        .with_overrides(&["method=\"prc\""])
        .unwrap();
    pre.lidar = cfg.model.lidar.clone().unwrap();
    std::fs::create_dir_all(dir.join("prc").join("checkpoints")).unwrap();
    std::fs::write(dir.join("config.toml"), pre.to_toml().unwrap()).unwrap();
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 99, DType::F32, &Device::Cpu);
    LidarEncoder::new(&pre.lidar, vb.pp("encoders").pp("lidar")).unwrap();
    vb.pp("heads").pp("prc").get((4, 4), "weight").unwrap();
    let meta = CheckpointMeta {
        step: 1,
        epoch: 0,
        rng: RngState::of(&rand_chacha::ChaCha8Rng::seed_from_u64(0)),
        extra: serde_json::json!({"stage": "prc"}),
    };
    save_checkpoint(&dir.join("prc/checkpoints/final.safetensors"), &vm, None, &meta).unwrap();
    calico_train::Exports {
        method: "prc".into(),
        parts: vec![calico_train::ExportedPart {
            prefix: LIDAR_PREFIX.into(),
            phase: "prc".into(),
            checkpoint: "prc/checkpoints/final.safetensors".into(),
            config: serde_json::to_value(&pre.lidar).unwrap(),
        }],
    }
    .write(dir)
    .unwrap();
    vm
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn init_loads_exactly_the_encoder_and_leaves_the_rest_random() {
    let cfg = small(Task::Detection, Modality::Lidar);
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("pretrain-prc");
    let pre_vm = fake_pretrain_run(&run, &cfg);
    let net = Network::new(&cfg).unwrap();
    let fresh = Network::new(&cfg).unwrap();
    let report = load_init(&net, &cfg, &run).unwrap();
    let pre: std::collections::HashMap<String, Tensor> = named_vars(&pre_vm)
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    let (mut enc, mut other) = (0, 0);
    for ((name, v), (_, f)) in named_vars(&net.varmap).into_iter().zip(named_vars(&fresh.varmap)) {
        if name.starts_with(LIDAR_PREFIX) {
            assert_eq!(values(v.as_tensor()), values(&pre[&name]), "{name}");
            enc += 1;
        } else {
            assert_eq!(values(v.as_tensor()), values(f.as_tensor()), "{name} changed");
            other += 1;
        }
    }
    assert!(enc > 10 && other > 10, "{enc} {other}");
    assert_eq!(report.loaded.len(), 1);
    assert_eq!((report.loaded[0].tensors, report.random_tensors), (enc, other));
    // A different encoder config is refused with a clear message, and a model with no matching encoder too.
    let mut wide = cfg.clone();
    if let Some(l) = wide.model.lidar.as_mut() {
        l.voxelize.max_pillars += 1;
    }
    let err = load_init(&Network::new(&wide).unwrap(), &wide, &run)
        .unwrap_err()
        .to_string();
    assert!(err.contains("LiDAR encoder config differs"), "{err}");
    let mut cam = FinetuneConfig::preset(Preset::Tiny, Task::Detection, Modality::Camera).unwrap();
    cam.model.camera = Some(small_camera());
    let err = load_init(&Network::new(&cam).unwrap(), &cam, &run).unwrap_err();
    assert!(
        matches!(err, Error::Init { .. }) && err.to_string().contains("no tensor"),
        "{err}"
    );
    let _ = CAMERA_PREFIX;
}

#[test]
fn training_batches_hold_only_the_fraction() {
    let mut cfg = small(Task::Detection, Modality::Lidar);
    cfg.fraction = 0.5;
    let data = FinetuneData::open(&cfg).unwrap();
    // synth_train = scenes 0, 1, 2, 4 (scene 3 is val); half of them = every 2nd: scenes 0 and 2.
    let names = data.scene_names();
    assert_eq!(names.len(), 2, "{names:?}");
    let nusc = data.split().nuscenes().clone();
    let allowed: Vec<String> = data
        .split()
        .sample_indices()
        .iter()
        .map(|&s| nusc.tables().sample[s].token.clone())
        .collect();
    assert_eq!(allowed.len(), 4);
    let (per_epoch, _) = schedule_steps(&cfg, data.len()).unwrap();
    let mut seen = std::collections::HashSet::new();
    for step in 0..2 * per_epoch {
        let b = build_batch(&data, &cfg, step).unwrap();
        for (token, boxes) in b.input.tokens.iter().zip(&b.boxes) {
            assert!(allowed.contains(token), "{token} is outside the fraction");
            let s = nusc.sample_index(token).unwrap();
            let anns = data.split().get(
                data.split()
                    .sample_indices()
                    .iter()
                    .position(|&x| x == s)
                    .unwrap(),
            );
            assert!(boxes.len() <= anns.unwrap().annotations.len());
            seen.insert(token.clone());
        }
    }
    assert_eq!(seen.len(), 4);
    // Same step, same batch (a pure function of seed, epoch, index).
    let (a, b) = (
        build_batch(&data, &cfg, 1).unwrap(),
        build_batch(&data, &cfg, 1).unwrap(),
    );
    assert_eq!(a.input.points, b.input.points);
}

fn losses(dir: &Path) -> Vec<f64> {
    calico_train::logged_losses(&dir.join("metrics.jsonl"))
        .unwrap()
        .into_iter()
        .map(|p| p.1)
        .collect()
}

#[test]
fn same_seed_same_losses_and_resume_is_exact() {
    let mut cfg = small(Task::Detection, Modality::Lidar);
    cfg.train.max_steps = Some(4);
    let tmp = tempfile::tempdir().unwrap();
    let skip = RunOptions::default();
    let (a, b, c) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("c"));
    calico_finetune::run(&cfg, &a, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    calico_finetune::run(&cfg, &b, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    assert_eq!(losses(&a), losses(&b));
    assert_eq!(losses(&a).len(), 4);
    let stop = RunOptions {
        stop_at_step: Some(2),
        ..skip.clone()
    };
    let s = calico_finetune::run(&cfg, &c, &stop, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    assert!(s.stopped && s.metrics.is_none());
    assert!(matches!(
        calico_finetune::run(&cfg, &c, &skip, calico_finetune::Evaluation::Skip, &mut Silent),
        Err(Error::Train(calico_train::Error::RunExists { .. }))
    ));
    calico_finetune::resume(&c, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    assert_eq!(losses(&a), losses(&c));
    let wa = LoadedCheckpoint::read(&a.join("checkpoints/final.safetensors"), &Device::Cpu).unwrap();
    let wc = LoadedCheckpoint::read(&c.join("checkpoints/final.safetensors"), &Device::Cpu).unwrap();
    let net = Network::new(&cfg).unwrap();
    for (name, _) in named_vars(&net.varmap) {
        let key = format!("model.{name}");
        assert_eq!(
            values(wa.tensor(&key).unwrap()),
            values(wc.tensor(&key).unwrap()),
            "{key}"
        );
    }
    // Another seed gives other losses.
    let mut other = cfg.clone();
    other.seed = 1;
    calico_finetune::run(
        &other,
        &tmp.path().join("d"),
        &skip,
        calico_finetune::Evaluation::Skip,
        &mut Silent,
    )
    .unwrap();
    assert_ne!(losses(&a), losses(&tmp.path().join("d")));
}

#[test]
fn precise_bn_rewrites_only_the_running_statistics() {
    let tmp = tempfile::tempdir().unwrap();
    let skip = RunOptions::default();
    let net = Network::new(&small(Task::Detection, Modality::Lidar)).unwrap();
    for batches in [0usize, 3] {
        let mut cfg = small(Task::Detection, Modality::Lidar);
        cfg.train.max_steps = Some(2);
        cfg.train.precise_bn_batches = batches;
        let dir = tmp.path().join(format!("bn{batches}"));
        calico_finetune::run(&cfg, &dir, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
        let last = LoadedCheckpoint::read(&dir.join("checkpoints/last.safetensors"), &Device::Cpu).unwrap();
        let fin = LoadedCheckpoint::read(&dir.join("checkpoints/final.safetensors"), &Device::Cpu).unwrap();
        let (mut stats, mut changed) = (0, 0);
        for (name, _) in named_vars(&net.varmap) {
            let key = format!("model.{name}");
            let (a, b) = (
                values(last.tensor(&key).unwrap()),
                values(fin.tensor(&key).unwrap()),
            );
            if calico_models::nn::is_running_stat(&name) {
                stats += 1;
                changed += usize::from(a != b);
            } else {
                assert_eq!(a, b, "{key}: a trained weight changed after the last step");
            }
        }
        assert!(stats > 10, "{stats} running statistics");
        if batches == 0 {
            assert_eq!(changed, 0);
        } else {
            // Every BatchNorm the detector's forward pass reaches was recalibrated.
            assert_eq!(
                changed, stats,
                "{changed} of {stats} running statistics recalibrated"
            );
        }
    }
}

#[test]
fn a_tiny_finetune_lowers_its_loss_and_writes_a_valid_submission() {
    let mut cfg = small(Task::Detection, Modality::Lidar);
    cfg.fraction = 0.5;
    cfg.train.max_steps = Some(14);
    cfg.train.epochs = 7;
    cfg.data.augmentation = calico_geometry::BevAugmentationConfig::none();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let s = calico_finetune::run(
        &cfg,
        &dir,
        &RunOptions::default(),
        calico_finetune::Evaluation::Run,
        &mut Silent,
    )
    .unwrap();
    let l = losses(&dir);
    let (head, tail) = ((l[0] + l[1]) / 2.0, (l[l.len() - 2] + l[l.len() - 1]) / 2.0);
    assert!(tail < 0.7 * head, "loss {head} -> {tail}: {l:?}");
    assert!(s.metrics.and_then(|m| m.detection()).is_some());
    // The written submission validates, round-trips, and re-evaluates to the same metrics.
    let sub = calico_eval::read_results(&dir.join("results_nusc.json")).unwrap();
    let model = FinetunedModel::load(&dir).unwrap();
    let samples = model.eval_samples().unwrap();
    assert_eq!(samples.len(), 2);
    let dets = model.predict(&samples).unwrap();
    let again = model.submission(&samples, &dets).unwrap();
    assert_eq!(again, sub);
    assert!(sub.num_boxes() > 0);
    let report = model.evaluate(&again).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(json["NDS"].as_f64().unwrap(), report.nds);
    // TensorBoard's copy: the metrics as `eval/` scalars and the loss picture, at the last step.
    let events = dir.join(calico_train::OUTPUT_EVENTS);
    let nds = calico_tensorboard::scalars_of(&events).unwrap();
    let nds = nds.iter().find(|v| v.tag == "eval/NDS").unwrap();
    assert_eq!((nds.step, nds.value), (14, report.nds as f32));
    assert_eq!(calico_tensorboard::images_of(&events).unwrap()[0].0, "loss");
    let by_file = calico_eval::evaluate_results_file(
        dataset(),
        "v1.0-trainval",
        "synth_val",
        &dir.join("results_nusc.json"),
    )
    .unwrap();
    assert_eq!(by_file.nds, report.nds);
    // The labels themselves, as detections, score AP 1 with no translation, scale or orientation error: the
    // samples' LiDAR-frame boxes, the submission's global frame and the evaluation's ground truth agree.
    let perfect = label_detections(&samples);
    let best = model
        .evaluate(&model.submission(&samples, &perfect).unwrap())
        .unwrap();
    let with_gt: Vec<&str> = best
        .per_class
        .0
        .iter()
        .filter(|(_, c)| c.ap > 0.0)
        .map(|(k, _)| k.as_str())
        .collect();
    assert!(with_gt.contains(&"car"), "{with_gt:?}");
    for (class, c) in &best.per_class.0 {
        if c.ap == 0.0 {
            continue;
        }
        assert!(c.ap > 0.999, "{class}: AP {}", c.ap);
        // ATE, ASE, AOE (NaN where the class has none: cones have no orientation).
        for (name, e) in ["ATE", "ASE", "AOE"].iter().zip(&c.tp_errors.0[..3]) {
            assert!(e.is_nan() || *e < 1e-4, "{class} {name} {e}");
        }
    }
    let car = &best.per_class.0[0];
    assert_eq!(car.0, "car");
    assert!(car.1.tp_errors.0[2] < 1e-4, "car AOE {}", car.1.tp_errors.0[2]);
}

#[test]
fn segmentation_fusion_runs_and_reports_miou() {
    let mut cfg = small(Task::Segmentation, Modality::Fusion);
    cfg.model.camera = Some(small_camera());
    cfg.data.image_train.final_size_wh_px = [88, 32];
    cfg.data.image_test.final_size_wh_px = [88, 32];
    cfg.data.image_train.resize_range = [0.9, 1.0];
    cfg.data.image_test.resize_range = [0.95, 0.95];
    cfg.train.max_steps = Some(2);
    cfg.validate().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seg");
    let s = calico_finetune::run(
        &cfg,
        &dir,
        &RunOptions::default(),
        calico_finetune::Evaluation::Run,
        &mut Silent,
    )
    .unwrap();
    let miou = s.metrics.and_then(|m| m.miou()).unwrap();
    assert!((0.0..=1.0).contains(&miou));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(json["per_class"].as_array().unwrap().len(), 6);
    assert_eq!(json["thresholds"].as_array().unwrap().len(), 7);
}

/// The tiny camera encoder on the test grid (32 x 32 @ 1.6 m) with 88 x 32 images.
fn small_camera() -> calico_models::camera::CameraEncoderConfig {
    let mut c = calico_models::camera::CameraEncoderConfig::tiny();
    c.vtransform.image_size_hw_px = [32, 88];
    c.vtransform.feature_size_hw = [4, 11];
    c.vtransform.downsample = 1;
    c.vtransform.grid.x_bound_m = [-25.6, 25.6, 1.6];
    c.vtransform.grid.y_bound_m = [-25.6, 25.6, 1.6];
    c
}

#[test]
fn backbone_weights_load_beside_a_lidar_init_and_are_recorded() {
    use calico_models::camera::{BackboneInit, ImageBackbone, ResNet, Unmatched, WeightSource};
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = small(Task::Detection, Modality::Fusion);
    let mut camera = small_camera();
    // A torchvision-named state dict of the camera backbone, with the classifier calico has no place for.
    let src = VarMap::new();
    let vb = seeded_var_builder(&src, 31, DType::F32, &Device::Cpu);
    let ImageBackbone::ResNet(r) = &camera.backbone else {
        panic!("the tiny camera backbone is a ResNet")
    };
    ResNet::new(r, vb.clone()).unwrap();
    vb.pp("fc").get((10, r.stage_channels(3)), "weight").unwrap();
    let path = tmp.path().join("resnet.safetensors");
    src.save(&path).unwrap();
    camera.backbone_init = Some(BackboneInit {
        path: path.clone(),
        unmatched: Unmatched::Refuse,
    });
    cfg.model.camera = Some(camera);
    // The pre-training run exports the LiDAR encoder only: the backbone weights load too.
    let run = tmp.path().join("pretrain-prc");
    fake_pretrain_run(&run, &cfg);
    let net = Network::new(&cfg).unwrap();
    let pre = load_init(&net, &cfg, &run).unwrap();
    let lidar = pre.loaded[0].tensors;
    let report = calico_finetune::load_backbone_init(&net, Some(pre))
        .unwrap()
        .unwrap();
    let b = report.backbone.as_ref().unwrap();
    assert_eq!(
        (b.source, b.path.clone(), b.ignored.clone()),
        (WeightSource::TorchvisionResNet, path, vec!["fc.weight".into()])
    );
    let prefix = format!("{CAMERA_PREFIX}backbone.");
    let src_vars: std::collections::HashMap<String, Tensor> = named_vars(&src)
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    let mut n = 0;
    for (name, v) in named_vars(&net.varmap) {
        if let Some(local) = name.strip_prefix(&prefix) {
            assert_eq!(values(v.as_tensor()), values(&src_vars[local]), "{name}");
            n += 1;
        }
    }
    assert_eq!(b.loaded, n);
    assert_eq!(report.random_tensors, named_vars(&net.varmap).len() - lidar - n);
    // What `init.json` holds reads back.
    let json = serde_json::to_string(&report).unwrap();
    assert_eq!(
        serde_json::from_str::<calico_finetune::InitReport>(&json).unwrap(),
        report
    );
    // Without a pre-training run the report holds the backbone alone.
    let alone = calico_finetune::load_backbone_init(&Network::new(&cfg).unwrap(), None)
        .unwrap()
        .unwrap();
    assert!(alone.run.is_none() && alone.loaded.is_empty() && alone.backbone.is_some());
}

#[test]
fn the_default_pretraining_encoders_fit_the_tiny_fusion_finetune() {
    // `cargo xtask pretrain` (tiny) then `cargo xtask finetune --modality fusion --init RUN` must load both
    // encoders: `load_init` refuses any difference.
    let pre = PretrainConfig::tiny();
    for task in [Task::Detection, Task::Segmentation] {
        let ft = FinetuneConfig::preset(Preset::Tiny, task, Modality::Fusion).unwrap();
        assert_eq!(
            ft.model.lidar.as_ref(),
            Some(&pre.lidar),
            "{task:?} LiDAR encoder"
        );
        assert_eq!(
            ft.model.camera.as_ref(),
            Some(&pre.camera),
            "{task:?} camera encoder"
        );
    }
}

#[test]
fn encoder_lr_scale_zero_keeps_the_pretrained_encoder_and_trains_the_rest() {
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = small(Task::Detection, Modality::Lidar);
    let run = tmp.path().join("pretrain-prc");
    fake_pretrain_run(&run, &cfg);
    cfg.init = Some(run.clone());
    cfg.train.max_steps = Some(2);
    cfg.train.encoder_lr_scale = 0.0;
    let dir = tmp.path().join("frozen");
    let skip = RunOptions::default();
    let whole =
        calico_finetune::run(&cfg, &dir, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    assert_eq!(whole.init.as_ref().and_then(|i| i.run.clone()), Some(run.clone()));
    // A run stopped after its first step and resumed reports the init the interrupted run loaded.
    let (resumed, stop) = (
        tmp.path().join("resumed"),
        RunOptions {
            stop_at_step: Some(1),
            ..skip.clone()
        },
    );
    calico_finetune::run(
        &cfg,
        &resumed,
        &stop,
        calico_finetune::Evaluation::Skip,
        &mut Silent,
    )
    .unwrap();
    let again =
        calico_finetune::resume(&resumed, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    assert_eq!(again.init, whole.init);
    let init = Network::new(&cfg).unwrap();
    load_init(&init, &cfg, &run).unwrap();
    let fin = LoadedCheckpoint::read(&dir.join("checkpoints/final.safetensors"), &Device::Cpu).unwrap();
    let (mut kept, mut trained) = (0, 0);
    for (name, v) in named_vars(&init.varmap) {
        if calico_models::nn::is_running_stat(&name) {
            continue;
        }
        let now = values(fin.tensor(&format!("model.{name}")).unwrap());
        if name.starts_with(LIDAR_PREFIX) {
            assert_eq!(now, values(v.as_tensor()), "{name} moved at scale 0");
            kept += 1;
        } else {
            trained += usize::from(now != values(v.as_tensor()));
        }
    }
    assert!(kept > 10 && trained > 10, "{kept} kept, {trained} trained");
}

#[test]
fn the_fine_tune_network_starts_with_the_fuser_its_config_names() {
    use calico_models::fuser::FuserInit;
    let mut cfg = small(Task::Segmentation, Modality::Fusion);
    cfg.model.camera = Some(small_camera());
    cfg.data.image_train.final_size_wh_px = [88, 32];
    cfg.data.image_test.final_size_wh_px = [88, 32];
    for init in [FuserInit::Random, FuserInit::PassThrough] {
        cfg.model.fuser.as_mut().unwrap().init = init;
        cfg.validate().unwrap();
        let net = calico_finetune::Network::new(&cfg).unwrap();
        let w: Vec<f32> = net.varmap.data().lock().unwrap()["fuser.0.weight"]
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let f = cfg.model.fuser.as_ref().unwrap();
        let (cam, row) = (f.in_channels[0], f.in_channels.iter().sum::<usize>() * 9);
        for o in 0..f.out_channels {
            let nonzero: Vec<usize> = (0..row).filter(|&j| w[o * row + j] != 0.0).collect();
            match init {
                FuserInit::PassThrough => assert_eq!(nonzero, vec![(cam + o) * 9 + 4], "row {o}"),
                FuserInit::Random => assert!(nonzero.len() > row / 2, "row {o}: {} non-zero", nonzero.len()),
            }
        }
    }
}

/// `small` with the tiny VoxelNet as the LiDAR branch (`cargo xtask finetune --lidar voxelnet`).
fn small_voxelnet(head: DetectionHeadKind) -> FinetuneConfig {
    let mut cfg = small(Task::Detection, Modality::Lidar);
    cfg.set_lidar_backbone(Preset::Tiny, LidarBackbone::VoxelNet);
    cfg.set_detection_head(Preset::Tiny, head);
    cfg.validate().unwrap();
    cfg
}

#[test]
fn a_voxelnet_finetune_step_reaches_every_variable_with_either_head() {
    for head in [DetectionHeadKind::TransFusion, DetectionHeadKind::CenterPoint] {
        let cfg = small_voxelnet(head);
        let net = Network::new(&cfg).unwrap();
        assert_eq!(
            net.model.head_grid().nx,
            64,
            "the 64 x 64 VoxelNet cells at the tiny decoder's stride 1"
        );
        let data = FinetuneData::open(&cfg).unwrap();
        let batch = build_batch(&data, &cfg, 0).unwrap();
        assert!(matches!(batch.input.lidar_order, PointOrder::Shuffled { .. }));
        assert!(batch.boxes.iter().any(|b| !b.is_empty()), "the batch has boxes");
        let out = net.forward(&batch.input, true).unwrap();
        let targets = BevFusionTargets {
            boxes: Some(batch.boxes.as_slice()),
            map: None,
        };
        let loss = net.model.loss(&out, &targets).unwrap().total;
        let grads = loss.backward().unwrap();
        let missing = calico_models::nn::vars_without_gradient(&net.varmap, &grads).unwrap();
        assert!(missing.is_empty(), "{head:?}: no gradient for {missing:?}");
        let sparse = named_vars(&net.varmap)
            .iter()
            .filter(|(n, _)| n.starts_with("encoders.lidar.backbone.encoder_layers."))
            .count();
        assert!(sparse > 10, "{head:?}: {sparse} sparse-encoder variables");
    }
}

#[test]
fn a_voxelnet_finetune_starts_from_a_voxelnet_pretraining_run() {
    let tmp = tempfile::tempdir().unwrap();
    let mut pre = PretrainConfig::tiny()
        .with_overrides(&[
            "method=\"prc\"",
            "sampler.n_rich=32",
            "sampler.n_less=32",
            "head.hidden_dim=32",
            "head.out_dim=16",
            "prc.epochs=1",
            "prc.max_steps=2",
        ])
        .unwrap();
    pre.set_lidar_backbone(Preset::Tiny, LidarBackbone::VoxelNet);
    pre.data.root = dataset().to_path_buf();
    pre.data.pool_cache = Some(tmp.path().join("pool"));
    let run = tmp.path().join("pretrain-prc-voxelnet");
    let s = calico_pretrain::run(&pre, &run, &calico_pretrain::RunOptions::default(), &mut Silent).unwrap();
    assert_eq!(s.stages[0].end_step, 2);
    // `--lidar voxelnet` gives the fine-tune preset the pre-training preset's encoder, so the run loads.
    let mut cfg = FinetuneConfig::preset(Preset::Tiny, Task::Detection, Modality::Lidar).unwrap();
    cfg.set_lidar_backbone(Preset::Tiny, LidarBackbone::VoxelNet);
    assert_eq!(cfg.model.lidar.as_ref(), Some(&pre.lidar));
    cfg.data = small(Task::Detection, Modality::Lidar).data;
    cfg.validate().unwrap();
    let net = Network::new(&cfg).unwrap();
    let report = load_init(&net, &cfg, &run).unwrap();
    let ckpt = LoadedCheckpoint::read(&s.stages[0].checkpoint, &Device::Cpu).unwrap();
    let mut loaded = 0;
    for (name, var) in named_vars(&net.varmap)
        .into_iter()
        .filter(|(n, _)| n.starts_with(LIDAR_PREFIX))
    {
        let saved = ckpt.tensor(&format!("model.{name}")).unwrap();
        assert_eq!(values(var.as_tensor()), values(saved), "{name}");
        loaded += 1;
    }
    assert!(
        loaded > 20 && report.loaded[0].tensors == loaded,
        "{loaded} {report:?}"
    );
    // A PointPillars fine-tune refuses the VoxelNet run.
    let pillars = FinetuneConfig::preset(Preset::Tiny, Task::Detection, Modality::Lidar).unwrap();
    let err = load_init(&Network::new(&pillars).unwrap(), &pillars, &run).unwrap_err();
    assert!(err.to_string().contains("LiDAR encoder config differs"), "{err}");
}

/// One fine-tune step (fusion detection: camera + LiDAR encoders, fuser, decoder, CenterPoint) run fused and
/// generic (`calico_ops::OpsMode`): the loss agrees to 1e-4 and every gradient to 1e-4 or its rounding floor.
#[test]
#[ignore = "open (issue 25): the CenterPoint heatmap branch's first conv weight differs by 6.6e-4 (relative) between \
            the modes, beyond 1e-4 and four times its rounding floor; the same family as the calico-models fusion step"]
fn one_fusion_step_is_the_same_fused_and_generic() {
    let mut cfg = small(Task::Detection, Modality::Fusion);
    cfg.model.camera = Some(small_camera());
    cfg.data.image_train.final_size_wh_px = [88, 32];
    cfg.data.image_test.final_size_wh_px = [88, 32];
    cfg.validate().unwrap();
    let data = FinetuneData::open(&cfg).unwrap();
    let batch = build_batch(&data, &cfg, 0).unwrap();
    let net = Network::new(&cfg).unwrap();
    let vars: Vec<(String, candle_core::Var)> = {
        let d = net.varmap.data().lock().unwrap();
        let mut v: Vec<_> = d
            .iter()
            .filter(|(n, _)| !calico_models::nn::is_running_stat(n))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let step = || {
        let out = net.forward(&batch.input, true)?;
        let targets = calico_models::model::BevFusionTargets {
            boxes: Some(batch.boxes.as_slice()),
            map: None,
        };
        Ok::<_, Error>(net.model.loss(&out, &targets)?.total)
    };
    let cmp = calico_ops::testing::compare_modes(&vars, step).unwrap();
    // Each gradient to 1e-4, or to 4x the spread the fused path itself shows under an eight-rounding (1e-6)
    // weight perturbation (the step's max-pools, segment maxes and ReLUs flip under rounding).
    let floor = calico_ops::testing::rounding_floor(&vars, &cmp.fused, 1e-6, &[1, 2], step).unwrap();
    if let Err(e) = cmp.check_with_floor(1e-4, &floor, 4.0) {
        panic!("{e}");
    }
    assert!(cmp.fused.loss.is_finite() && cmp.fused.loss > 0.0);
    let missing = cmp.without_gradient();
    assert!(missing.is_empty(), "no gradient for {missing:?}");
}

/// Data parallel: a LiDAR detection fine-tune (two steps at a global batch of 2, one precise-BN batch) on two
/// ranks of an in-process group, one keyframe each, trains what one process trains at batch 2, with either
/// head: their loss normalisers (positives, heatmap peaks, regression targets) are counted over the global
/// batch. The ranks run BatchNorm's generic code (SyncBN bypasses the fused kernel), so the yardstick is the
/// spread between two one-process runs on the fused and the generic op paths: each figure (first and second
/// loss, first and second gradient norm, final weights, L2) of the ranks must be within 4x that spread of the
/// fused one-process run, or within 1e-5 (losses) / 1e-4 (the rest); a per-rank normaliser would miss the
/// losses by tens of percent. Rank 0 writes the files one process writes. Figures: docs/results/data-parallel.md.
#[test]
fn two_ranks_fine_tune_what_one_process_fine_tunes_at_the_same_global_batch() {
    for head in [DetectionHeadKind::CenterPoint, DetectionHeadKind::TransFusion] {
        let mut cfg = small(Task::Detection, Modality::Lidar);
        cfg.set_detection_head(Preset::Tiny, head);
        cfg.train.max_steps = Some(2);
        cfg.train.precise_bn_batches = 1;
        cfg.validate().unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let [one, generic, two] = ["one", "generic", "two"].map(|n| tmp.path().join(n));
        let skip = calico_finetune::Evaluation::Skip;
        calico_finetune::run(&cfg, &one, &RunOptions::default(), skip, &mut Silent).unwrap();
        calico_ops::with_ops_mode(calico_ops::OpsMode::Generic, || {
            calico_finetune::run(&cfg, &generic, &RunOptions::default(), skip, &mut Silent)
        })
        .unwrap();
        calico_dist::testing::ThreadGroup::run(2, |group| {
            let options = RunOptions {
                group,
                ..RunOptions::default()
            };
            calico_finetune::run(&cfg, &two, &options, skip, &mut Silent).map_err(|e| {
                calico_dist::Error::Collective {
                    op: "test run",
                    reason: e.to_string(),
                }
            })
        })
        .unwrap();
        // [first loss, second loss, first gradient norm, second gradient norm] of a run.
        let figures = |d: &Path| -> Vec<f64> {
            let log = calico_train::MetricsLog::read_all(&d.join("metrics.jsonl")).unwrap();
            assert_eq!(log.len(), 2, "{head:?}: {}", d.display());
            ["loss", "grad_norm"]
                .iter()
                .flat_map(|k| log.iter().map(|l| l[*k].as_f64().unwrap()).collect::<Vec<_>>())
                .collect()
        };
        let ckpt = |d: &Path| d.join("checkpoints/final.safetensors");
        // The running statistics of TransFusion's query-position embedding (`self_posembed`'s BatchNorm) are
        // those of the proposals' positions, a top-k of the heatmap: a rounding-level difference of the weights
        // after step 1 moves one proposal in step 2, and these statistics with it, as far as a training step
        // (measured on an AVX-512 machine: 6.6 of the 6.6 squared difference between the runs; every other
        // tensor 0.006 or less). They are left out of the weight comparison; the losses and gradient norms
        // above see the flip too and stay within their bounds.
        let hidden = |n: &str| n.contains("self_posembed.position_embedding_head.1.running_");
        let weights = |d: &Path| {
            calico_testkit::runs::relative_weight_difference_except(&ckpt(&one), &ckpt(d), hidden).unwrap()
        };
        let rel = |x: f64, y: f64| (x - y).abs() / x.abs();
        let (base, path_spread, ranks) = (figures(&one), figures(&generic), figures(&two));
        let names = [
            "first loss",
            "second loss",
            "first gradient norm",
            "second gradient norm",
        ];
        for (k, name) in names.iter().enumerate() {
            let (spread, apart) = (rel(base[k], path_spread[k]), rel(base[k], ranks[k]));
            let floor: f64 = if k < 2 { 1e-5 } else { 1e-4 };
            eprintln!("{head:?} {name}: ranks {apart:.1e} from one process; fused vs generic {spread:.1e}");
            assert!(
                apart <= floor.max(4.0 * spread),
                "{head:?} {name}: {base:?} vs {ranks:?}"
            );
        }
        let (spread, apart) = (weights(&generic), weights(&two));
        eprintln!(
            "{head:?} final weights: ranks {apart:.1e} from one process; fused vs generic {spread:.1e}"
        );
        assert!(
            apart <= 1e-4_f64.max(4.0 * spread),
            "{head:?}: final weights {apart:e} apart"
        );
        assert_eq!(
            calico_testkit::runs::files_under(&one).unwrap(),
            calico_testkit::runs::files_under(&two).unwrap()
        );
    }
}
