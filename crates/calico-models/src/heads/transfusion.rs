//! TransFusion detection head (Bai et al., "TransFusion: Robust LiDAR-Camera Fusion for 3D Object
//! Detection with Transformers", CVPR 2022; BEVFusion `heads/bbox/transfusion.py`, LiDAR part).
//!
//! A dense class heatmap initialises `num_proposals` object queries (top-K after a local-max NMS),
//! one transformer decoder layer refines them against the BEV map, and per-query FFNs regress a box
//! code and class logits. Training matches queries to ground truth with the Hungarian algorithm.

use candle_core::{D, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::blocks::{Conv1x1, ConvModule1d, ConvModule2d, SeededDropout};
use super::box_coder::{BoxCoder, CODE_SIZE, Detection, GtBox};
use super::decoder_layer::TransformerDecoderLayer;
use super::targets::{dense_heatmap_target, top_k_local_max};
use super::{blocks, losses, transfusion_assign};
use crate::lidar::OutGrid;
use crate::{Error, Result};

/// Weights of the Hungarian matching cost (mmdet3d `HungarianAssigner3D`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssignerConfig {
    /// Focal classification cost weight (0.15).
    pub cls_weight: f32,
    /// BEV centre L1 cost weight on range-normalised coordinates (0.25).
    pub bev_l1_weight: f32,
    /// Negative 3-D IoU cost weight (0.25).
    pub iou_weight: f32,
}

/// Loss weights of the TransFusion head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransFusionLossConfig {
    /// Sigmoid focal classification loss weight (1.0).
    pub cls_weight: f32,
    /// L1 box loss weight (0.25).
    pub bbox_weight: f32,
    /// Gaussian focal heatmap loss weight (1.0).
    pub heatmap_weight: f32,
    /// Per-entry code weights (`[1; 8] + [0.2, 0.2]`).
    pub code_weights: [f32; CODE_SIZE],
    /// Focal γ (2.0).
    pub focal_gamma: f32,
    /// Focal α (0.25).
    pub focal_alpha: f32,
    /// Minimum IoU overlap of the Gaussian radius (0.1).
    pub gaussian_overlap: f32,
    /// Minimum Gaussian radius in cells (2).
    pub min_radius: usize,
}

impl TransFusionLossConfig {
    /// BEVFusion's values (docs/method.md §2.4).
    pub fn bevfusion() -> Self {
        Self {
            cls_weight: 1.0,
            bbox_weight: 0.25,
            heatmap_weight: 1.0,
            code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2],
            focal_gamma: 2.0,
            focal_alpha: 0.25,
            gaussian_overlap: 0.1,
            min_radius: 2,
        }
    }
}

/// TransFusion head configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransFusionConfig {
    /// Channels of the BEV input.
    pub in_channels: usize,
    /// Transformer width (128).
    pub hidden_channels: usize,
    /// Number of classes (10 on nuScenes).
    pub num_classes: usize,
    /// Object queries (200).
    pub num_proposals: usize,
    /// Attention heads (8).
    pub num_heads: usize,
    /// FFN width of the decoder layer (256).
    pub ffn_channels: usize,
    /// Hidden width of the prediction FFNs (64).
    pub head_conv: usize,
    /// Dropout in the decoder layer (0.1).
    pub dropout: f32,
    /// Seed of the dropout masks.
    pub dropout_seed: u64,
    /// Local-max NMS kernel on the heatmap (3).
    pub nms_kernel: usize,
    /// Matching cost weights.
    pub assigner: AssignerConfig,
    /// Loss weights.
    pub loss: TransFusionLossConfig,
}

impl TransFusionConfig {
    /// BEVFusion's TransFusion head on `in_channels` BEV channels (docs/method.md §2.4).
    pub fn nuscenes(in_channels: usize) -> Self {
        Self {
            in_channels,
            hidden_channels: 128,
            num_classes: 10,
            num_proposals: 200,
            num_heads: 8,
            ffn_channels: 256,
            head_conv: 64,
            dropout: 0.1,
            dropout_seed: 0,
            nms_kernel: 3,
            assigner: AssignerConfig {
                cls_weight: 0.15,
                bev_l1_weight: 0.25,
                iou_weight: 0.25,
            },
            loss: TransFusionLossConfig::bevfusion(),
        }
    }

    /// Small preset: width 32, 2 heads, FFN 64, 32 proposals, no dropout.
    pub fn tiny(in_channels: usize, num_classes: usize) -> Self {
        Self {
            hidden_channels: 32,
            num_classes,
            num_proposals: 32,
            num_heads: 2,
            ffn_channels: 64,
            head_conv: 32,
            dropout: 0.0,
            ..Self::nuscenes(in_channels)
        }
    }
}

