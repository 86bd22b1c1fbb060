//! CenterPoint detection head (Yin et al., "Center-based 3D Object Detection and Tracking", CVPR
//! 2021; mmdet3d `dense_heads/centerpoint_head.py`: `CenterHead`, `SeparateHead`).
//!
//! A shared 3×3 conv, then per task group a `SeparateHead` with `reg` (2), `height` (1), `dim` (3),
//! `rot` (2), `vel` (2) and `heatmap` (classes of the group) branches.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::blocks::{ConvModule2d, conv2d_bias_init};
use super::box_coder::{BoxCoder, CODE_SIZE, Detection, GtBox};
use super::losses;
use super::targets::draw_heatmap;
use crate::lidar::OutGrid;
use crate::{Error, Result};

/// CenterPoint head configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CenterPointConfig {
    /// Channels of the BEV input.
    pub in_channels: usize,
    /// Task groups: global class indices handled by each group.
    pub tasks: Vec<Vec<usize>>,
    /// Width of the shared conv (64).
    pub share_conv_channels: usize,
    /// Hidden width of each branch (64).
    pub head_conv: usize,
    /// Per-entry weights of the L1 box loss.
    pub code_weights: [f32; CODE_SIZE],
    /// L1 box loss weight (0.25).
    pub bbox_weight: f32,
    /// Minimum IoU overlap of the Gaussian radius (0.1).
    pub gaussian_overlap: f32,
    /// Minimum Gaussian radius in cells (2).
    pub min_radius: usize,
    /// Objects per sample kept as regression targets (500 in mmdet3d).
    pub max_objs: usize,
}

impl CenterPointConfig {
    /// BEVFusion/mmdet3d nuScenes: 6 task groups over the 10 classes (car, truck, construction
    /// vehicle, bus, trailer, barrier, motorcycle, bicycle, pedestrian, traffic cone).
    pub fn nuscenes(in_channels: usize) -> Self {
        Self {
            in_channels,
            tasks: vec![vec![0], vec![1, 2], vec![3, 4], vec![5], vec![6, 7], vec![8, 9]],
            share_conv_channels: 64,
            head_conv: 64,
            code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2],
            bbox_weight: 0.25,
            gaussian_overlap: 0.1,
            min_radius: 2,
            max_objs: 500,
        }
    }

    /// Small preset: one task group over `num_classes` classes, widths 32.
    pub fn tiny(in_channels: usize, num_classes: usize) -> Self {
        Self {
            tasks: vec![(0..num_classes).collect()],
            share_conv_channels: 32,
            head_conv: 32,
            ..Self::nuscenes(in_channels)
        }
    }
}

/// One `SeparateHead` branch: `ConvModule2d(3×3)` then `Conv2d(3×3, bias)`.
#[derive(Debug, Clone)]
struct Branch {
    hidden: ConvModule2d,
    out: crate::nn::Conv2d,
}

impl Branch {
    fn new(c_in: usize, c_mid: usize, c_out: usize, bias_init: Option<f64>, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            hidden: ConvModule2d::new(c_in, c_mid, 3, vb.pp(0))?,
            out: conv2d_bias_init(c_mid, c_out, 3, bias_init, vb.pp(1))?,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.out.forward(&self.hidden.forward_t(x, train)?)
    }
}

/// Per task group: the dense predictions.
#[derive(Debug, Clone)]
pub struct CenterPointTaskOutput {
    /// Heatmap logits, `(b, classes_in_task, nx, ny)`.
    pub heatmap: Tensor,
    /// `[reg(2), height(1), dim(3), rot(2), vel(2)]` concatenated, `(b, 10, nx, ny)`.
    pub regression: Tensor,
}

/// The CenterPoint losses of one batch.
#[derive(Debug, Clone)]
pub struct CenterPointLosses {
    /// Gaussian focal heatmap loss, summed over tasks.
    pub heatmap: Tensor,
    /// Weighted L1 box loss, summed over tasks.
    pub bbox: Tensor,
    /// Sum of both.
    pub total: Tensor,
}

/// The CenterPoint head (`heads.object`).
#[derive(Debug, Clone)]
pub struct CenterPointHead {
    cfg: CenterPointConfig,
    coder: BoxCoder,
    shared_conv: ConvModule2d,
    tasks: Vec<(Vec<Branch>, Branch)>,
}

