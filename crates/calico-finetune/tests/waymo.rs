//! Waymo fine-tuning end to end on a tiny synthetic Waymo world (calico-sim's `generate_waymo`): the label
//! fraction keeps whole segments, a few-step run writes the Waymo metrics, the same seed gives the same losses,
//! map segmentation is refused, the Waymo pre-training encoder fits, and the run folder lock.

use calico_train::RunConfig as _;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use calico_data::{ClassLabel, DatasetKind, SceneDataset, WaymoClass};
use calico_finetune::{
    Error, FinetuneConfig, FinetuneData, FinetunedModel, LIDAR_PREFIX, Network, Preset, RunOptions, Silent,
    Task, WAYMO_CLASSES, WaymoResults, build_batch, class_index, head_num_classes, label_detections,
    load_init, schedule_steps,
};
use calico_models::config::Modality;
use calico_models::lidar::LidarEncoder;
use calico_models::model::seeded_var_builder;
use calico_pretrain::PretrainConfig;
use calico_train::{CheckpointMeta, RngState, save_checkpoint};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use rand::SeedableRng;

/// Frames per segment of the test world.
const FRAMES: usize = 2;

/// `training/`: 4 segments (seed 0); `validation/`: 1 segment (seed 1); two 10 Hz frames each, no cameras,
/// a 360-column TOP laser.
fn dataset() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        for (sub, segments, seed) in [("training", 4, 0), ("validation", 1, 1)] {
            let mut sim = calico_sim::SimConfig::tiny();
            sim.scenes = segments;
            sim.seed = seed;
            sim.keyframes_per_scene = FRAMES;
            sim.cameras.enabled = false;
            sim.lidar.azimuth_steps = 360;
            let out = dir.path().join("world").join(sub);
            calico_sim::generate_waymo(&sim, &out, &calico_sim::WaymoOptions::default(), &|_| {}).unwrap();
        }
        dir
    })
    .path()
    .join("world")
    .leak()
}

/// The tiny LiDAR detector adapted to Waymo, on 32 x 32 cells of 1.6 m, batch 2.
fn small() -> FinetuneConfig {
    let mut cfg = FinetuneConfig::preset(Preset::Tiny, Task::Detection, Modality::Lidar)
        .unwrap()
        .for_dataset(DatasetKind::Waymo)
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
    cfg.data.root = dataset().to_path_buf();
    cfg.validate().unwrap();
    cfg
}

fn losses(dir: &Path) -> Vec<f64> {
    calico_train::logged_losses(&dir.join("metrics.jsonl"))
        .unwrap()
        .into_iter()
        .map(|p| p.1)
        .collect()
}

fn sorted_segments(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "tfrecord"))
        .collect();
    files.sort();
    files
}

#[test]
fn waymo_preset_has_the_waymo_classes_and_old_configs_stay_nuscenes() {
    let cfg = small();
    assert_eq!(cfg.data.format, DatasetKind::Waymo);
    assert_eq!(
        (cfg.data.train_split.as_str(), cfg.data.eval_split.as_str()),
        ("training", "validation")
    );
    assert_eq!(head_num_classes(&cfg.model), Some(3));
    assert_eq!(
        WAYMO_CLASSES,
        [WaymoClass::Vehicle, WaymoClass::Pedestrian, WaymoClass::Cyclist]
    );
    assert_eq!(class_index(&ClassLabel::Waymo(WaymoClass::Cyclist)), Some(2));
    assert_eq!(class_index(&ClassLabel::Waymo(WaymoClass::Sign)), None);
    let text = cfg.to_toml().unwrap();
    assert!(text.contains("format = \"waymo\""), "{text}");
    assert_eq!(
        FinetuneConfig::from_toml_str(&text, Path::new("w.toml")).unwrap(),
        cfg
    );
    // A config file from before `data.format` is a nuScenes config.
    let tiny = FinetuneConfig::tiny();
    let old = tiny.to_toml().unwrap().replace("format = \"nuscenes\"\n", "");
    assert!(!old.contains("format ="));
    let parsed = FinetuneConfig::from_toml_str(&old, Path::new("old.toml")).unwrap();
    assert_eq!(parsed, tiny);
    assert_eq!(parsed.data.format, DatasetKind::NuScenes);
    assert_eq!(head_num_classes(&parsed.model), Some(10));
    // The default Waymo root of the tiny preset is the synthetic Waymo world.
    let w = FinetuneConfig::tiny().for_dataset(DatasetKind::Waymo);
    assert_eq!(w.data.root, Path::new(calico_finetune::SYNTHETIC_WAYMO_ROOT));
    // A nuScenes head on Waymo data is refused.
    let mut mismatched = cfg.clone();
    calico_finetune::set_num_classes(&mut mismatched.model, 10);
    let err = mismatched.validate().unwrap_err().to_string();
    assert!(err.contains("10 classes") && err.contains("waymo has 3"), "{err}");
}