/// Per-query FFN branch: `ConvModule1d(hidden → head_conv)` then `Conv1d(head_conv → out)`.
#[derive(Debug, Clone)]
struct PredBranch {
    hidden: ConvModule1d,
    out: Conv1x1,
}

impl PredBranch {
    fn new(c_in: usize, c_mid: usize, c_out: usize, bias_init: Option<f64>, vb: VarBuilder) -> Result<Self> {
        let hidden = ConvModule1d::new(c_in, c_mid, vb.pp(0))?;
        let out = match bias_init {
            Some(b) => Conv1x1::new_with_bias_init(c_mid, c_out, b, vb.pp(1))?,
            None => Conv1x1::new(c_mid, c_out, true, vb.pp(1))?,
        };
        Ok(Self { hidden, out })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.out.forward(&self.hidden.forward_t(x, train)?)
    }
}

/// What the head predicts for a batch.
#[derive(Debug, Clone)]
pub struct TransFusionOutput {
    /// Dense class heatmap logits, `(b, num_classes, nx, ny)`.
    pub dense_heatmap: Tensor,
    /// Box codes of the queries, `(b, n, 10)` (centre in absolute grid coordinates).
    pub box_code: Tensor,
    /// Class logits of the queries, `(b, n, num_classes)`.
    pub cls_logits: Tensor,
    /// Flat cell `ix·ny + iy` of each query, per sample.
    pub query_cells: Vec<Vec<usize>>,
    /// Heatmap class of each query, per sample.
    pub query_labels: Vec<Vec<usize>>,
    /// Heatmap probability of each query at its cell and class, per sample.
    pub query_scores: Vec<Vec<f32>>,
}

/// The TransFusion losses of one batch.
#[derive(Debug, Clone)]
pub struct TransFusionLosses {
    /// Weighted Gaussian focal heatmap loss.
    pub heatmap: Tensor,
    /// Weighted sigmoid focal classification loss of the queries.
    pub cls: Tensor,
    /// Weighted L1 box loss of the matched queries.
    pub bbox: Tensor,
    /// Sum of the three.
    pub total: Tensor,
    /// Matched queries in the batch.
    pub num_pos: usize,
}

/// The TransFusion head (`heads.object`).
#[derive(Debug, Clone)]
pub struct TransFusionHead {
    cfg: TransFusionConfig,
    coder: BoxCoder,
    shared_conv: crate::nn::Conv2d,
    heatmap_hidden: ConvModule2d,
    heatmap_out: crate::nn::Conv2d,
    class_encoding: Conv1x1,
    decoder: TransformerDecoderLayer,
    branches: Vec<PredBranch>, // center, height, dim, rot, vel, heatmap
}

/// Output widths of the prediction branches, in BEVFusion's `common_heads` order.
const BRANCHES: [(&str, usize); 5] = [("center", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)];

impl TransFusionHead {
    /// Builds the head for a BEV input on `grid` under `vb` (normally `heads.object`).
    pub fn new(cfg: &TransFusionConfig, grid: OutGrid, vb: VarBuilder) -> Result<Self> {
        if cfg.num_classes == 0 || cfg.num_proposals == 0 || cfg.nms_kernel.is_multiple_of(2) {
            return Err(Error::InvalidArgument(format!(
                "transfusion: classes {}, proposals {}, nms kernel {} (must be odd)",
                cfg.num_classes, cfg.num_proposals, cfg.nms_kernel
            )));
        }
        let h = cfg.hidden_channels;
        let shared_conv = blocks::conv2d_bias_init(cfg.in_channels, h, 3, None, vb.pp("shared_conv"))?;
        let heatmap_hidden = ConvModule2d::new(h, h, 3, vb.pp("heatmap_head").pp(0))?;
        let heatmap_out =
            blocks::conv2d_bias_init(h, cfg.num_classes, 3, Some(-2.19), vb.pp("heatmap_head").pp(1))?;
        let class_encoding = Conv1x1::new(cfg.num_classes, h, true, vb.pp("class_encoding"))?;
        let dropout = SeededDropout::new(cfg.dropout, cfg.dropout_seed)?;
        let decoder = TransformerDecoderLayer::new(
            h,
            cfg.num_heads,
            cfg.ffn_channels,
            dropout,
            vb.pp("decoder").pp(0),
        )?;
        let vbp = vb.pp("prediction_heads").pp(0);
        let mut branches = Vec::with_capacity(BRANCHES.len() + 1);
        for (name, c) in BRANCHES {
            branches.push(PredBranch::new(h, cfg.head_conv, c, None, vbp.pp(name))?);
        }
        branches.push(PredBranch::new(
            h,
            cfg.head_conv,
            cfg.num_classes,
            Some(-2.19),
            vbp.pp("heatmap"),
        )?);
        Ok(Self {
            cfg: cfg.clone(),
            coder: BoxCoder { grid },
            shared_conv,
            heatmap_hidden,
            heatmap_out,
            class_encoding,
            decoder,
            branches,
        })
    }