const BRANCHES: [(&str, usize); 5] = [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)];

impl CenterPointHead {
    /// Builds the head for a BEV input on `grid` under `vb` (normally `heads.object`).
    pub fn new(cfg: &CenterPointConfig, grid: OutGrid, vb: VarBuilder) -> Result<Self> {
        if cfg.tasks.is_empty() || cfg.tasks.iter().any(|t| t.is_empty()) {
            return Err(Error::InvalidArgument(format!(
                "centerpoint: empty task group in {:?}",
                cfg.tasks
            )));
        }
        let shared_conv =
            ConvModule2d::new(cfg.in_channels, cfg.share_conv_channels, 3, vb.pp("shared_conv"))?;
        let mut tasks = Vec::with_capacity(cfg.tasks.len());
        for (t, classes) in cfg.tasks.iter().enumerate() {
            let vbt = vb.pp("task_heads").pp(t);
            let mut branches = Vec::with_capacity(BRANCHES.len());
            for (name, c) in BRANCHES {
                branches.push(Branch::new(
                    cfg.share_conv_channels,
                    cfg.head_conv,
                    c,
                    None,
                    vbt.pp(name),
                )?);
            }
            let hm = Branch::new(
                cfg.share_conv_channels,
                cfg.head_conv,
                classes.len(),
                Some(-2.19),
                vbt.pp("heatmap"),
            )?;
            tasks.push((branches, hm));
        }
        Ok(Self {
            cfg: cfg.clone(),
            coder: BoxCoder { grid },
            shared_conv,
            tasks,
        })
    }

    /// Runs the head.
    ///
    /// # Shapes
    /// - `x`: `(b, in_channels, nx, ny)`; see [`CenterPointTaskOutput`] per task
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<CenterPointTaskOutput>> {
        let feat = self.shared_conv.forward_t(x, train)?; // (b, share, nx, ny)
        let mut outs = Vec::with_capacity(self.tasks.len());
        for (branches, hm) in &self.tasks {
            let mut reg = Vec::with_capacity(branches.len());
            for br in branches {
                reg.push(br.forward_t(&feat, train)?);
            }
            outs.push(CenterPointTaskOutput {
                heatmap: hm.forward_t(&feat, train)?,
                regression: Tensor::cat(&reg, 1)?,
            });
        }
        Ok(outs)
    }

    /// Regression target of a box at its integer centre cell: `[offset x, offset y, z, ln w, ln l,
    /// ln h, sin, cos, vx, vy]`, or `None` when the centre is off the grid.
    fn target_of(&self, gt: &GtBox) -> Option<(usize, [f32; CODE_SIZE])> {
        let mut code = self.coder.encode(&gt.bbox);
        let (gx, gy) = (code[0], code[1]);
        let (nx, ny) = (self.coder.grid.nx, self.coder.grid.ny);
        if !(gx >= 0.0 && gy >= 0.0 && gx < nx as f32 && gy < ny as f32) {
            return None;
        }
        let (ix, iy) = (gx.floor(), gy.floor());
        code[0] = gx - ix;
        code[1] = gy - iy;
        Some((ix as usize * ny + iy as usize, code))
    }

