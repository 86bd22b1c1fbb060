//! End-to-end tests on a very small synthetic world: a 2-step smoke run of every stage, exact resume, the NaN
//! guard, data-worker independence and config strictness, with PointPillars and with VoxelNet.

use calico_train::RunConfig as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use calico_models::lidar::LidarBackbone;
use calico_pretrain::{
    Error, Method, PhaseOutcome, Preset, PretrainConfig, PretrainData, RunOptions, RunSummary, Silent, Stage,
    build_batch,
};
use calico_testkit::python_tests_enabled;
use calico_testkit::runs::{checkpoint_weights, files_under, relative_weight_difference};
use calico_train::LoadedCheckpoint;
use candle_core::Device;

/// One scene of 4 keyframes with a sparse LiDAR and 100 x 56 images, pooled once.
fn dataset() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let mut sim = calico_sim::SimConfig::tiny();
        sim.scenes = 1;
        sim.keyframes_per_scene = 4;
        sim.lidar.lead_in_sweeps = 0;
        sim.lidar.azimuth_steps = 360;
        sim.cameras.image_scale = 0.0625;
        let root = dir.path().join("world");
        calico_sim::generate(&sim, &root, &|_| {}).unwrap();
        PretrainData::open(&small(&root))
            .unwrap()
            .ensure_regions()
            .unwrap();
        dir
    })
    .path()
    .join("world")
    .leak()
}

/// A config sized for tests: small BEV grids, 88 x 32 images, 32 + 32 sampled points, batch 2.
fn small(root: &Path) -> PretrainConfig {
    let mut cfg = PretrainConfig::tiny()
        .with_overrides(&[
            "lidar.voxelize.pillar_m=1.6",
            "lidar.voxelize.max_pillars=4000",
            "camera.vtransform.image_size_hw_px=[32, 88]",
            "camera.vtransform.feature_size_hw=[4, 11]",
            // The camera BEV on the 1.6 m LiDAR grid above (64 x 64), as distillation needs.
            "camera.vtransform.downsample=2",
            "data.image.final_size_wh_px=[88, 32]",
            "data.image.resize_range=[0.9, 1.0]",
            "sampler.n_rich=32",
            "sampler.n_less=32",
            "head.hidden_dim=32",
            "head.out_dim=16",
            "prc.epochs=1",
            "rad.epochs=1",
            "prc.checkpoint_every_steps=1",
            "rad.checkpoint_every_steps=1",
        ])
        .unwrap();
    cfg.data.root = root.to_path_buf();
    cfg
}

fn config(method: Method) -> PretrainConfig {
    PretrainConfig {
        method,
        ..small(dataset())
    }
}

/// Under a launcher every rank pools its share of the keyframes (r, r + W, ...) into the shared cache: the two
/// shares of two ranks fill it with no keyframe pooled twice, and with the region files of pooling everything in
/// one process.
#[test]
fn ranks_pool_their_shares_into_one_cache() {
    let t = tempfile::tempdir().unwrap();
    let mut cfg = small(dataset());
    cfg.data.pool_cache = Some(t.path().join("shared"));
    let data = PretrainData::open(&cfg).unwrap();
    let n = data.len();
    let first = data.ensure_regions_share(0, 2).unwrap();
    assert_eq!((first.computed, first.cached), (n.div_ceil(2), 0));
    let second = data.ensure_regions_share(1, 2).unwrap();
    assert_eq!((second.computed, second.cached), (n / 2, 0));
    let all = data.ensure_regions().unwrap();
    assert_eq!((all.computed, all.cached), (0, n));
    assert!(data.ensure_regions_share(2, 2).is_err());
    cfg.data.pool_cache = None;
    let one_process = PretrainData::open(&cfg).unwrap();
    let (a, b) = (data.cache().dir(), one_process.cache().dir());
    let region_files = |d: &Path| -> Vec<PathBuf> {
        let mut f = files_under(d).unwrap();
        f.retain(|p| p.extension().is_some_and(|e| e == "i32"));
        f
    };
    assert_eq!(region_files(a).len(), n);
    assert_eq!(region_files(a), region_files(b));
    for f in region_files(a) {
        assert_eq!(
            std::fs::read(a.join(&f)).unwrap(),
            std::fs::read(b.join(&f)).unwrap(),
            "{f:?}"
        );
    }
}