    /// The box coder of the head's grid.
    pub fn coder(&self) -> &BoxCoder {
        &self.coder
    }

    /// Runs the head.
    ///
    /// # Shapes
    /// - `x`: `(b, in_channels, nx, ny)` on the head grid
    /// - see [`TransFusionOutput`] for the outputs (`n = min(num_proposals, num_classes·nx·ny)`)
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<TransFusionOutput> {
        let (b, _, nx, ny) = x.dims4()?;
        let (g_nx, g_ny) = (self.coder.grid.nx, self.coder.grid.ny);
        if (nx, ny) != (g_nx, g_ny) {
            return Err(Error::shape(
                "transfusion input",
                ("b", "c", g_nx, g_ny),
                x.dims(),
            ));
        }
        let k = self.cfg.num_classes;
        let feat = self.shared_conv.forward(x)?; // (b, h, nx, ny)
        let dense = self
            .heatmap_out
            .forward(&self.heatmap_hidden.forward_t(&feat, train)?)?; // (b, k, nx, ny)
        let probs = candle_nn::ops::sigmoid(&dense.detach())?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let n = self.cfg.num_proposals.min(k * nx * ny);
        let dev = x.device();
        let h = self.cfg.hidden_channels;
        let flat = feat.reshape((b, h, nx * ny))?; // (b, h, nx·ny)
        let (mut cells, mut labels, mut scores, mut queries, mut onehots, mut pos) = (
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        );
        for bi in 0..b {
            let sel = top_k_local_max(
                &probs[bi * k * nx * ny..(bi + 1) * k * nx * ny],
                k,
                nx,
                ny,
                self.cfg.nms_kernel,
                n,
            );
            let c: Vec<usize> = sel.iter().map(|&(cell, _, _)| cell).collect();
            let l: Vec<usize> = sel.iter().map(|&(_, lab, _)| lab).collect();
            let idx = Tensor::from_vec(c.iter().map(|&v| v as u32).collect::<Vec<_>>(), n, dev)?;
            queries.push(flat.i(bi)?.index_select(&idx, 1)?.t()?); // (n, h)
            let mut oh = vec![0f32; n * k];
            l.iter().enumerate().for_each(|(q, &lab)| oh[q * k + lab] = 1.0);
            onehots.push(Tensor::from_vec(oh, (n, k), dev)?);
            let p: Vec<f32> = c
                .iter()
                .flat_map(|&cell| [(cell / ny) as f32 + 0.5, (cell % ny) as f32 + 0.5])
                .collect();
            pos.push(Tensor::from_vec(p, (n, 2), dev)?);
            scores.push(sel.iter().map(|&(_, _, s)| s).collect());
            cells.push(c);
            labels.push(l);
        }
        let query = Tensor::stack(&queries, 0)?; // (b, n, h)
        let query = (query + self.class_encoding.forward(&Tensor::stack(&onehots, 0)?)?)?;
        let query_pos = Tensor::stack(&pos, 0)?; // (b, n, 2)
        let key = flat.transpose(1, 2)?.contiguous()?; // (b, nx·ny, h)
        let key_pos = bev_positions(nx, ny, dev)?.unsqueeze(0)?; // (1, nx·ny, 2), broadcast over b
        let query = self
            .decoder
            .forward_t(&query, &key, &query_pos, &key_pos, train)?; // (b, n, h)
        let mut outs = Vec::with_capacity(self.branches.len());
        for br in &self.branches {
            outs.push(br.forward_t(&query, train)?);
        }
        let center = (&outs[0] + &query_pos)?; // absolute grid coordinates
        let box_code = Tensor::cat(&[&center, &outs[1], &outs[2], &outs[3], &outs[4]], D::Minus1)?; // (b, n, 10)
        Ok(TransFusionOutput {
            dense_heatmap: dense,
            box_code,
            cls_logits: outs[5].clone(),
            query_cells: cells,
            query_labels: labels,
            query_scores: scores,
        })
    }

