//! Hungarian matching of TransFusion queries to ground truth (mmdet3d `HungarianAssigner3D`):
//! cost = `cls_weight · focal cost + bev_l1_weight · L1(normalised BEV centres) − iou_weight · IoU3D`.

use calico_geometry::iou_3d;

use super::BoxCoder;
use super::box_coder::{CODE_SIZE, GtBox};
use super::hungarian::linear_sum_assignment;
use super::transfusion::TransFusionConfig;
use crate::{Error, Result};

/// mmdet3d `FocalLossCost` for a predicted probability (α 0.25, γ 2, eps 1e-12).
fn focal_cost(p: f32, alpha: f32, gamma: f32) -> f32 {
    let eps = 1e-12f32;
    let neg = -(1.0 - p + eps).ln() * (1.0 - alpha) * p.powf(gamma);
    let pos = -(p + eps).ln() * alpha * (1.0 - p).powf(gamma);
    pos - neg
}

/// Assigns each ground-truth box to one query; returns the gt index of every query (`None` =
/// background). `codes` is `(n, 10)`, `cls_probs` is `(n, num_classes)` (sigmoid), both detached.
pub(crate) fn assign(
    coder: &BoxCoder,
    cfg: &TransFusionConfig,
    codes: &[Vec<f32>],
    cls_probs: &[Vec<f32>],
    gts: &[GtBox],
) -> Result<Vec<Option<usize>>> {
    let n = codes.len();
    let g = gts.len();
    if g == 0 || n == 0 {
        return Ok(vec![None; n]);
    }
    let g_range = &coder.grid;
    let span = [
        g_range.x_range_m[1] - g_range.x_range_m[0],
        g_range.y_range_m[1] - g_range.y_range_m[0],
    ];
    let mut boxes = Vec::with_capacity(n);
    for code in codes {
        let c: [f32; CODE_SIZE] = code.as_slice().try_into().map_err(|_| {
            Error::InvalidArgument(format!("transfusion assign: code of length {}", code.len()))
        })?;
        boxes.push(coder.decode(&c));
    }
    let a = &cfg.assigner;
    let mut cost = vec![0f32; n * g];
    for (q, pb) in boxes.iter().enumerate() {
        for (j, gt) in gts.iter().enumerate() {
            let p = *cls_probs[q].get(gt.label).ok_or_else(|| {
                Error::InvalidArgument(format!("transfusion assign: label {} out of range", gt.label))
            })?;
            let cls = focal_cost(p, cfg.loss.focal_alpha, cfg.loss.focal_gamma);
            let l1 = ((pb.center.x - gt.bbox.center.x) / span[0]).abs()
                + ((pb.center.y - gt.bbox.center.y) / span[1]).abs();
            let iou = iou_3d(pb, &gt.bbox);
            let c = a.cls_weight * cls + a.bev_l1_weight * l1
                - a.iou_weight * if iou.is_finite() { iou } else { 0.0 };
            cost[q * g + j] = if c.is_finite() { c } else { 1e6 };
        }
    }
    linear_sum_assignment(&cost, n, g)
}
