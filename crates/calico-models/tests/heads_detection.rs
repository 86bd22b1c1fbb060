//! TransFusion and CenterPoint heads: shapes, every variable gets a gradient, targets, decoding.

mod lidar_common;

use calico_geometry::Box3d;
use calico_models::heads::{
    BevSegmentationHead, BoxCoder, CenterPointConfig, CenterPointHead, GtBox, SegmentationHeadConfig,
    TransFusionConfig, TransFusionHead,
};
use calico_models::lidar::OutGrid;
use calico_models::model::seeded_var_builder;
use candle_core::{DType, Tensor};
use candle_nn::VarMap;
use lidar_common::{assert_all_vars_get_grad, cpu, randn_seeded};
use nalgebra::Point3;

fn grid() -> OutGrid {
    OutGrid {
        x_range_m: [-8.0, 8.0],
        y_range_m: [-8.0, 8.0],
        cell_m: 1.0,
        nx: 16,
        ny: 16,
    }
}

fn gts() -> Vec<Vec<GtBox>> {
    let car = Box3d::new(Point3::new(2.3, -3.1, -1.0), [1.9, 4.5, 1.6], 0.4).with_velocity([1.0, 0.5]);
    let ped = Box3d::new(Point3::new(-4.2, 5.5, -0.9), [0.7, 0.8, 1.7], -1.0);
    vec![
        vec![GtBox { bbox: car, label: 0 }, GtBox { bbox: ped, label: 2 }],
        vec![GtBox { bbox: car, label: 1 }],
    ]
}

fn tiny_transfusion() -> TransFusionConfig {
    TransFusionConfig {
        num_proposals: 12,
        dropout: 0.1,
        ..TransFusionConfig::tiny(8, 3)
    }
}

#[test]
fn transfusion_forward_backward_every_var() {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 1, DType::F32, &cpu());
    let head = TransFusionHead::new(&tiny_transfusion(), grid(), vb.pp("heads").pp("object")).unwrap();
    let x = randn_seeded(&[2, 8, 16, 16], 1);
    let out = head.forward_t(&x, true).unwrap();
    assert_eq!(out.dense_heatmap.dims(), &[2, 3, 16, 16]);
    assert_eq!(out.box_code.dims(), &[2, 12, 10]);
    assert_eq!(out.cls_logits.dims(), &[2, 12, 3]);
    assert_eq!(out.query_cells[0].len(), 12);
    let losses = head.loss(&out, &gts()).unwrap();
    assert_eq!(losses.num_pos, 3);
    for l in [&losses.heatmap, &losses.cls, &losses.bbox] {
        let v = l.to_scalar::<f32>().unwrap();
        assert!(v.is_finite() && v > 0.0, "{v}");
    }
    assert_all_vars_get_grad(&vm, &losses.total);
    let keys = vm.data().lock().unwrap().keys().cloned().collect::<Vec<_>>();
    for k in [
        "heads.object.shared_conv.weight",
        "heads.object.heatmap_head.0.conv.weight",
        "heads.object.heatmap_head.1.bias",
        "heads.object.class_encoding.weight",
        "heads.object.decoder.0.self_attn.in_proj_weight",
        "heads.object.decoder.0.multihead_attn.out_proj.weight",
        "heads.object.decoder.0.norm3.weight",
        "heads.object.decoder.0.cross_posembed.position_embedding_head.3.weight",
        "heads.object.prediction_heads.0.center.0.conv.weight",
        "heads.object.prediction_heads.0.heatmap.1.bias",
    ] {
        assert!(keys.iter().any(|x| x == k), "missing {k}");
    }
}