#[test]
fn segmentation_is_refused_for_waymo() {
    let seg = FinetuneConfig::preset(Preset::Tiny, Task::Segmentation, Modality::Lidar)
        .unwrap()
        .for_dataset(DatasetKind::Waymo);
    let err = seg.validate().unwrap_err().to_string();
    assert!(
        err.contains("seg") && err.contains("waymo") && err.contains("no map"),
        "{err}"
    );
    let tmp = tempfile::tempdir().unwrap();
    let err = calico_finetune::run(
        &seg,
        &tmp.path().join("seg"),
        &RunOptions::default(),
        calico_finetune::Evaluation::Run,
        &mut Silent,
    )
    .unwrap_err();
    assert!(matches!(err, Error::InvalidArgument(_)), "{err}");
    assert!(!tmp.path().join("seg").exists());
    // Also through an override of a Waymo detection config.
    let err = small().with_overrides(&["task=\"seg\""]).unwrap_err().to_string();
    assert!(err.contains("map"), "{err}");
}

#[test]
fn the_label_fraction_keeps_whole_segments() {
    let mut cfg = small();
    cfg.fraction = 0.5;
    let data = FinetuneData::open_any(&cfg).unwrap();
    let files = sorted_segments(&dataset().join("training"));
    assert_eq!(files.len(), 4);
    // Every 2nd segment in file order: segments 0 and 2, with all their frames.
    let names = data.scene_names();
    let expected: Vec<String> = [&files[0], &files[2]]
        .iter()
        .map(|p| {
            let stem = p.file_stem().unwrap().to_string_lossy().into_owned();
            stem.trim_start_matches("segment-")
                .trim_end_matches("_with_camera_labels")
                .to_string()
        })
        .collect();
    assert_eq!(names, expected);
    assert_eq!(data.len(), 2 * FRAMES);
    let contexts: Vec<String> = (0..data.len())
        .map(|i| data.sample(i).unwrap().scene_name.clone())
        .collect();
    for name in &names {
        assert_eq!(
            contexts.iter().filter(|c| *c == name).count(),
            FRAMES,
            "{name}: {contexts:?}"
        );
    }
    // Training batches hold only those frames, and their boxes are the Waymo classes.
    let (per_epoch, _) = schedule_steps(&cfg, data.len()).unwrap();
    let mut labels = std::collections::BTreeSet::new();
    for step in 0..per_epoch {
        let b = build_batch(&data, &cfg, step).unwrap();
        for (i, boxes) in b.keyframes.iter().zip(&b.boxes) {
            assert!(names.contains(&data.sample(*i).unwrap().scene_name));
            labels.extend(boxes.iter().map(|g| g.label));
        }
    }
    assert!(!labels.is_empty() && labels.iter().all(|&l| l < 3), "{labels:?}");
    // The whole split is every frame; the nuScenes-only view refuses a Waymo config.
    let mut all = cfg.clone();
    all.fraction = 1.0;
    assert_eq!(FinetuneData::open_any(&all).unwrap().len(), 4 * FRAMES);
    assert!(FinetuneData::open(&all).is_err());
}