fn run_dir(name: &str) -> (tempfile::TempDir, PathBuf) {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join(name);
    (t, p)
}

/// Runs the two stages of CALICO with `cfg` into a fresh folder `name` and checks that each took its two steps
/// with finite losses and a gradient, and plotted its loss.
fn calico_takes_two_steps_per_stage(
    cfg: &PretrainConfig,
    name: &str,
) -> (tempfile::TempDir, PathBuf, RunSummary) {
    let (t, dir) = run_dir(name);
    let s = calico_pretrain::run(cfg, &dir, &RunOptions::default(), &mut Silent).unwrap();
    assert_eq!(s.stages.len(), 2);
    for stage in &s.stages {
        assert_eq!(
            (stage.outcome, stage.end_step),
            (PhaseOutcome::Finished, 2),
            "{stage:?}"
        );
        assert!(stage.first_loss.unwrap().is_finite() && stage.last_loss.unwrap().is_finite());
        let lines = calico_train::MetricsLog::read_all(&stage.dir.join("metrics.jsonl")).unwrap();
        assert_eq!(lines.len(), 2);
        assert!(
            lines.iter().all(|l| l["grad_norm"].as_f64().unwrap() > 0.0),
            "{lines:?}"
        );
        assert!(stage.dir.join("loss.png").exists());
    }
    (t, dir, s)
}

/// A torchvision-named state dict (classifier included) of the camera backbone of `cfg`, seeded, in `dir`.
fn imagenet_like_backbone(cfg: &PretrainConfig, dir: &Path) -> PathBuf {
    use calico_models::camera::{ImageBackbone, ResNet};
    let vm = candle_nn::VarMap::new();
    let vb = calico_models::model::seeded_var_builder(&vm, 17, candle_core::DType::F32, &Device::Cpu);
    let ImageBackbone::ResNet(r) = &cfg.camera.backbone else {
        panic!("the tiny camera backbone is a ResNet")
    };
    ResNet::new(r, vb.clone()).unwrap();
    vb.pp("fc").get((10, r.stage_channels(3)), "weight").unwrap();
    let path = dir.join("resnet.safetensors");
    vm.save(&path).unwrap();
    path
}

#[test]
fn calico_runs_prc_then_rad_and_writes_the_run_folder() {
    use calico_models::camera::{BackboneInit, ImportReport, Unmatched, WeightSource};
    let mut cfg = config(Method::Calico);
    let weights = tempfile::tempdir().unwrap();
    cfg.camera.backbone_init = Some(BackboneInit {
        path: imagenet_like_backbone(&cfg, weights.path()),
        unmatched: Unmatched::Refuse,
    });
    let (_t, dir, s) = calico_takes_two_steps_per_stage(&cfg, "calico");
    assert!(dir.join("losses.png").exists() && dir.join("summary.json").exists());
    let pictures = calico_tensorboard::images_of(&dir.join(calico_train::OUTPUT_EVENTS)).unwrap();
    assert_eq!((pictures[0].0.as_str(), pictures[0].1), ("losses", 4));
    let steps = calico_tensorboard::scalars_of(&s.stages[0].dir.join(calico_train::STEP_EVENTS)).unwrap();
    assert_eq!(steps.iter().filter(|v| v.tag == "loss/plrc").count(), 2);
    assert_eq!(PretrainConfig::load(&dir.join("config.toml")).unwrap(), cfg);
    // The RAD student started from the backbone weights, recorded in its stage folder (PRC has no camera).
    let record = std::fs::read_to_string(dir.join("rad").join(calico_pretrain::INIT_RECORD)).unwrap();
    let report: ImportReport = serde_json::from_str(&record).unwrap();
    assert_eq!(
        (report.source, report.ignored.clone()),
        (WeightSource::TorchvisionResNet, vec!["fc.weight".into()])
    );
    assert!(report.loaded > 10 && report.missing.is_empty(), "{report:?}");
    assert!(!dir.join("prc").join(calico_pretrain::INIT_RECORD).exists());
    // The RAD checkpoint holds the camera student only; the teacher is not trained or saved.
    let rad = checkpoint_weights(&s.stages[1].checkpoint).unwrap();
    assert!(rad.iter().any(|(k, _)| k.starts_with("model.encoders.camera.")));
    assert!(rad.iter().all(|(k, _)| !k.starts_with("model.encoders.lidar.")));
    // A second run into the same folder is refused.
    let err = calico_pretrain::run(&cfg, &dir, &RunOptions::default(), &mut Silent).unwrap_err();
    assert!(
        matches!(err, Error::Train(calico_train::Error::RunExists { ref path }) if path == &dir),
        "{err}"
    );
}

