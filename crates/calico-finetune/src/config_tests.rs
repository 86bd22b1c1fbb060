//! Unit tests of `config.rs` (kept apart to hold that file under the size limit).

use super::*;
use calico_train::RunConfig as _;

#[test]
fn config_round_trips_and_refuses_unknown_keys() {
    for (task, m) in [
        (Task::Detection, Modality::Lidar),
        (Task::Segmentation, Modality::Fusion),
        (Task::Detection, Modality::Fusion),
    ] {
        let cfg = FinetuneConfig::preset(Preset::Tiny, task, m).unwrap();
        let text = cfg.to_toml().unwrap();
        assert_eq!(
            FinetuneConfig::from_toml_str(&text, Path::new("c.toml")).unwrap(),
            cfg
        );
        let err = FinetuneConfig::from_toml_str(&format!("{text}\nepochz = 3\n"), Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("epochz"), "{err}");
    }
    let n = FinetuneConfig::preset(Preset::Nuscenes, Task::Detection, Modality::Fusion).unwrap();
    assert_eq!((n.train.optim.lr, n.train.epochs, n.data.sweeps), (2e-4, 6, 10));
    let text = n.to_toml().unwrap();
    assert_eq!(
        FinetuneConfig::from_toml_str(&text, Path::new("n.toml")).unwrap(),
        n
    );
}

#[test]
fn overrides_and_names() {
    let cfg = FinetuneConfig::tiny()
        .with_overrides(&["fraction=0.05", "train.epochs=3", "task=\"seg\"", "seed=4"])
        .unwrap_err();
    // task=seg without a map head is refused by validate.
    assert!(cfg.to_string().contains("map"), "{cfg}");
    let cfg = FinetuneConfig::tiny()
        .with_overrides(&[
            "fraction=0.05",
            "train.epochs=3",
            "seed=4",
            "init=\"runs/pretrain-prc-0\"",
        ])
        .unwrap();
    assert_eq!((cfg.fraction, cfg.train.epochs, cfg.seed), (0.05, 3, 4));
    assert_eq!(cfg.run_name(), "finetune-det-lidar-pretrain-prc-0-f0.05-s4");
    assert!(
        FinetuneConfig::tiny()
            .with_overrides(&["train.epochz=3"])
            .is_err()
    );
    assert!(FinetuneConfig::tiny().with_overrides(&["fraction=0"]).is_err());
    // The encoders' learning-rate factor: 1 by default and for configs written before it existed.
    assert_eq!(FinetuneConfig::tiny().train.encoder_lr_scale, 1.0);
    let text = FinetuneConfig::tiny()
        .to_toml()
        .unwrap()
        .replace("encoder_lr_scale = 1.0\n", "");
    assert!(!text.contains("encoder_lr_scale"));
    let old = FinetuneConfig::from_toml_str(&text, Path::new("old.toml")).unwrap();
    assert_eq!(old.train.encoder_lr_scale, 1.0);
    let low = FinetuneConfig::tiny()
        .with_overrides(&["train.encoder_lr_scale=0.1"])
        .unwrap();
    assert_eq!(low.train.encoder_lr_scale, 0.1);
    assert!(
        FinetuneConfig::tiny()
            .with_overrides(&["train.encoder_lr_scale=-1.0"])
            .is_err()
    );
    assert_eq!("segmentation".parse::<Task>().unwrap(), Task::Segmentation);
    assert!("cls".parse::<Task>().is_err());
    assert_eq!(parse_modality("fusion").unwrap(), Modality::Fusion);
}

fn tasks_of(cfg: &FinetuneConfig) -> Vec<Vec<usize>> {
    match cfg.model.heads.object.as_ref() {
        Some(DetectionHead::CenterPoint(c)) => c.tasks.clone(),
        other => panic!("not CenterPoint: {other:?}"),
    }
}

#[test]
fn detection_head_switches_keep_channels_classes_and_survive_task_changes() {
    let all: Vec<usize> = (0..10).collect();
    for m in [Modality::Lidar, Modality::Fusion, Modality::Camera] {
        let mut cfg = FinetuneConfig::preset(Preset::Tiny, Task::Detection, m).unwrap();
        assert_eq!(cfg.detection_head(), Some(TINY_DETECTION_HEAD));
        assert_eq!(tasks_of(&cfg), vec![all.clone()]);
        let c = cfg.model.heads.object.as_ref().map(DetectionHead::in_channels);
        assert_eq!(c, Some(head_in_channels(&cfg.model)));
        cfg.set_detection_head(Preset::Tiny, DetectionHeadKind::TransFusion);
        let Some(DetectionHead::TransFusion(t)) = cfg.model.heads.object.as_ref() else {
            panic!("not TransFusion");
        };
        assert_eq!(
            (t.in_channels, t.num_classes, t.num_proposals),
            (c.unwrap_or(0), 10, 32)
        );
        cfg.model.validate().unwrap();
        // A rebuild for another modality keeps the chosen kind; segmentation has no detection head.
        cfg.set_task_modality(Preset::Tiny, Task::Detection, Modality::Fusion)
            .unwrap();
        assert_eq!(cfg.detection_head(), Some(DetectionHeadKind::TransFusion));
        cfg.set_task_modality(Preset::Tiny, Task::Segmentation, m)
            .unwrap();
        assert_eq!(cfg.detection_head(), None);
        cfg.set_detection_head(Preset::Tiny, DetectionHeadKind::TransFusion);
        assert_eq!(cfg.detection_head(), None);
    }
    // Waymo's three classes: one group over them; the nuScenes preset's CenterPoint has BEVFusion's six groups.
    let w = FinetuneConfig::tiny().for_dataset(DatasetKind::Waymo);
    assert_eq!(tasks_of(&w), vec![vec![0, 1, 2]]);
    let mut n = FinetuneConfig::preset(Preset::Nuscenes, Task::Detection, Modality::Lidar).unwrap();
    assert_eq!(n.detection_head(), Some(DetectionHeadKind::TransFusion));
    n.set_detection_head(Preset::Nuscenes, DetectionHeadKind::CenterPoint);
    assert_eq!(tasks_of(&n).len(), 6);
    assert_eq!(
        "centerpoint".parse::<DetectionHeadKind>().unwrap(),
        DetectionHeadKind::CenterPoint
    );
    assert!("fcos".parse::<DetectionHeadKind>().is_err());
}

#[test]
fn tiny_fusion_starts_with_the_pass_through_fuser_and_old_configs_stay_random() {
    let cfg = FinetuneConfig::preset(Preset::Tiny, Task::Detection, Modality::Fusion).unwrap();
    assert_eq!(cfg.model.fuser.as_ref().map(|f| f.init), Some(TINY_FUSER_INIT));
    let text = cfg.to_toml().unwrap();
    assert!(text.contains("init = \"pass-through\""), "{text}");
    let old = text.replace("init = \"pass-through\"\n", "");
    let back = FinetuneConfig::from_toml_str(&old, Path::new("old.toml")).unwrap();
    assert_eq!(back.model.fuser.map(|f| f.init), Some(FuserInit::Random));
    let n = FinetuneConfig::preset(Preset::Nuscenes, Task::Detection, Modality::Fusion).unwrap();
    assert_eq!(n.model.fuser.map(|f| f.init), Some(FuserInit::Random));
}