#[test]
fn a_few_steps_write_the_waymo_metrics() {
    let mut cfg = small();
    cfg.train.max_steps = Some(3);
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
    assert_eq!((s.end_step, losses(&dir).len()), (3, 3));
    let report = s.metrics.as_ref().and_then(|m| m.waymo()).unwrap().clone();
    assert!(s.metrics.as_ref().unwrap().detection().is_none());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    for class in ["vehicle", "pedestrian", "cyclist"] {
        for level in ["L1", "L2"] {
            for key in ["AP", "APH", "num_ground_truth", "num_predictions"] {
                assert!(
                    json[class][level][key].is_number(),
                    "{class}.{level}.{key} in {json}"
                );
            }
        }
    }
    for key in ["mAP_L1", "mAPH_L1", "mAP_L2", "mAPH_L2"] {
        let v = json[key].as_f64().unwrap();
        assert!((0.0..=1.0 + 1e-6).contains(&v), "{key} = {v}");
    }
    assert!(json.get("sign").is_none() && json.get("NDS").is_none());
    assert_eq!(json["num_frames"].as_u64(), Some(FRAMES as u64));
    assert_eq!(json["mAP_L1"].as_f64(), Some(report.map_l1));
    let vehicle = report.vehicle.as_ref().unwrap();
    assert!(vehicle.l2.num_ground_truth >= vehicle.l1.num_ground_truth && vehicle.l1.num_ground_truth > 0);
    // results_waymo.json holds the predictions; re-evaluating them (and the reloaded model's own predictions)
    // gives the same metrics, and the ground truth is the validation segment's.
    let file = WaymoResults::read(&dir.join("results_waymo.json")).unwrap();
    assert!(!file.predictions.is_empty());
    let model = FinetunedModel::load(&dir).unwrap();
    let samples = model.eval_samples().unwrap();
    assert_eq!(samples.len(), FRAMES);
    let preds = model
        .waymo_predictions(&samples, &model.predict(&samples).unwrap())
        .unwrap();
    assert_eq!(preds, file.predictions());
    assert_eq!(model.evaluate_waymo(&preds).unwrap(), report);
    // The labels themselves, as detections, score AP = APH = 1: sample boxes, frame keys and the metrics'
    // ground truth agree (the sample's LiDAR frame is the vehicle frame).
    let perfect = label_detections(&samples);
    let best = model
        .evaluate_waymo(&model.waymo_predictions(&samples, &perfect).unwrap())
        .unwrap();
    for class in [&best.vehicle, &best.pedestrian] {
        let c = class.as_ref().unwrap();
        assert!(c.l1.num_ground_truth > 0);
        for m in [&c.l1, &c.l2] {
            assert!(m.ap > 0.999 && m.aph > 0.999, "{best:?}");
        }
    }
    let gts = calico_eval::waymo::waymo_ground_truth(&model.eval_dataset().unwrap()).unwrap();
    assert!(gts.iter().all(|g| g.frame.context_name == samples[0].scene_name));
    assert!(model.submission(&samples, &[Vec::new(), Vec::new()]).is_err());
    assert_eq!(model.eval_dataset().unwrap().len(), FRAMES);
}

