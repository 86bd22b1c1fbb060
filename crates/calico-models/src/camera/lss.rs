//! The LSS view transform (Philion & Fidler, ECCV 2020) as BEVFusion's `LSSTransform`.
//!
//! `depthnet` (1x1 conv) -> `D` depth logits + `C` context channels; softmax over depth; the outer
//! product lifts each feature pixel into `D` frustum points; [`frustum_indices`] places every point
//! in the augmented LiDAR frame's voxel grid; the points are summed per voxel (z collapsed into
//! channels) by one fused lift + pool custom op on the CPU (`lift_pool.rs`, no frustum tensor), or
//! by the outer product + [`bev_pool`] elsewhere; a conv block downsamples the BEV map. Names: `depthnet.{weight,bias}`,
//! `downsample.{0,3,6}.weight` (convs) and `downsample.{1,4,7}.*` (BNs).

use std::sync::Arc;

use candle_core::{DType, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use super::bev_pool::{Frustum, FrustumIndices, PoolGrid, bev_pool, frustum_indices};
use super::geometry::CameraGeometry;
use super::lift_pool::LiftPool;
use crate::nn::{Activation, BatchNorm2d, BatchNormConfig, Conv2d, softmax};
use crate::{Error, Result};

/// `LSSTransform` hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LssConfig {
    /// Channels of the neck map the depth net reads.
    pub in_channels: usize,
    /// Context channels `C` (the BEV map's channels).
    pub out_channels: usize,
    /// Augmented (network input) image size `[h, w]`, pixels.
    pub image_size_hw_px: [usize; 2],
    /// Size `[fh, fw]` of the neck map the depth net reads.
    pub feature_size_hw: [usize; 2],
    /// Voxel grid of the pooling.
    pub grid: PoolGrid,
    /// Depth bins `[lower, upper, step]`, metres.
    pub dbound_m: [f64; 3],
    /// Stride of the BEV conv block after pooling (1: no block, 2: BEVFusion's 3-conv block).
    pub downsample: usize,
    /// Batch-norm settings of the conv block.
    pub bn: BatchNormConfig,
}

impl LssConfig {
    /// BEVFusion's camera-only LSS: 256 -> 80 ch, 256x704 images, 32x88 features, D = 118 bins
    /// (`[1, 60, 0.5]`), 256x256 @ 0.4 m pooled, downsampled to 128x128 @ 0.8 m.
    pub fn nuscenes() -> Self {
        Self {
            in_channels: 256,
            out_channels: 80,
            image_size_hw_px: [256, 704],
            feature_size_hw: [32, 88],
            grid: PoolGrid {
                x_bound_m: [-51.2, 51.2, 0.4],
                y_bound_m: [-51.2, 51.2, 0.4],
                z_bound_m: [-10.0, 10.0, 20.0],
            },
            dbound_m: [1.0, 60.0, 0.5],
            downsample: 2,
            bn: BatchNormConfig::default(),
        }
    }

    /// CPU-sized: 32 -> 16 ch, 64x176 images, 8x22 features, D = 30 (`[1, 60, 2]`), 128x128 @ 0.8 m
    /// pooled, downsampled to 64x64 @ 1.6 m over the same +-51.2 m range.
    pub fn tiny() -> Self {
        Self {
            in_channels: 32,
            out_channels: 16,
            image_size_hw_px: [64, 176],
            feature_size_hw: [8, 22],
            grid: PoolGrid {
                x_bound_m: [-51.2, 51.2, 0.8],
                y_bound_m: [-51.2, 51.2, 0.8],
                z_bound_m: [-10.0, 10.0, 20.0],
            },
            dbound_m: [1.0, 60.0, 2.0],
            ..Self::nuscenes()
        }
    }

    /// Channels and `[x, y]` size of the output BEV map.
    pub fn output_dims(&self) -> Result<(usize, [usize; 2])> {
        let [nx, ny, nz] = self.grid.dims()?;
        let s = self.downsample.max(1);
        Ok((self.out_channels * nz, [nx.div_ceil(s), ny.div_ceil(s)]))
    }
}

/// The view transform.
#[derive(Debug, Clone)]
pub struct LssTransform {
    depthnet: Conv2d,
    downsample: Vec<(Conv2d, BatchNorm2d)>,
    frustum: Frustum,
    cfg: LssConfig,
}