#[test]
fn transfusion_queries_follow_heatmap_and_decode() {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 2, DType::F32, &cpu());
    let cfg = TransFusionConfig {
        num_proposals: 4,
        ..TransFusionConfig::tiny(8, 3)
    };
    let head = TransFusionHead::new(&cfg, grid(), vb).unwrap();
    let x = randn_seeded(&[1, 8, 16, 16], 2);
    let out = head.forward_t(&x, false).unwrap();
    // Queries are the top local maxima of the dense heatmap, sorted by score.
    let hm = candle_nn::ops::sigmoid(&out.dense_heatmap)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let s = &out.query_scores[0];
    assert!(s.windows(2).all(|w| w[0] >= w[1]));
    for (q, &cell) in out.query_cells[0].iter().enumerate() {
        assert_eq!(hm[out.query_labels[0][q] * 256 + cell], s[q]);
    }
    let best = hm.iter().cloned().fold(f32::MIN, f32::max);
    assert_eq!(s[0], best);
    let dets = head.decode(&out, 0.0).unwrap();
    assert_eq!(dets[0].len(), 4);
    assert!(
        dets[0]
            .iter()
            .all(|d| d.score <= 1.0 && d.bbox.size_wlh_m.iter().all(|&v| v > 0.0))
    );
}

#[test]
fn centerpoint_forward_backward_every_var() {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 3, DType::F32, &cpu());
    let cfg = CenterPointConfig {
        tasks: vec![vec![0], vec![1, 2]],
        share_conv_channels: 8,
        head_conv: 8,
        ..CenterPointConfig::nuscenes(8)
    };
    let head = CenterPointHead::new(&cfg, grid(), vb.pp("heads").pp("object")).unwrap();
    let x = randn_seeded(&[2, 8, 16, 16], 3);
    let outs = head.forward_t(&x, true).unwrap();
    assert_eq!(outs.len(), 2);
    assert_eq!(outs[1].heatmap.dims(), &[2, 2, 16, 16]);
    assert_eq!(outs[0].regression.dims(), &[2, 10, 16, 16]);
    let l = head.loss(&outs, &gts()).unwrap();
    assert!(l.heatmap.to_scalar::<f32>().unwrap() > 0.0 && l.bbox.to_scalar::<f32>().unwrap() > 0.0);
    assert_all_vars_get_grad(&vm, &l.total);
    let keys = vm.data().lock().unwrap().keys().cloned().collect::<Vec<_>>();
    for k in [
        "heads.object.shared_conv.conv.weight",
        "heads.object.task_heads.1.heatmap.1.bias",
        "heads.object.task_heads.0.vel.0.bn.weight",
    ] {
        assert!(keys.iter().any(|x| x == k), "missing {k}");
    }
    let dets = head.decode(&outs, 0.0, 5).unwrap();
    assert_eq!(dets.len(), 2);
    assert_eq!(dets[0].len(), 10); // 5 per task, 2 tasks
}

#[test]
fn segmentation_forward_backward_every_var() {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 4, DType::F32, &cpu());
    let out_grid = OutGrid {
        x_range_m: [-7.0, 7.0],
        y_range_m: [-7.0, 7.0],
        cell_m: 0.5,
        nx: 28,
        ny: 28,
    };
    let cfg = SegmentationHeadConfig {
        output_grid: out_grid,
        ..SegmentationHeadConfig::nuscenes(8)
    };
    let head = BevSegmentationHead::new(&cfg, grid(), vb.pp("heads").pp("map")).unwrap();
    let x = randn_seeded(&[2, 8, 16, 16], 4);
    let logits = head.forward_t(&x, true).unwrap();
    assert_eq!(logits.dims(), &[2, 6, 28, 28]);
    let mask: Vec<f32> = (0..logits.elem_count())
        .map(|i| ((i * 7919) % 10 < 3) as u8 as f32)
        .collect();
    let target = Tensor::from_vec(mask, logits.shape(), &cpu()).unwrap();
    let (per_class, total) = head.loss(&logits, &target).unwrap();
    assert_eq!(per_class.len(), 6);
    assert_all_vars_get_grad(&vm, &total);
    assert!(
        vm.data()
            .lock()
            .unwrap()
            .contains_key("heads.map.classifier.6.bias")
    );
    // The nuScenes preset resamples to 200×200.
    assert_eq!(SegmentationHeadConfig::nuscenes(512).output_grid.nx, 200);
}

#[test]
fn box_coder_center_is_grid_coordinate() {
    let coder = BoxCoder { grid: grid() };
    let b = Box3d::new(Point3::new(0.25, -7.5, 0.0), [1.0, 2.0, 1.0], 0.0);
    let c = coder.encode(&b);
    assert!((c[0] - 8.25).abs() < 1e-6 && (c[1] - 0.5).abs() < 1e-6);
}