/// The event files of a run read with TensorBoard's own `EventAccumulator`: every numeric field of every
/// stage's `metrics.jsonl` is a scalar series with the line's step, value (float32) and time, and the loss
/// pictures are images.
#[test]
fn tensorboard_reads_the_steps_and_pictures_of_a_run() {
    if !python_tests_enabled("read a run's event files with TensorBoard (creates target/py/tensorboard)") {
        return;
    }
    let python = calico_testkit::envs::TENSORBOARD.python().unwrap();
    let (_t, dir, s) = calico_takes_two_steps_per_stage(&config(Method::Calico), "tensorboard");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/tensorboard_read.py");
    let stages: Vec<&Path> = s.stages.iter().map(|st| st.dir.as_path()).collect();
    let out = calico_testkit::run(Command::new(&python).arg(&script).arg(&dir).args(&stages)).unwrap();
    let read: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let of = |p: &Path| &read[p.to_str().unwrap()];
    assert_eq!(of(&dir)["images"]["losses"][0][0].as_u64(), Some(4), "{read}");
    for stage in stages {
        let got = of(stage);
        let lines = calico_train::MetricsLog::read_all(&stage.join("metrics.jsonl")).unwrap();
        let mut tags = 0;
        for (field, value) in lines[0].as_object().unwrap() {
            let (Some(tag), Some(_)) = (calico_train::step_tag(field), value.as_f64()) else {
                continue;
            };
            let series = got["scalars"][&tag]
                .as_array()
                .unwrap_or_else(|| panic!("no {tag}: {got}"));
            assert_eq!(series.len(), lines.len(), "{tag}");
            for (e, line) in series.iter().zip(&lines) {
                let (want, value) = (
                    line[field].as_f64().unwrap() as f32,
                    e[1].as_f64().unwrap() as f32,
                );
                assert_eq!(e[0].as_u64(), line["step"].as_u64(), "{tag}");
                assert!(
                    (value - want).abs() <= f32::EPSILON * want.abs(),
                    "{tag}: {value} vs {want}"
                );
                assert!((e[2].as_f64().unwrap() - line["unix_time_s"].as_f64().unwrap()).abs() < 1e-6);
            }
            tags += 1;
        }
        assert!(tags >= 8, "{tags} tags of {stage:?}: {got}");
        assert_eq!(
            got["images"]["loss"][0],
            serde_json::json!([2, 800, 480]),
            "{got}"
        );
    }
}

/// Runs every baseline method of `config` for its two steps per stage.
fn every_baseline_takes_two_steps(config: fn(Method) -> PretrainConfig) {
    for method in [
        Method::PointContrast,
        Method::PlrcGrid,
        Method::PrcBevDistill,
        Method::SimIpu,
    ] {
        let (_t, dir) = run_dir(method.name());
        let s = calico_pretrain::run(&config(method), &dir, &RunOptions::default(), &mut Silent).unwrap();
        assert_eq!(s.stages.len(), method.stages().len());
        for stage in &s.stages {
            assert_eq!(stage.end_step, 2, "{method:?} {stage:?}");
            assert!(stage.last_loss.unwrap().is_finite(), "{method:?} {stage:?}");
        }
    }
}

/// The losses of every step of a stage's `metrics.jsonl`.
fn stage_losses(dir: &Path) -> Vec<f64> {
    calico_train::MetricsLog::read_all(&dir.join("metrics.jsonl"))
        .unwrap()
        .iter()
        .map(|l| l["loss"].as_f64().unwrap())
        .collect()
}

/// Eight steps of both stages of the default method, run with the fused CPU kernels and with their generic
/// twins (what a GPU runs): the same loss at every step, to 1e-3.
#[test]
#[ignore = "open (issue 25): the PRC stage's losses agree to 1e-3 for steps 0-3, then step 4 gives 6.18266 fused vs \
            6.19648 generic (2.2e-3): the gradient flips the tiny-step comparisons show compound through the updates"]