impl LssTransform {
    /// Builds the transform under `vb`.
    pub fn new(cfg: &LssConfig, vb: VarBuilder) -> Result<Self> {
        let frustum = Frustum::new(cfg.image_size_hw_px, cfg.feature_size_hw, cfg.dbound_m)?;
        let [_, _, nz] = cfg.grid.dims()?;
        if nz != 1 && cfg.downsample != 1 {
            return Err(Error::InvalidArgument(format!(
                "lss: the downsample block needs one z bin, got {nz} from z bound {:?}",
                cfg.grid.z_bound_m
            )));
        }
        let d = frustum.depth_bins();
        let c = cfg.out_channels;
        let depthnet = Conv2d::new(
            cfg.in_channels,
            d + c,
            1,
            Conv2dConfig::default(),
            vb.pp("depthnet"),
        )?;
        let downsample = match cfg.downsample {
            1 => Vec::new(),
            2 => {
                let vbd = vb.pp("downsample");
                let mut block = Vec::new();
                for (i, stride) in [(0usize, 1usize), (3, 2), (6, 1)] {
                    let conv_cfg = Conv2dConfig {
                        padding: 1,
                        stride,
                        ..Default::default()
                    };
                    let conv = Conv2d::new_no_bias(c, c, 3, conv_cfg, vbd.pp(i.to_string()))?;
                    block.push((conv, BatchNorm2d::new(c, cfg.bn, vbd.pp((i + 1).to_string()))?));
                }
                block
            }
            s => {
                return Err(Error::InvalidArgument(format!(
                    "lss: downsample {s} unsupported (1 or 2)"
                )));
            }
        };
        Ok(Self {
            depthnet,
            downsample,
            frustum,
            cfg: cfg.clone(),
        })
    }

    /// The frustum (depth bins and pixel grid).
    pub fn frustum(&self) -> &Frustum {
        &self.frustum
    }

    /// The configuration.
    pub fn config(&self) -> &LssConfig {
        &self.cfg
    }

    /// Depth distribution and context of each feature pixel.
    ///
    /// # Shapes
    /// `x: (b*n, in_channels, fh, fw)` -> `(depth: (b*n, D, fh, fw), context: (b*n, C, fh, fw))`
    pub fn depth_and_context(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let d = self.frustum.depth_bins();
        let y = self.depthnet.forward(x)?; // (bn, D + C, fh, fw)
        let depth = softmax(&y.narrow(1, 0, d)?, 1)?;
        let context = y.narrow(1, d, self.cfg.out_channels)?;
        Ok((depth, context))
    }

    /// Pools frustum features `depth ⊗ context` into the BEV grid (before the conv block).
    ///
    /// # Shapes
    /// `depth: (b*n, D, fh, fw)`, `context: (b*n, C, fh, fw)` -> `(b, C * nz, nx, ny)`
    pub fn pool(&self, depth: &Tensor, context: &Tensor, geometry: &CameraGeometry) -> Result<Tensor> {
        let bn = depth.dim(0)?;
        let b = geometry.samples.len();
        if b == 0 || bn % b != 0 {
            return Err(Error::InvalidArgument(format!(
                "lss pool: {bn} images for {b} samples"
            )));
        }
        geometry.check(b, bn / b)?;
        let idx = frustum_indices(&self.frustum, &self.cfg.grid, geometry)?;
        self.pool_indexed(depth, context, &idx, b)
    }

