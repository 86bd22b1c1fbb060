//! Overfit test: the tiny LiDAR-only detector (TransFusion head) on one synthetic frame drives its
//! total loss down at least 10× within a bounded number of AdamW steps, and its decoded detections
//! then contain every box of the frame (right class, centre within 0.5 m, width and length within
//! 25 %, among the top 7 for 5 boxes).
//!
//! The frame is made here (ground plane + 5 box-shaped point clusters, see `lidar_common`). To keep
//! the test well under a minute on two cores the tiny preset's range is shrunk to ±25.6 m (64×64
//! cells of 0.8 m); every layer and size is otherwise the tiny preset's.

mod lidar_common;

use calico_models::heads::{Detection, GtBox};
use calico_models::model::{BevFusion, BevFusionInput, BevFusionTargets, seeded_var_builder};
use candle_core::DType;
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use lidar_common::{cpu, synthetic_frame, tiny_lidar_small};

/// Every ground-truth box has a detection of its class among the `top` best-scored ones whose
/// centre is within `tol_m` of the box centre and whose width and length are within 25 %.
fn all_boxes_found(dets: &[Detection], gts: &[GtBox], top: usize, tol_m: f32) -> bool {
    gts.iter().all(|g| {
        dets.iter().take(top).any(|d| {
            let size_ok = (0..2).all(|k| (d.bbox.size_wlh_m[k] / g.bbox.size_wlh_m[k]).ln().abs() < 0.25);
            d.label == g.label && (d.bbox.center.xy() - g.bbox.center.xy()).norm() < tol_m && size_ok
        })
    })
}

#[test]
fn tiny_detector_overfits_one_frame() {
    let cfg = tiny_lidar_small(2, 25.6);
    let vm = VarMap::new();
    let model = BevFusion::new(&cfg, seeded_var_builder(&vm, 11, DType::F32, &cpu())).unwrap();
    let (points, gts) = synthetic_frame(21, 25.6);
    let batch = [points.as_slice()];
    let gt = [gts.clone()];
    let input = BevFusionInput {
        points: Some(calico_models::lidar::LidarPoints::as_given(&batch)),
        images: None,
        camera_geometry: None,
    };
    let targets = BevFusionTargets {
        boxes: Some(&gt),
        map: None,
    };
    let params = ParamsAdamW {
        lr: 2e-3,
        weight_decay: 1e-4,
        ..Default::default()
    };
    let mut opt = AdamW::new(vm.all_vars(), params).unwrap();
    let max_steps = 120;
    let mut first = None;
    let mut last = f32::INFINITY;
    let start = std::time::Instant::now();
    for step in 0..max_steps {
        let out = model.forward_t(&input, &cpu(), true).unwrap();
        let loss = model.loss(&out, &targets).unwrap().total;
        let v = loss.to_scalar::<f32>().unwrap();
        assert!(v.is_finite(), "step {step}: loss {v}");
        let f = *first.get_or_insert(v);
        last = v;
        // The loss must be 10x down *and* the (training-mode) detections must find every box.
        let found = all_boxes_found(&model.detections(&out, 0.0).unwrap()[0], &gts, gts.len() + 2, 0.5);
        if step % 10 == 0 {
            eprintln!(
                "step {step:3} loss {v:.4} all boxes found: {found} ({:.1} s)",
                start.elapsed().as_secs_f32()
            );
        }
        if v * 10.0 < f && found {
            eprintln!(
                "step {step:3} loss {v:.4} < first/10 = {:.4}, all boxes found, {:.1} s",
                f / 10.0,
                start.elapsed().as_secs_f32()
            );
            return;
        }
        opt.backward_step(&loss).unwrap();
    }
    panic!(
        "loss went from {first:?} to {last} in {max_steps} steps without reaching first/10 with every box found"
    );
}
