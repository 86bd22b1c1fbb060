//! The composed model: fuser and decoder gradients, LiDAR-only and fusion forward/backward with a
//! gradient for every variable, parameter paths, config round trips, safetensors save/load.

mod lidar_common;

use calico_models::config::{BevFusionConfig, DetectionHead, Modality};
use calico_models::decoder::{BevDecoder, nuscenes_decoder};
use calico_models::fuser::{ConvFuser, ConvFuserConfig};
use calico_models::model::{
    BevFusion, BevFusionInput, BevFusionTargets, ObjectOutput, load_weights, save_weights, seeded_var_builder,
};
use candle_core::{DType, Tensor};
use candle_nn::VarMap;
use lidar_common::{
    assert_all_vars_get_grad, cpu, randn_seeded, rig_geometry, synthetic_frame, tiny_lidar_small,
};

#[test]
fn fuser_and_decoder_every_var() {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 1, DType::F32, &cpu());
    let fuser = ConvFuser::new(
        &ConvFuserConfig {
            in_channels: vec![3, 5],
            out_channels: 8,
            init: Default::default(),
        },
        vb.pp("fuser"),
    )
    .unwrap();
    let mut dcfg = nuscenes_decoder();
    dcfg.backbone.in_channels = 8;
    dcfg.backbone.out_channels = vec![4, 8];
    dcfg.backbone.layer_nums = vec![1, 1];
    dcfg.neck.in_channels = vec![4, 8];
    dcfg.neck.out_channels = vec![4, 4];
    let dec = BevDecoder::new(&dcfg, vb.pp("decoder")).unwrap();
    let cam = randn_seeded(&[2, 3, 8, 8], 1);
    let lid = randn_seeded(&[2, 5, 8, 8], 2);
    let y = dec
        .forward_t(&fuser.forward_t(&[&cam, &lid], true).unwrap(), true)
        .unwrap();
    assert_eq!(y.dims(), &[2, 8, 8, 8]);
    assert!(fuser.forward_t(&[&lid, &cam], true).is_err());
    let w = randn_seeded(y.dims(), 3);
    assert_all_vars_get_grad(&vm, &(y * w).unwrap().sum_all().unwrap());
    let keys = vm.data().lock().unwrap().keys().cloned().collect::<Vec<_>>();
    for k in [
        "fuser.0.weight",
        "fuser.1.running_mean",
        "decoder.backbone.blocks.1.3.weight",
        "decoder.neck.deblocks.1.0.weight",
    ] {
        assert!(keys.iter().any(|x| x == k), "missing {k}");
    }
}

fn lidar_model_step(cfg: &BevFusionConfig) {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 2, DType::F32, &cpu());
    let model = BevFusion::new(cfg, vb).unwrap();
    let (pts, gts) = synthetic_frame(5, 12.8);
    let (pts2, gts2) = synthetic_frame(6, 12.8);
    let batch = [pts.as_slice(), pts2.as_slice()];
    let input = BevFusionInput {
        points: Some(calico_models::lidar::LidarPoints::as_given(&batch)),
        images: None,
        camera_geometry: None,
    };
    let out = model.forward_t(&input, &cpu(), true).unwrap();
    let g = model.head_grid();
    assert_eq!((g.nx, g.ny), (32, 32));
    assert_eq!(out.lidar_bev.as_ref().unwrap().dims(), &[2, 96, 32, 32]);
    let gt = [gts, gts2];
    let losses = model
        .loss(
            &out,
            &BevFusionTargets {
                boxes: Some(&gt),
                map: None,
            },
        )
        .unwrap();
    assert!(losses.total.to_scalar::<f32>().unwrap().is_finite());
    assert_all_vars_get_grad(&vm, &losses.total);
    assert!(!model.detections(&out, 0.0).unwrap()[0].is_empty());
}

#[test]
fn tiny_lidar_transfusion_every_var() {
    lidar_model_step(&tiny_lidar_small(2, 12.8));
}

#[test]
fn tiny_lidar_centerpoint_every_var() {
    let mut cfg = BevFusionConfig::tiny_lidar_centerpoint(2);
    cfg.lidar = tiny_lidar_small(2, 12.8).lidar;
    lidar_model_step(&cfg);
}