    /// [`LssTransform::pool`] with precomputed voxel indices of `b` samples.
    pub fn pool_indexed(
        &self,
        depth: &Tensor,
        context: &Tensor,
        idx: &FrustumIndices,
        b: usize,
    ) -> Result<Tensor> {
        let (bn, d, fh, fw) = depth.dims4()?;
        let c = context.dim(1)?;
        let [nx, ny, nz] = self.cfg.grid.dims()?;
        let points = bn * d * fh * fw;
        if [fh, fw] != self.cfg.feature_size_hw
            || d != self.frustum.depth_bins()
            || context.dims() != [bn, c, fh, fw]
            || idx.voxel.len() != points
            || idx.n_voxels != b * nx * ny * nz
        {
            return Err(Error::ShapeMismatch {
                what: "lss pool depth, context and voxel indices",
                expected: format!(
                    "depth (b·n, {}, {}, {}), context (b·n, c, ..), {} indices, {} voxels",
                    self.frustum.depth_bins(),
                    self.cfg.feature_size_hw[0],
                    self.cfg.feature_size_hw[1],
                    points,
                    b * nx * ny * nz
                ),
                got: format!(
                    "depth {:?}, context {:?}, {} indices, {} voxels",
                    depth.dims(),
                    context.dims(),
                    idx.voxel.len(),
                    idx.n_voxels
                ),
            });
        }
        let fused =
            calico_ops::use_fused(depth) && depth.dtype() == DType::F32 && context.dtype() == DType::F32;
        let ctx = context.permute((0, 2, 3, 1))?.contiguous()?; // (bn, fh, fw, c), small
        let bev = if fused {
            // One op: no (bn, d, fh, fw, c) frustum tensor, no index_add (see `lift_pool.rs`).
            let op = LiftPool {
                voxel: Arc::new(idx.voxel.clone()),
                n_voxels: idx.n_voxels,
                d,
                hw: fh * fw,
            };
            depth.contiguous()?.apply_op2(&ctx, op)? // (b * nz * nx * ny, c)
        } else {
            self.pool_composed(depth, &ctx, idx)?
        };
        let bev = bev.reshape((b, nz, nx, ny, c))?.permute((0, 1, 4, 2, 3))?; // (b, nz, c, nx, ny)
        let bev = bev.contiguous()?;
        Ok(bev.reshape((b, nz * c, nx, ny))?)
    }

    /// The composed pooling (outer product, then [`bev_pool`]); the reference of the fused op and
    /// the path off the CPU.
    ///
    /// # Shapes
    /// `depth: (bn, d, fh, fw)`, `ctx: (bn, fh, fw, c)` channel-last -> `(n_voxels, c)`
    fn pool_composed(&self, depth: &Tensor, ctx: &Tensor, idx: &FrustumIndices) -> Result<Tensor> {
        let (bn, d, fh, fw) = depth.dims4()?;
        let c = ctx.dim(3)?;
        let points = bn * d * fh * fw;
        let voxel = Tensor::from_slice(&idx.voxel, points, depth.device())?;
        // Channel-last outer product, built directly in (bn, d, fh, fw, c) order.
        let feats = depth.unsqueeze(4)?.broadcast_mul(&ctx.unsqueeze(1)?)?; // (bn, d, fh, fw, c)
        bev_pool(&feats.reshape((points, c))?, &voxel, idx.n_voxels)
    }

    /// [`LssTransform::pool_indexed`] through the composed candle ops (outer product + `index_add`)
    /// whatever the device: the reference the fused CPU op is tested against.
    pub fn pool_indexed_composed(
        &self,
        depth: &Tensor,
        context: &Tensor,
        idx: &FrustumIndices,
        b: usize,
    ) -> Result<Tensor> {
        let [nx, ny, nz] = self.cfg.grid.dims()?;
        let c = context.dim(1)?;
        let ctx = context.permute((0, 2, 3, 1))?.contiguous()?;
        let bev = self.pool_composed(depth, &ctx, idx)?;
        let bev = bev.reshape((b, nz, nx, ny, c))?.permute((0, 1, 4, 2, 3))?;
        Ok(bev.contiguous()?.reshape((b, nz * c, nx, ny))?)
    }

    /// The conv block after pooling (identity when `downsample == 1`).
    ///
    /// # Shapes
    /// `bev: (b, C * nz, nx, ny)` -> `(b, C * nz, nx / s, ny / s)`
    pub fn downsample_bev(&self, bev: &Tensor, train: bool) -> Result<Tensor> {
        let mut bev = bev.clone();
        for (conv, bn) in &self.downsample {
            bev = conv.forward_bn_t(&bev, bn, Activation::Relu, train)?;
        }
        Ok(bev)
    }

    /// # Shapes
    /// `x: (b*n, in_channels, fh, fw)` -> `(b, C * nz, nx / s, ny / s)`
    pub fn forward_t(&self, x: &Tensor, geometry: &CameraGeometry, train: bool) -> Result<Tensor> {
        let (depth, context) = self.depth_and_context(x)?;
        let bev = self.pool(&depth, &context, geometry)?;
        self.downsample_bev(&bev, train)
    }
}
