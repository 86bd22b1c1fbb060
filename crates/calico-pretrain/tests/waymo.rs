//! Pre-training on a tiny synthetic world written as Waymo TFRecords: the region cache keys Waymo frames by
//! context and timestamp, PRC and RAD batches build (five cameras), and a two-step CALICO run trains both stages.

use calico_train::RunConfig as _;
use std::path::Path;

use calico_data::DatasetKind;
use calico_pretrain::{
    Method, PhaseOutcome, PoolCache, PretrainConfig, PretrainData, RunOptions, Silent, Stage, build_batch,
};

/// One segment of 4 frames (sparse TOP laser, 115 x 77 front images).
fn world(dir: &Path) -> std::path::PathBuf {
    let mut sim = calico_sim::SimConfig::tiny();
    sim.scenes = 1;
    sim.keyframes_per_scene = 4;
    sim.lidar.azimuth_steps = 360;
    sim.cameras.image_scale = 0.06;
    let root = dir.join("waymo");
    calico_sim::generate_waymo(&sim, &root, &calico_sim::WaymoOptions::default(), &|_| {}).unwrap();
    root
}

fn small(root: &Path) -> PretrainConfig {
    let mut cfg = PretrainConfig::tiny()
        .for_dataset(DatasetKind::Waymo)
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
        ])
        .unwrap();
    cfg.data.root = root.to_path_buf();
    cfg
}

#[test]
fn waymo_world_pools_builds_batches_and_trains() {
    let dir = tempfile::tempdir().unwrap();
    let root = world(dir.path());
    let cfg = small(&root);
    assert_eq!(cfg.data.format, DatasetKind::Waymo);
    // The format survives the TOML round trip, and a config without `format` is a nuScenes one.
    let text = cfg.to_toml().unwrap();
    assert!(text.contains("format = \"waymo\""));
    let legacy = PretrainConfig::tiny()
        .to_toml()
        .unwrap()
        .replace("format = \"nuscenes\"\n", "");
    assert_eq!(
        PretrainConfig::from_toml_str(&legacy, Path::new("old.toml"))
            .unwrap()
            .data
            .format,
        DatasetKind::NuScenes
    );

    let data = PretrainData::open(&cfg).unwrap();
    assert_eq!(data.len(), 4);
    assert_eq!(data.kind(), DatasetKind::Waymo);
    let report = data.ensure_regions().unwrap();
    assert_eq!((report.computed, report.cached), (4, 0));
    assert_eq!(data.ensure_regions().unwrap().cached, 4);
    // The cache files are the shared layout, keyed `<context>_<timestamp>`.
    let shared = PoolCache::open(&cfg.pool_cache_root(), &cfg.pooling).unwrap();
    assert_eq!(shared.dir(), data.cache().dir());
    let kf = data
        .keyframe(
            0,
            calico_pretrain::RegionIds::Pooled,
            calico_pretrain::CameraImages::Skip,
        )
        .unwrap();
    let files: Vec<String> = std::fs::read_dir(shared.dir())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".i32"))
        .collect();
    assert_eq!(files.len(), 4);
    assert!(
        files.contains(&format!("{}.i32", kf.token)),
        "{files:?} / {}",
        kf.token
    );
    assert_eq!(
        kf.regions.len(),
        kf.points.len(),
        "one frame, no sweeps: every point is a keyframe point"
    );
    let rich = kf.regions.iter().filter(|&&r| r >= 0).count();
    assert!(rich > 100, "semantic-rich points {rich} of {}", kf.points.len());

    let prc = build_batch(&data, &cfg, Stage::Prc, 0).unwrap();
    assert_eq!(prc.scenes.len(), 2);
    for s in &prc.scenes {
        assert_eq!(s.views.len(), 2);
        assert_eq!(s.regions.len(), 64);
        assert!(s.regions.iter().any(|&r| r >= 0));
    }
    assert_eq!(
        build_batch(&data, &cfg, Stage::Prc, 0).unwrap().scenes[0].regions,
        prc.scenes[0].regions
    );
    let rad = build_batch(&data, &cfg, Stage::Rad, 1).unwrap();
    let images = rad.images.unwrap();
    assert_eq!(images.cameras, 5);
    assert_eq!(images.size_hw, [32, 88]);
    assert_eq!(images.pixels.len(), 2 * 5 * 3 * 32 * 88);
    assert!(images.pixels.iter().all(|v| v.is_finite()));

    // Two steps of PRC then two of RAD.
    let run = dir.path().join("run");
    let mut cfg = cfg
        .with_overrides(&["prc.max_steps=2", "rad.max_steps=2"])
        .unwrap();
    cfg.method = Method::Calico;
    let summary = calico_pretrain::run(&cfg, &run, &RunOptions::default(), &mut Silent).unwrap();
    assert_eq!(summary.stages.len(), 2);
    for s in &summary.stages {
        assert_eq!(s.outcome, PhaseOutcome::Finished, "{}", s.name);
        assert!(s.last_loss.is_some_and(f64::is_finite));
        assert!(s.checkpoint.is_file());
    }
}