#[test]
fn tiny_fusion_with_map_head_every_var() {
    let cfg = BevFusionConfig::tiny(2);
    assert_eq!(cfg.modality, Modality::Fusion);
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 3, DType::F32, &cpu());
    let model = BevFusion::new(&cfg, vb).unwrap();
    let [h, w] = cfg.camera.as_ref().unwrap().vtransform.image_size_hw_px;
    let images = randn_seeded(&[1, 2, 3, h, w], 4);
    let geom = rig_geometry(1, 2, h, w);
    let (pts, gts) = synthetic_frame(8, 30.0);
    let batch = [pts.as_slice()];
    let input = BevFusionInput {
        points: Some(calico_models::lidar::LidarPoints::as_given(&batch)),
        images: Some(&images),
        camera_geometry: Some(&geom),
    };
    let out = model.forward_t(&input, &cpu(), true).unwrap();
    assert_eq!(out.camera_bev.as_ref().unwrap().dims(), &[1, 16, 128, 128]);
    let map = out.map.as_ref().unwrap();
    assert_eq!(map.dims(), &[1, 6, 100, 100]);
    let mask: Vec<f32> = (0..map.elem_count())
        .map(|i| ((i / 100) % 3 == 0) as u8 as f32)
        .collect();
    let map_t = Tensor::from_vec(mask, map.shape(), &cpu()).unwrap();
    let gt = [gts];
    let losses = model
        .loss(
            &out,
            &BevFusionTargets {
                boxes: Some(&gt),
                map: Some(&map_t),
            },
        )
        .unwrap();
    assert!(losses.object.is_some() && losses.map.is_some());
    assert_all_vars_get_grad(&vm, &losses.total);
    let keys = vm.data().lock().unwrap().keys().cloned().collect::<Vec<_>>();
    for prefix in [
        "encoders.camera.backbone.",
        "encoders.lidar.backbone.",
        "fuser.",
        "decoder.",
        "heads.object.",
        "heads.map.",
    ] {
        assert!(
            keys.iter().any(|k| k.starts_with(prefix)),
            "no key under {prefix}"
        );
    }
}

#[test]
fn nuscenes_presets_are_consistent() {
    for cfg in [
        BevFusionConfig::nuscenes(),
        BevFusionConfig::nuscenes_lidar(),
        BevFusionConfig::tiny(10),
    ] {
        cfg.validate().unwrap();
        let json = serde_json::to_string(&cfg).unwrap();
        assert_eq!(serde_json::from_str::<BevFusionConfig>(&json).unwrap(), cfg);
    }
    let n = BevFusionConfig::nuscenes();
    assert_eq!(n.fuser.as_ref().unwrap().in_channels, vec![80, 384]);
    match &n.heads.object {
        Some(DetectionHead::TransFusion(t)) => {
            assert_eq!(
                (t.in_channels, t.hidden_channels, t.num_proposals, t.num_heads),
                (512, 128, 200, 8)
            );
        }
        other => panic!("unexpected head {other:?}"),
    }
    // Unknown fields and inconsistent modality are rejected.
    let json = serde_json::to_string(&BevFusionConfig::tiny_lidar(2)).unwrap();
    assert!(serde_json::from_str::<BevFusionConfig>(&json.replacen("\"heads\"", "\"head\"", 1)).is_err());
    let mut bad = BevFusionConfig::tiny_lidar(2);
    bad.modality = Modality::Fusion;
    assert!(bad.validate().is_err());
}

#[test]
fn safetensors_round_trip() {
    let cfg = tiny_lidar_small(2, 6.4);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.safetensors");
    let (pts, _) = synthetic_frame(9, 6.4);
    let batch = [pts.as_slice()];
    let input = BevFusionInput {
        points: Some(calico_models::lidar::LidarPoints::as_given(&batch)),
        images: None,
        camera_geometry: None,
    };
    let vm_a = VarMap::new();
    let a = BevFusion::new(&cfg, seeded_var_builder(&vm_a, 1, DType::F32, &cpu())).unwrap();
    // One training-mode pass changes the BN running statistics, which must round-trip too.
    a.forward_t(&input, &cpu(), true).unwrap();
    save_weights(&vm_a, &path).unwrap();
    assert!(!dir.path().join("tiny.safetensors.tmp").exists());
    let mut vm_b = VarMap::new();
    let b = BevFusion::new(&cfg, seeded_var_builder(&vm_b, 2, DType::F32, &cpu())).unwrap();
    let bev = |m: &BevFusion| {
        m.forward_t(&input, &cpu(), false)
            .unwrap()
            .bev
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_ne!(bev(&a), bev(&b));
    load_weights(&mut vm_b, &path).unwrap();
    assert_eq!(bev(&a), bev(&b));
    let (da, db) = (vm_a.data().lock().unwrap(), vm_b.data().lock().unwrap());
    assert_eq!(da.len(), db.len());
    for (k, v) in da.iter() {
        let x = v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let y = db[k].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(x, y, "{k}");
    }
    drop((da, db));
    let ObjectOutput::TransFusion(_) = a.forward_t(&input, &cpu(), false).unwrap().object.unwrap() else {
        panic!("tiny_lidar has a TransFusion head")
    };
    assert!(load_weights(&mut vm_b, &dir.path().join("missing.safetensors")).is_err());
}

#[test]
fn seeded_init_is_deterministic() {
    let cfg = tiny_lidar_small(2, 6.4);
    let values = |seed| {
        let vm = VarMap::new();
        BevFusion::new(&cfg, seeded_var_builder(&vm, seed, DType::F32, &cpu())).unwrap();
        let d = vm.data().lock().unwrap();
        let mut names: Vec<_> = d.keys().cloned().collect();
        names.sort();
        names
            .iter()
            .flat_map(|n| d[n].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect::<Vec<_>>()
    };
    assert_eq!(values(4), values(4));
    assert_ne!(values(4), values(5));
}