    /// Losses against ground-truth boxes (one list per sample, in the head's LiDAR frame).
    pub fn loss(&self, out: &TransFusionOutput, gts: &[Vec<GtBox>]) -> Result<TransFusionLosses> {
        let (b, n, _) = out.box_code.dims3()?;
        if gts.len() != b {
            return Err(Error::LengthMismatch {
                what: "transfusion ground-truth lists",
                expected: b,
                got: gts.len(),
            });
        }
        let dev = out.box_code.device();
        let k = self.cfg.num_classes;
        let codes = out.box_code.detach().to_vec3::<f32>()?;
        let cls = candle_nn::ops::sigmoid(&out.cls_logits.detach())?.to_vec3::<f32>()?;
        let (mut cls_t, mut box_t, mut box_w) = (
            vec![0f32; b * n * k],
            vec![0f32; b * n * CODE_SIZE],
            vec![0f32; b * n * CODE_SIZE],
        );
        let mut num_pos = 0;
        for bi in 0..b {
            let assigned =
                transfusion_assign::assign(&self.coder, &self.cfg, &codes[bi], &cls[bi], &gts[bi])?;
            for (q, g) in assigned.iter().enumerate() {
                let Some(g) = *g else { continue };
                let gt = &gts[bi][g];
                if gt.label >= k {
                    return Err(Error::InvalidArgument(format!(
                        "transfusion loss: label {} >= {k}",
                        gt.label
                    )));
                }
                num_pos += 1;
                cls_t[(bi * n + q) * k + gt.label] = 1.0;
                let code = self.coder.encode(&gt.bbox);
                let off = (bi * n + q) * CODE_SIZE;
                box_t[off..off + CODE_SIZE].copy_from_slice(&code);
                box_w[off..off + CODE_SIZE].copy_from_slice(&self.cfg.loss.code_weights);
            }
        }
        let lc = &self.cfg.loss;
        let (hm_t, hm_pos) =
            dense_heatmap_target(&self.coder, gts, k, lc.gaussian_overlap, lc.min_radius, dev)?;
        // Normalised by the global batch's counts under data parallelism ([`calico_dist::sync::global_counts`]).
        let ([pos_all, peaks_all], ranks) =
            calico_dist::sync::global_counts([num_pos as f64, hm_pos as f64])?;
        let avg = pos_all.max(1.0) / ranks;
        let cls_t = Tensor::from_vec(cls_t, (b, n, k), dev)?;
        let cls_loss =
            losses::sigmoid_focal_loss_sum(&out.cls_logits, &cls_t, lc.focal_gamma, Some(lc.focal_alpha))?;
        let cls_loss = (cls_loss * (lc.cls_weight as f64 / avg))?;
        let box_t = Tensor::from_vec(box_t, (b, n, CODE_SIZE), dev)?;
        let box_w = Tensor::from_vec(box_w, (b, n, CODE_SIZE), dev)?;
        let bbox = (losses::weighted_l1_sum(&out.box_code, &box_t, &box_w)? * (lc.bbox_weight as f64 / avg))?;
        let heatmap = losses::gaussian_focal_loss_sum(&out.dense_heatmap, &hm_t)?;
        let heatmap = (heatmap * (lc.heatmap_weight as f64 * ranks / peaks_all.max(1.0)))?;
        let total = ((&heatmap + &cls_loss)? + &bbox)?;
        Ok(TransFusionLosses {
            heatmap,
            cls: cls_loss,
            bbox,
            total,
            num_pos,
        })
    }

    /// Decodes detections with `score = sigmoid(cls[label]) · heatmap score ≥ score_threshold`,
    /// sorted by score.
    pub fn decode(&self, out: &TransFusionOutput, score_threshold: f32) -> Result<Vec<Vec<Detection>>> {
        let codes = out.box_code.detach().to_vec3::<f32>()?;
        let cls = candle_nn::ops::sigmoid(&out.cls_logits.detach())?.to_vec3::<f32>()?;
        let mut all = Vec::with_capacity(codes.len());
        for (bi, sample) in codes.iter().enumerate() {
            let mut dets = Vec::new();
            for (q, code) in sample.iter().enumerate() {
                let label = out.query_labels[bi][q];
                let score = cls[bi][q][label] * out.query_scores[bi][q];
                if score < score_threshold {
                    continue;
                }
                let code: [f32; CODE_SIZE] =
                    code.as_slice().try_into().map_err(|_| Error::LengthMismatch {
                        what: "transfusion box code",
                        expected: CODE_SIZE,
                        got: code.len(),
                    })?;
                dets.push(Detection {
                    bbox: self.coder.decode(&code),
                    label,
                    score,
                });
            }
            dets.sort_by(|a, b| b.score.total_cmp(&a.score));
            all.push(dets);
        }
        Ok(all)
    }
}

/// Cell-centre grid coordinates `(ix + 0.5, iy + 0.5)` of every cell, flat order `ix·ny + iy`.
fn bev_positions(nx: usize, ny: usize, dev: &Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..nx * ny)
        .flat_map(|c| [(c / ny) as f32 + 0.5, (c % ny) as f32 + 0.5])
        .collect();
    Ok(Tensor::from_vec(v, (nx * ny, 2), dev)?)
}