    /// Losses against ground-truth boxes (global class labels), one list per sample.
    pub fn loss(&self, outs: &[CenterPointTaskOutput], gts: &[Vec<GtBox>]) -> Result<CenterPointLosses> {
        let dev = outs
            .first()
            .map(|o| o.heatmap.device().clone())
            .ok_or_else(|| Error::InvalidArgument("centerpoint loss: no task outputs".into()))?;
        let (nx, ny) = (self.coder.grid.nx, self.coder.grid.ny);
        let mut heatmap = Tensor::zeros((), candle_core::DType::F32, &dev)?;
        let mut bbox = Tensor::zeros((), candle_core::DType::F32, &dev)?;
        let weights = Tensor::new(&self.cfg.code_weights, &dev)?;
        for (out, classes) in outs.iter().zip(&self.cfg.tasks) {
            let b = out.heatmap.dim(0)?;
            if gts.len() != b {
                return Err(Error::InvalidArgument(format!(
                    "centerpoint loss: {} gt lists for batch {b}",
                    gts.len()
                )));
            }
            let mut hm_all = Vec::with_capacity(b * classes.len() * nx * ny);
            let (mut idx, mut tgt) = (Vec::new(), Vec::new());
            for (bi, sample) in gts.iter().enumerate() {
                // Remap global labels to the task's local indices; drop other tasks' boxes.
                let local: Vec<GtBox> = sample
                    .iter()
                    .filter_map(|g| {
                        classes
                            .iter()
                            .position(|&c| c == g.label)
                            .map(|l| GtBox { label: l, ..*g })
                    })
                    .take(self.cfg.max_objs)
                    .collect();
                hm_all.extend(draw_heatmap(
                    &self.coder,
                    &local,
                    classes.len(),
                    self.cfg.gaussian_overlap,
                    self.cfg.min_radius,
                )?);
                for g in &local {
                    if let Some((cell, code)) = self.target_of(g) {
                        idx.push((bi * nx * ny + cell) as u32);
                        tgt.extend_from_slice(&code);
                    }
                }
            }
            let peaks = hm_all.iter().filter(|&&v| v >= 1.0 - 1e-6).count();
            // Normalised by the global batch's counts under data parallelism
            // ([`calico_dist::sync::global_counts`]).
            let ([peaks_all, targets_all], ranks) =
                calico_dist::sync::global_counts([peaks as f64, idx.len() as f64])?;
            let hm_t = Tensor::from_vec(hm_all, (b, classes.len(), nx, ny), &dev)?;
            let hl = losses::gaussian_focal_loss_sum(&out.heatmap, &hm_t)?;
            heatmap = (heatmap + (hl * (ranks / peaks_all.max(1.0)))?)?;
            if !idx.is_empty() {
                let m = idx.len();
                // (b, 10, nx, ny) → (b·nx·ny, 10): gather the rows at the target cells.
                let pred = out
                    .regression
                    .permute((0, 2, 3, 1))?
                    .reshape((b * nx * ny, CODE_SIZE))?;
                let pred = pred.index_select(&Tensor::from_vec(idx, m, &dev)?, 0)?; // (m, 10)
                let tgt = Tensor::from_vec(tgt, (m, CODE_SIZE), &dev)?;
                let l1 = losses::weighted_l1_sum(&pred, &tgt, &weights.unsqueeze(0)?)?;
                bbox = (bbox + (l1 * (self.cfg.bbox_weight as f64 * ranks / (targets_all + 1e-4)))?)?;
            }
        }
        let total = (&heatmap + &bbox)?;
        Ok(CenterPointLosses { heatmap, bbox, total })
    }

    /// Decodes the top `max_per_task` local maxima of every task with `score ≥ score_threshold`
    /// (no rotated NMS), sorted by score.
    pub fn decode(
        &self,
        outs: &[CenterPointTaskOutput],
        score_threshold: f32,
        max_per_task: usize,
    ) -> Result<Vec<Vec<Detection>>> {
        let (nx, ny) = (self.coder.grid.nx, self.coder.grid.ny);
        let b = outs.first().map(|o| o.heatmap.dim(0)).transpose()?.unwrap_or(0);
        let mut all = vec![Vec::new(); b];
        for (out, classes) in outs.iter().zip(&self.cfg.tasks) {
            let k = classes.len();
            let probs = candle_nn::ops::sigmoid(&out.heatmap.detach())?
                .flatten_all()?
                .to_vec1::<f32>()?;
            let reg = out.regression.detach().flatten_all()?.to_vec1::<f32>()?;
            for (bi, dets) in all.iter_mut().enumerate() {
                let p = &probs[bi * k * nx * ny..(bi + 1) * k * nx * ny];
                for (cell, local, score) in super::targets::top_k_local_max(p, k, nx, ny, 3, max_per_task) {
                    if score < score_threshold {
                        continue;
                    }
                    let mut code = [0f32; CODE_SIZE];
                    for (c, v) in code.iter_mut().enumerate() {
                        *v = reg[((bi * CODE_SIZE + c) * nx * ny) + cell];
                    }
                    code[0] += (cell / ny) as f32;
                    code[1] += (cell % ny) as f32;
                    dets.push(Detection {
                        bbox: self.coder.decode(&code),
                        label: classes[local],
                        score,
                    });
                }
            }
        }
        all.iter_mut()
            .for_each(|d| d.sort_by(|a, b| b.score.total_cmp(&a.score)));
        Ok(all)
    }
}