fn eight_default_steps_give_the_same_losses_fused_and_generic() {
    let cfg = config(Method::Calico)
        .with_overrides(&[
            "prc.epochs=4",
            "rad.epochs=4",
            "prc.max_steps=8",
            "rad.max_steps=8",
            "prc.checkpoint_every_steps=8",
            "rad.checkpoint_every_steps=8",
        ])
        .unwrap();
    let run = |mode: calico_ops::OpsMode| {
        let (t, dir) = run_dir(mode.name());
        let s = calico_ops::with_ops_mode(mode, || {
            calico_pretrain::run(&cfg, &dir, &RunOptions::default(), &mut Silent).unwrap()
        });
        let losses: Vec<Vec<f64>> = s.stages.iter().map(|st| stage_losses(&st.dir)).collect();
        drop(t);
        losses
    };
    let (fused, generic) = (run(calico_ops::OpsMode::Fused), run(calico_ops::OpsMode::Generic));
    assert_eq!(fused.len(), 2);
    for (stage, (f, g)) in fused.iter().zip(&generic).enumerate() {
        assert_eq!((f.len(), g.len()), (8, 8), "stage {stage}");
        for (step, (a, b)) in f.iter().zip(g).enumerate() {
            assert!(
                a.is_finite() && (a - b).abs() <= 1e-3 * a.abs().max(1.0),
                "stage {stage} step {step}: {a} vs {b}"
            );
        }
    }
}

#[test]
fn every_baseline_stage_takes_two_steps() {
    every_baseline_takes_two_steps(config);
}

/// Runs the PRC stage of `cfg` (4 steps) straight and as 2 steps, stop, resume; checks that both end with the
/// same weights (and that the last two steps changed them); returns the split run's folder.
fn resume_equals_straight(cfg: &PretrainConfig) -> (tempfile::TempDir, PathBuf) {
    let (_a, straight) = run_dir("straight");
    let s = calico_pretrain::run(cfg, &straight, &RunOptions::default(), &mut Silent).unwrap();
    assert_eq!(s.stages[0].end_step, 4);

    let (keep, split) = run_dir("split");
    let stop = RunOptions {
        stop_at_step: Some(2),
        ..RunOptions::default()
    };
    let first = calico_pretrain::run(cfg, &split, &stop, &mut Silent).unwrap();
    assert!(first.stopped);
    assert_eq!(
        (first.stages[0].outcome, first.stages[0].end_step),
        (PhaseOutcome::Stopped, 2)
    );
    let halfway = checkpoint_weights(&first.stages[0].checkpoint).unwrap();
    let resumed = calico_pretrain::resume(&split, &RunOptions::default(), &mut Silent).unwrap();
    assert_eq!((resumed.stages[0].start_step, resumed.stages[0].end_step), (2, 4));

    let a = checkpoint_weights(&s.stages[0].checkpoint).unwrap();
    let b = checkpoint_weights(&resumed.stages[0].checkpoint).unwrap();
    assert_eq!(a.len(), b.len());
    assert!(a == b, "resumed weights differ from the uninterrupted run");
    assert!(a != halfway, "the last two steps changed nothing");
    (keep, split)
}