#[test]
fn same_seed_same_losses() {
    let mut cfg = small();
    cfg.train.max_steps = Some(3);
    let tmp = tempfile::tempdir().unwrap();
    let skip = RunOptions::default();
    let (a, b, c) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("c"));
    calico_finetune::run(&cfg, &a, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    calico_finetune::run(&cfg, &b, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    assert_eq!(losses(&a).len(), 3);
    assert_eq!(losses(&a), losses(&b));
    let mut other = cfg.clone();
    other.seed = 1;
    calico_finetune::run(&other, &c, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    assert_ne!(losses(&a), losses(&c));
}

#[test]
fn a_waymo_pretraining_encoder_loads_and_a_nuscenes_one_does_not() {
    let waymo = FinetuneConfig::preset(Preset::Tiny, Task::Detection, Modality::Lidar)
        .unwrap()
        .for_dataset(DatasetKind::Waymo);
    let pre = PretrainConfig::tiny()
        .with_overrides(&["method=\"prc\""])
        .unwrap()
        .for_dataset(DatasetKind::Waymo);
    // The presets agree on the LiDAR encoder (vehicle-frame pillar z range), so `--init` works as is.
    assert_eq!(waymo.model.lidar.as_ref(), Some(&pre.lidar));
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("pretrain-prc-waymo");
    std::fs::create_dir_all(run.join("prc").join("checkpoints")).unwrap();
    std::fs::write(run.join("config.toml"), pre.to_toml().unwrap()).unwrap();
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 99, DType::F32, &Device::Cpu);
    LidarEncoder::new(&pre.lidar, vb.pp("encoders").pp("lidar")).unwrap();
    let meta = CheckpointMeta {
        step: 1,
        epoch: 0,
        rng: RngState::of(&rand_chacha::ChaCha8Rng::seed_from_u64(0)),
        extra: serde_json::json!({"stage": "prc"}),
    };
    save_checkpoint(&run.join("prc/checkpoints/final.safetensors"), &vm, None, &meta).unwrap();
    calico_train::Exports {
        method: "prc".into(),
        parts: vec![calico_train::ExportedPart {
            prefix: LIDAR_PREFIX.into(),
            phase: "prc".into(),
            checkpoint: "prc/checkpoints/final.safetensors".into(),
            config: serde_json::to_value(&pre.lidar).unwrap(),
        }],
    }
    .write(&run)
    .unwrap();
    let report = load_init(&Network::new(&waymo).unwrap(), &waymo, &run).unwrap();
    assert_eq!(report.loaded.len(), 1);
    assert_eq!(report.loaded[0].prefix, LIDAR_PREFIX);
    assert!(report.loaded[0].tensors > 10);
    // The nuScenes fine-tune's LiDAR-frame z range differs: refused, naming the encoder.
    let nusc = FinetuneConfig::preset(Preset::Tiny, Task::Detection, Modality::Lidar).unwrap();
    let err = load_init(&Network::new(&nusc).unwrap(), &nusc, &run)
        .unwrap_err()
        .to_string();
    assert!(err.contains("LiDAR encoder config differs"), "{err}");
}

#[test]
fn a_run_folder_in_use_is_refused_and_a_stale_lock_does_not_block_resume() {
    let mut cfg = small();
    cfg.train.max_steps = Some(2);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("locked");
    std::fs::create_dir_all(&dir).unwrap();
    let holder = std::fs::File::create(dir.join("run.lock")).unwrap();
    holder.try_lock().unwrap();
    let skip = RunOptions::default();
    let err =
        calico_finetune::run(&cfg, &dir, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap_err();
    assert!(
        matches!(err, Error::Train(calico_train::Error::RunLocked { .. })),
        "{err}"
    );
    assert!(
        err.to_string().contains("in use by another fine-tuning process"),
        "{err}"
    );
    assert!(!dir.join("config.toml").exists());
    drop(holder);
    // The lock file stays behind (as after a crash) but nobody holds it: a run and its resume go ahead.
    let stop = RunOptions {
        stop_at_step: Some(1),
        ..skip.clone()
    };
    assert!(
        calico_finetune::run(&cfg, &dir, &stop, calico_finetune::Evaluation::Skip, &mut Silent)
            .unwrap()
            .stopped
    );
    assert!(dir.join("run.lock").exists());
    let s = calico_finetune::resume(&dir, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap();
    assert_eq!((s.start_step, s.end_step), (1, 2));
    // While this process holds the lock of a folder, a second run into it is refused.
    let again = std::fs::OpenOptions::new()
        .write(true)
        .open(dir.join("run.lock"))
        .unwrap();
    again.try_lock().unwrap();
    let err =
        calico_finetune::resume(&dir, &skip, calico_finetune::Evaluation::Skip, &mut Silent).unwrap_err();
    assert!(err.to_string().contains("in use"), "{err}");
}