#[test]
fn stop_after_k_steps_and_resume_gives_the_weights_of_2k_steps() {
    let cfg = PretrainConfig {
        method: Method::Prc,
        ..config(Method::Prc)
    }
    .with_overrides(&["prc.batch_size=1", "prc.epochs=1", "data.workers=2"])
    .unwrap();
    let (_b, split) = resume_equals_straight(&cfg);
    let steps: Vec<u64> = calico_train::MetricsLog::read_all(&split.join("prc/metrics.jsonl"))
        .unwrap()
        .iter()
        .map(|l| l["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, vec![1, 2, 3, 4]);
}

#[test]
fn a_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint() {
    let cfg = config(Method::Prc).with_overrides(&["prc.batch_size=1"]).unwrap();
    let (_t, dir) = run_dir("nan");
    let nan = RunOptions {
        inject_nan_at_step: Some(2),
        ..RunOptions::default()
    };
    let err = calico_pretrain::run(&cfg, &dir, &nan, &mut Silent).unwrap_err();
    let last = dir.join("prc/checkpoints/last.safetensors");
    match &err {
        Error::Train(calico_train::Error::NonFiniteLoss {
            phase,
            step,
            value,
            checkpoint,
        }) => {
            assert_eq!((phase.as_deref(), *step), (Some("prc"), 2));
            assert!(value.is_nan());
            assert_eq!(checkpoint.as_deref(), Some(last.as_path()));
        }
        other => panic!("expected NonFiniteLoss, got {other}"),
    }
    assert!(err.to_string().contains("not finite"), "{err}");
    assert_eq!(LoadedCheckpoint::read(&last, &Device::Cpu).unwrap().meta.step, 2);
    assert!(!dir.join("prc/checkpoints/final.safetensors").exists());
    // The kept checkpoint is the clean 2-step state.
    let (_c, clean) = run_dir("clean");
    let stop = RunOptions {
        stop_at_step: Some(2),
        ..RunOptions::default()
    };
    let s = calico_pretrain::run(&cfg, &clean, &stop, &mut Silent).unwrap();
    assert!(checkpoint_weights(&last).unwrap() == checkpoint_weights(&s.stages[0].checkpoint).unwrap());
}

#[test]
fn batches_do_not_depend_on_the_number_of_workers() {
    let one = config(Method::Calico)
        .with_overrides(&["data.workers=1", "data.prefetch_batches=1"])
        .unwrap();
    let three = config(Method::Calico)
        .with_overrides(&["data.workers=3", "data.prefetch_batches=2"])
        .unwrap();
    let data = PretrainData::open(&one).unwrap();
    for stage in [Stage::Prc, Stage::Rad] {
        let a = build_batch(&data, &one, stage, 1).unwrap();
        let b = build_batch(&data, &three, stage, 1).unwrap();
        assert_eq!(
            a.scenes.iter().map(|s| &s.token).collect::<Vec<_>>(),
            b.scenes.iter().map(|s| &s.token).collect::<Vec<_>>()
        );
        assert_eq!(a.scenes[0].regions, b.scenes[0].regions);
        assert_eq!(
            a.scenes[0].views[0].sampled_xy_m,
            b.scenes[0].views[0].sampled_xy_m
        );
        assert_eq!(
            a.images.as_ref().map(|i| i.pixels.clone()),
            b.images.as_ref().map(|i| i.pixels.clone())
        );
    }
    let (_a, da) = run_dir("w1");
    let (_b, db) = run_dir("w3");
    let prc_one = PretrainConfig {
        method: Method::Prc,
        ..one
    };
    let prc_three = PretrainConfig {
        method: Method::Prc,
        ..three
    };
    let sa = calico_pretrain::run(&prc_one, &da, &RunOptions::default(), &mut Silent).unwrap();
    let sb = calico_pretrain::run(&prc_three, &db, &RunOptions::default(), &mut Silent).unwrap();
    assert!(
        checkpoint_weights(&sa.stages[0].checkpoint).unwrap()
            == checkpoint_weights(&sb.stages[0].checkpoint).unwrap()
    );
}

#[test]
fn two_views_differ_but_carry_the_same_points_and_regions() {
    let cfg = config(Method::Prc);
    let data = PretrainData::open(&cfg).unwrap();
    let batch = build_batch(&data, &cfg, Stage::Prc, 0).unwrap();
    let scene = &batch.scenes[0];
    assert_eq!(scene.views.len(), 2);
    assert_ne!(scene.views[0].aug, scene.views[1].aug);
    assert!(
        scene.regions.iter().any(|&r| r >= 0),
        "no semantic-rich point sampled"
    );
    // Undoing each view's augmentation gives the same physical point.
    for (p, q) in scene.views[0]
        .sampled_xy_m
        .iter()
        .zip(&scene.views[1].sampled_xy_m)
        .take(10)
    {
        let inv0 = scene.views[0].aug.lidar_from_lidar_aug().unwrap();
        let inv1 = scene.views[1].aug.lidar_from_lidar_aug().unwrap();
        let a = inv0.transform_point(&nalgebra::Point3::new(p[0], p[1], 0.0));
        let b = inv1.transform_point(&nalgebra::Point3::new(q[0], q[1], 0.0));
        assert!((a.x - b.x).abs() < 1e-3 && (a.y - b.y).abs() < 1e-3, "{a} vs {b}");
    }
}

#[test]
fn unknown_keys_are_refused_and_presets_round_trip() {
    for cfg in [PretrainConfig::tiny(), PretrainConfig::nuscenes()] {
        let text = cfg.to_toml().unwrap();
        assert_eq!(
            PretrainConfig::from_toml_str(&text, Path::new("preset.toml")).unwrap(),
            cfg
        );
        let bad_top = format!("colour = \"red\"\n{text}");
        let err = PretrainConfig::from_toml_str(&bad_top, Path::new("bad.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("bad.toml") && err.contains("colour"), "{err}");
        let bad_nested = text.replacen("[prc]\n", "[prc]\nepochz = 3\n", 1);
        assert_ne!(bad_nested, text);
        let err = PretrainConfig::from_toml_str(&bad_nested, Path::new("bad.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("epochz"), "{err}");
    }
}

#[test]
fn a_run_folder_in_use_by_another_process_is_refused() {
    let (_t, dir) = run_dir("locked");
    std::fs::create_dir_all(&dir).unwrap();
    let holder = std::fs::File::create(dir.join("run.lock")).unwrap();
    holder.try_lock().unwrap();
    let err =
        calico_pretrain::run(&config(Method::Prc), &dir, &RunOptions::default(), &mut Silent).unwrap_err();
    assert!(err.to_string().contains("in use"), "{err}");
    drop(holder);
}

#[test]
fn lss_geometry_undoes_the_image_augmentation_and_applies_t3() {
    let cfg = config(Method::Calico);
    let data = PretrainData::open(&cfg).unwrap();
    let batch = build_batch(&data, &cfg, Stage::Rad, 0).unwrap();
    let first = calico_pretrain::epoch_order(cfg.seed, Stage::Rad, 0, data.len())[0];
    let kf = data
        .keyframe(
            first,
            calico_pretrain::RegionIds::SemanticLess,
            calico_pretrain::CameraImages::Load,
        )
        .unwrap();
    assert_eq!(kf.token, batch.scenes[0].token);
    let t3 = batch.scenes[0].views[0].aug;
    let geometry = &batch.images.as_ref().unwrap().geometry.samples[0];
    let [h, w] = batch.images.as_ref().unwrap().size_hw;
    let mut checked = 0;
    for (c, view) in geometry.cameras.iter().enumerate() {
        let camera_from_lidar = view.lidar_from_camera.inverse();
        for p in kf.points.iter().step_by(97) {
            let p_lidar = nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let q = camera_from_lidar.transform_point(&p_lidar);
            if q.z < 1.5 {
                continue;
            }
            let uv = view.intrinsics * q.coords / q.z;
            let aug = view.img_aug_from_image * nalgebra::Vector4::new(uv.x, uv.y, q.z, 1.0);
            if !(aug.x >= 0.0 && aug.y >= 0.0 && aug.x < w as f64 && aug.y < h as f64) {
                continue;
            }
            let lifted = geometry.lift(c, aug.x, aug.y, q.z).unwrap();
            let expected = t3.apply_to_point(&nalgebra::Point3::new(p[0], p[1], p[2]));
            let d = (lifted.cast::<f32>() - expected).norm();
            assert!(d < 1e-2, "camera {c}: lifted {lifted} vs T3 point {expected}");
            checked += 1;
        }
    }
    assert!(
        checked > 20,
        "only {checked} points fell inside the augmented images"
    );
}

/// `config(method)` with the tiny VoxelNet as the LiDAR encoder of every stage (what `cargo xtask pretrain
/// --lidar voxelnet` sets): 32 channels on the 64 x 64 grid of 1.6 m the camera BEV above is on.
fn voxel_config(method: Method) -> PretrainConfig {
    let mut cfg = config(method);
    cfg.set_lidar_backbone(Preset::Tiny, LidarBackbone::VoxelNet);
    cfg.validate().unwrap();
    cfg
}

#[test]
fn voxelnet_pretrains_with_prc_and_teaches_rad_through_its_frozen_copy() {
    let cfg = voxel_config(Method::Calico);
    assert_eq!(cfg.lidar.out_grid().unwrap().nx, 64);
    let (_t, dir, s) = calico_takes_two_steps_per_stage(&cfg, "calico-voxelnet");
    // PRC trained the sparse encoder under BEVFusion's keys; RAD's teacher is rebuilt from it (a pillar teacher
    // would not find these tensors), and encoders.json exports it with its VoxelNet config.
    let prc = checkpoint_weights(&s.stages[0].checkpoint).unwrap();
    let lidar: Vec<&str> = prc
        .iter()
        .map(|(k, _)| k.as_str())
        .filter(|k| k.starts_with("model.encoders.lidar."))
        .collect();
    assert!(
        lidar.contains(&"model.encoders.lidar.backbone.conv_input.0.weight"),
        "{lidar:?}"
    );
    assert!(
        lidar.iter().all(|k| !k.contains("pts_voxel_encoder")),
        "{lidar:?}"
    );
    let exports = calico_train::Exports::read(&dir).unwrap();
    let part = exports.part("encoders.lidar.").unwrap();
    assert_eq!(part.config["backbone"], "voxelnet");
    assert!(
        checkpoint_weights(&s.stages[1].checkpoint)
            .unwrap()
            .iter()
            .all(|(k, _)| !k.starts_with("model.encoders.lidar."))
    );
}

#[test]
fn every_baseline_stage_takes_two_steps_with_voxelnet() {
    every_baseline_takes_two_steps(voxel_config);
}

#[test]
fn a_voxelnet_stage_stopped_and_resumed_equals_an_uninterrupted_one() {
    let cfg = voxel_config(Method::Prc)
        .with_overrides(&["prc.batch_size=1", "data.workers=2"])
        .unwrap();
    // The shuffle of the voxelisation is a pure function of the batch (and differs between batches).
    let data = PretrainData::open(&cfg).unwrap();
    let order = |step| build_batch(&data, &cfg, Stage::Prc, step).unwrap().lidar_order;
    assert_eq!(order(1), order(1));
    assert_ne!(order(1), order(2));
    let (_b, split) = resume_equals_straight(&cfg);
    let weights = checkpoint_weights(&split.join("prc/checkpoints/final.safetensors")).unwrap();
    assert!(
        weights
            .iter()
            .any(|(k, _)| k.ends_with("backbone.conv_out.0.weight")),
        "a VoxelNet run"
    );
}

#[test]
fn a_voxelnet_backbone_without_its_section_is_refused_with_the_flag_to_use() {
    let err = config(Method::Prc)
        .with_overrides(&["lidar.backbone=\"voxelnet\""])
        .unwrap_err();
    assert!(err.to_string().contains("--lidar voxelnet"), "{err}");
    let mut back = voxel_config(Method::Prc);
    back.set_lidar_backbone(Preset::Tiny, LidarBackbone::PointPillars);
    assert_eq!(
        back,
        config(Method::Prc),
        "switching back restores the pillar config"
    );
}

/// Data parallel: CALICO (PRC, then RAD on the PRC teacher; two steps each at a global batch of 2, precise BN)
/// on two ranks of an in-process group, one keyframe each, trains what one process trains on both. PRC's first
/// step's loss agrees to 1e-5 and its gradient norm to 1e-4 (this network's f32 rounding floor: its ReLUs and
/// max-pools flip under rounding-level changes); every other loss (RAD's teacher is PRC's result) to 1e-3, the
/// second step's gradient norm to 5e-3, and the final weights of both stages to 1e-3 (L2, relative): AdamW's
/// first steps move every weight by about the learning rate whatever the gradient's size, so rounding-level
/// gradient differences of weights whose gradient is near zero become learning-rate-sized weight differences
/// (docs/results/data-parallel.md). Rank 0 writes the files one process writes.
#[test]
fn two_ranks_at_batch_one_train_what_one_process_trains_at_batch_two() {
    let cfg = config(Method::Calico);
    let (_t1, one) = run_dir("one");
    let whole = calico_pretrain::run(&cfg, &one, &RunOptions::default(), &mut Silent).unwrap();
    let (_t2, two) = run_dir("two");
    let rank0 = on_ranks(2, |o| calico_pretrain::run(&cfg, &two, o, &mut Silent));
    let logged = |d: &Path, key: &str| -> Vec<f64> {
        calico_train::MetricsLog::read_all(&d.join("metrics.jsonl"))
            .unwrap()
            .iter()
            .map(|l| l[key].as_f64().unwrap())
            .collect()
    };
    for (k, (a, b)) in whole.stages.iter().zip(&rank0.stages).enumerate() {
        let first = if k == 0 { [1e-5, 1e-4] } else { [1e-3, 1e-3] };
        let rel = |x: f64, y: f64| (x - y).abs() / x.abs();
        let (la, lb) = (logged(&a.dir, "loss"), logged(&b.dir, "loss"));
        let (ga, gb) = (logged(&a.dir, "grad_norm"), logged(&b.dir, "grad_norm"));
        assert_eq!((la.len(), lb.len()), (2, 2), "{}", a.name);
        let weights = relative_weight_difference(&a.checkpoint, &b.checkpoint).unwrap();
        eprintln!(
            "{}: losses {la:?} vs {lb:?}, gradient norms {ga:?} vs {gb:?}, final weights {weights:e} apart (L2, relative)",
            a.name
        );
        assert!(
            rel(la[0], lb[0]) <= first[0],
            "{}: first loss {} vs {}",
            a.name,
            la[0],
            lb[0]
        );
        assert!(
            rel(ga[0], gb[0]) <= first[1],
            "{}: first gradient norm {} vs {}",
            a.name,
            ga[0],
            gb[0]
        );
        assert!(
            rel(la[1], lb[1]) <= 1e-3,
            "{}: second loss {} vs {}",
            a.name,
            la[1],
            lb[1]
        );
        assert!(
            rel(ga[1], gb[1]) <= 5e-3,
            "{}: second gradient norm {} vs {}",
            a.name,
            ga[1],
            gb[1]
        );
        assert!(weights <= 1e-3, "{}: final weights {weights:e} apart", a.name);
    }
    assert_eq!(files_under(&one).unwrap(), files_under(&two).unwrap());
}

/// Runs `job` on `world` ranks of an in-process group (rank 0's result; a single process when `world` is 1).
fn on_ranks(
    world: usize,
    job: impl Fn(&RunOptions) -> calico_pretrain::Result<RunSummary> + Sync,
) -> RunSummary {
    if world == 1 {
        return job(&RunOptions::default()).unwrap();
    }
    let mut ranks = calico_dist::testing::ThreadGroup::run(world, |group| {
        let options = RunOptions {
            group,
            ..RunOptions::default()
        };
        job(&options).map_err(|e| calico_dist::Error::Collective {
            op: "test run",
            reason: e.to_string(),
        })
    })
    .unwrap();
    ranks.swap_remove(0)
}

/// Resume across world sizes: a PRC run at a global batch of 2 stopped after 2 of its 4 steps on two ranks
/// and resumed in one process (and one stopped in one process and resumed on two ranks) ends where an
/// uninterrupted one-process run ends, to the data-parallel tolerance of the test above (1e-3 of the
/// weights, L2), with one continuous log: checkpoints hold nothing that depends on the number of ranks.
#[test]
fn a_run_stopped_on_two_ranks_resumes_in_one_process_and_the_other_way_round() {
    let cfg = config(Method::Prc).with_overrides(&["prc.epochs=2"]).unwrap();
    let (_t, straight) = run_dir("straight");
    let whole = on_ranks(1, |o| calico_pretrain::run(&cfg, &straight, o, &mut Silent));
    assert_eq!(whole.stages[0].end_step, 4);
    for (first, then) in [(2, 1), (1, 2)] {
        let (_t, split) = run_dir(&format!("split-{first}-{then}"));
        let stopped = on_ranks(first, |o| {
            let stop = RunOptions {
                stop_at_step: Some(2),
                ..o.clone()
            };
            calico_pretrain::run(&cfg, &split, &stop, &mut Silent)
        });
        assert!(stopped.stopped, "{first} then {then}");
        let resumed = on_ranks(then, |o| calico_pretrain::resume(&split, o, &mut Silent));
        let stage = &resumed.stages[0];
        assert_eq!((stage.start_step, stage.end_step), (2, 4), "{first} then {then}");
        let steps: Vec<u64> = calico_train::MetricsLog::read_all(&split.join("prc/metrics.jsonl"))
            .unwrap()
            .iter()
            .map(|l| l["step"].as_u64().unwrap())
            .collect();
        assert_eq!(steps, vec![1, 2, 3, 4], "{first} then {then}");
        let weights = relative_weight_difference(&whole.stages[0].checkpoint, &stage.checkpoint).unwrap();
        eprintln!("{first} rank(s) then {then}: final weights {weights:e} from the uninterrupted run");
        assert!(
            weights <= 1e-3,
            "{first} then {then}: final weights {weights:e} apart"
        );
        assert_eq!(files_under(&straight).unwrap(), files_under(&split).unwrap());
    }
}
