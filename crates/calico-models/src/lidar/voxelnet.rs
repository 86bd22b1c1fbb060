//! The VoxelNet LiDAR encoder of BEVFusion's `voxelnet_0p075`: hard voxelisation, the mean voxel feature
//! (mmdet3d's `HardSimpleVFE`), mmdet3d's `SparseEncoder` (basic-block variant) on calico-sparse, `.dense()`
//! and the reshape of `C·D` into BEV channels, then SECOND + SECONDFPN.
//!
//! Axes are BEVFusion's: sites `(batch, x, y, z)` on a `[X, Y, Z]` grid (`sparse_shape: [1440, 1440, 41]`),
//! so `conv_out`'s kernel `(1, 1, 3)` and stride `(1, 1, 2)` act along z, and the dense `[B, C, X, Y, Z]` output
//! becomes `[B, C·Z, X, Y]` (channel `c·Z + z`), calico's `[B, C, X, Y]` BEV layout.
//!
//! Parameter paths (under `encoders.lidar`), BEVFusion's checkpoint keys: `backbone.conv_input.{0,1}`,
//! `backbone.encoder_layers.encoder_layer{i}.{j}` (a `SparseBasicBlock`: `conv1`, `bn1`, `conv2`, `bn2`; a
//! strided block: `0` conv, `1` BN), `backbone.conv_out.{0,1}`; the BEV backbone as in [`super::LidarEncoder`]
//! (`neck.backbone.*`, `neck.neck.*`). Sparse conv weights are `[k0, k1, k2, c_in, c_out]`, the layout of
//! BEVFusion's bundled spconv 1.x (see `calico_sparse::conv`).
//!
//! Index keys: `conv_input` and stage 1 share `subm1`, each later stage's blocks `subm{i}` (mmdet3d's
//! basic blocks have no key and rebuild the same rulebook per conv; sharing it gives the same numbers), the
//! strided convs `spconv{i}` and `spconv_down2`.

use calico_sparse::{
    ConvGeometry, IndexKey, RulebookCache, SparseConv3d, SparseConvConfig, SparseTensor, SubMConv3d,
};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use super::{BevBackbone, BevBackboneConfig, OutGrid, POINT_DIMS, PointOrder};
use crate::nn::{Activation, BatchNorm2d, BatchNormConfig};
use crate::{Error, Result};

/// Hard voxelisation (mmdet3d's `Voxelization` with `max_num_points` and `max_voxels`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HardVoxelConfig {
    /// Voxel size along x, y, z (m).
    pub voxel_m: [f32; 3],
    /// Point cloud range along x, y, z: `[min, max]` (m).
    pub range_m: [[f32; 2]; 3],
    /// Points kept per voxel (the first ones, in point order).
    pub max_points_per_voxel: usize,
    /// Voxels kept in training and in testing (the first ones, in point order).
    pub max_voxels: [usize; 2],
}

impl HardVoxelConfig {
    /// BEVFusion's voxelnet_0p075: 0.075 × 0.075 × 0.2 m over [-54, 54]² × [-5, 3] m (1440 × 1440 × 41),
    /// 10 points a voxel, 120k / 160k voxels.
    pub fn nuscenes() -> Self {
        HardVoxelConfig {
            voxel_m: [0.075, 0.075, 0.2],
            range_m: [[-54.0, 54.0], [-54.0, 54.0], [-5.0, 3.0]],
            max_points_per_voxel: 10,
            max_voxels: [120_000, 160_000],
        }
    }

    /// The grid `[X, Y, Z]` (rounded as mmdet3d's `round((max − min) / size)`).
    pub fn grid(&self) -> Result<[usize; 3]> {
        let mut g = [0; 3];
        for ((g, r), v) in g.iter_mut().zip(&self.range_m).zip(&self.voxel_m) {
            let n = ((r[1] - r[0]) / v).round();
            if !(1.0..1e7).contains(&n) || *v <= 0.0 {
                return Err(Error::InvalidArgument(format!(
                    "voxelnet: bad voxel grid {self:?}"
                )));
            }
            *g = n as usize;
        }
        Ok(g)
    }
}

/// The voxels of a batch: sites `(batch, x, y, z)` and the mean of each voxel's points.
#[derive(Debug, Clone)]
pub struct VoxelBatch {
    /// One site per voxel.
    pub coords: Vec<[i32; 4]>,
    /// `(voxels, POINT_DIMS)` row-major means.
    pub means: Vec<f32>,
}

/// One cloud's voxels: the sites `(x, y, z)` in creation order and, per point, the voxel it enters.
struct Assignment {
    cells: Vec<[i32; 3]>,
    voxel_of_point: Vec<Option<usize>>,
}

/// mmcv's hard voxelisation of one cloud visited in `order`: a voxel is made by its first point while fewer
/// than `max_voxels` exist and takes its first `max_points_per_voxel` points; the rest is dropped.
fn assign(
    cfg: &HardVoxelConfig,
    grid: [usize; 3],
    points: &[[f32; POINT_DIMS]],
    order: &[usize],
    max_voxels: usize,
) -> Assignment {
    let mut voxel_of = std::collections::HashMap::new();
    let (mut cells, mut counts) = (Vec::new(), Vec::<usize>::new());
    let mut voxel_of_point = vec![None; points.len()];
    for &i in order {
        let p = &points[i];
        let mut c = [0i32; 3];
        let inside = (0..3).all(|a| {
            let v = ((p[a] - cfg.range_m[a][0]) / cfg.voxel_m[a]).floor();
            c[a] = v as i32;
            v >= 0.0 && (v as usize) < grid[a]
        });
        if !inside {
            continue;
        }
        let v = match voxel_of.get(&c) {
            Some(&v) => v,
            None if cells.len() < max_voxels => {
                voxel_of.insert(c, cells.len());
                cells.push(c);
                counts.push(0);
                cells.len() - 1
            }
            None => continue,
        };
        if counts[v] < cfg.max_points_per_voxel {
            counts[v] += 1;
            voxel_of_point[i] = Some(v);
        }
    }
    Assignment {
        cells,
        voxel_of_point,
    }
}

/// Hard-voxelises each sample: points out of range are dropped; a voxel is made by its first point (in point
/// order, or a seeded shuffle of it: BEVFusion's `PointShuffle` in training) while fewer than `max_voxels`
/// exist, and keeps its first `max_points_per_voxel` points; each voxel's feature is their mean.
pub fn hard_voxelize(
    cfg: &HardVoxelConfig,
    batch: &[&[[f32; POINT_DIMS]]],
    train: bool,
    order: PointOrder,
) -> Result<VoxelBatch> {
    let grid = cfg.grid()?;
    let max_voxels = cfg.max_voxels[usize::from(!train)];
    let (mut coords, mut means) = (Vec::new(), Vec::new());
    for (b, points) in batch.iter().enumerate() {
        let mut visit: Vec<usize> = (0..points.len()).collect();
        if let Some(seed) = order.sample_seed(b) {
            visit.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
        }
        let a = assign(cfg, grid, points, &visit, max_voxels);
        let (mut sums, mut counts) = (
            vec![[0f32; POINT_DIMS]; a.cells.len()],
            vec![0usize; a.cells.len()],
        );
        for &i in &visit {
            if let Some(v) = a.voxel_of_point[i] {
                counts[v] += 1;
                sums[v].iter_mut().zip(&points[i]).for_each(|(s, x)| *s += x);
            }
        }
        coords.extend(a.cells.iter().map(|c| [b as i32, c[0], c[1], c[2]]));
        for (s, n) in sums.iter().zip(&counts) {
            means.extend(s.iter().map(|v| v / *n as f32));
        }
    }
    Ok(VoxelBatch { coords, means })
}

/// Which points of one cloud, visited in the order given, [`hard_voxelize`] averages into a voxel (`train`
/// picks the voxel budget).
pub fn hard_voxel_kept_points(
    cfg: &HardVoxelConfig,
    points: &[[f32; POINT_DIMS]],
    train: bool,
) -> Result<Vec<bool>> {
    let order: Vec<usize> = (0..points.len()).collect();
    let a = assign(
        cfg,
        cfg.grid()?,
        points,
        &order,
        cfg.max_voxels[usize::from(!train)],
    );
    Ok(a.voxel_of_point.iter().map(Option::is_some).collect())
}

/// mmdet3d's `SparseEncoder` with `block_type: basicblock` and `order: [conv, norm, act]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SparseEncoderConfig {
    /// Input channels (the mean point feature: `POINT_DIMS`).
    pub in_channels: usize,
    /// The sparse grid `[X, Y, Z]` (BEVFusion's `sparse_shape`: the voxel grid plus one along z).
    pub sparse_shape: [usize; 3],
    /// `conv_input` channels.
    pub base_channels: usize,
    /// `conv_out` channels.
    pub output_channels: usize,
    /// Per stage, the blocks' output channels; every stage but the last ends with a stride-2 conv.
    pub encoder_channels: Vec<Vec<usize>>,
    /// Padding `[x, y, z]` of each stage's stride-2 conv (the other blocks are submanifold).
    pub down_paddings: Vec<[usize; 3]>,
}

impl SparseEncoderConfig {
    /// voxelnet_0p075: 16 base channels, stages [[16, 16, 32], [32, 32, 64], [64, 64, 128], [128, 128]], down
    /// paddings 1, 1, (1, 1, 0), 128 output channels.
    pub fn nuscenes() -> Self {
        SparseEncoderConfig {
            in_channels: POINT_DIMS,
            sparse_shape: [1440, 1440, 41],
            base_channels: 16,
            output_channels: 128,
            encoder_channels: vec![
                vec![16, 16, 32],
                vec![32, 32, 64],
                vec![64, 64, 128],
                vec![128, 128],
            ],
            down_paddings: vec![[1; 3], [1; 3], [1, 1, 0]],
        }
    }
}

/// A stage's stride-2 downsampling conv.
fn down_conv(padding: [usize; 3]) -> SparseConvConfig {
    SparseConvConfig::cube(3)
        .with_stride([2; 3])
        .with_padding(padding)
}

/// `conv_out`: kernel 3 and stride 2 along z only.
fn out_conv() -> SparseConvConfig {
    SparseConvConfig {
        kernel: [1, 1, 3],
        stride: [1, 1, 2],
        ..SparseConvConfig::cube(1)
    }
}

impl SparseEncoderConfig {
    /// The sparse grid `[X', Y', Z']` after the strided convs and `conv_out`.
    pub fn output_shape(&self) -> Result<[usize; 3]> {
        let downs = self.encoder_channels.len().saturating_sub(1);
        let pads = self.down_paddings.get(..downs).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "voxelnet: {downs} down paddings needed, {} given",
                self.down_paddings.len()
            ))
        })?;
        let convs = pads.iter().map(|&p| down_conv(p)).chain([out_conv()]);
        let mut shape = self.sparse_shape;
        for c in convs {
            shape = ConvGeometry::strided(c.kernel, c.stride, c.padding, c.dilation)?.output_shape(shape)?;
        }
        Ok(shape)
    }
}

/// A sparse conv followed by batch norm (+ ReLU).
#[derive(Debug, Clone)]
enum SparseLayer {
    Subm(SubMConv3d),
    Strided(SparseConv3d),
}

#[derive(Debug, Clone)]
struct ConvBn {
    conv: SparseLayer,
    bn: BatchNorm2d,
}

impl ConvBn {
    fn forward(
        &self,
        x: &SparseTensor,
        cache: &mut RulebookCache,
        act: Activation,
        train: bool,
    ) -> Result<SparseTensor> {
        let y = match &self.conv {
            SparseLayer::Subm(c) => c.forward(x, cache)?,
            SparseLayer::Strided(c) => c.forward(x, cache)?,
        };
        let f = self.bn.forward_act_t(y.features(), train, act)?;
        Ok(y.with_features(f)?)
    }
}

/// One block of a stage.
#[derive(Debug, Clone)]
enum Block {
    /// mmdet3d's `SparseBasicBlock`: two submanifold convs with a residual.
    Basic(Box<(ConvBn, ConvBn)>),
    /// A stride-2 `SparseConv3d` + BN + ReLU.
    Down(Box<ConvBn>),
}

/// The sparse encoder: voxels to the BEV map `[B, C·Z', X', Y']`.
#[derive(Debug, Clone)]
pub struct SparseEncoder {
    conv_input: ConvBn,
    stages: Vec<Vec<Block>>,
    conv_out: ConvBn,
}

impl SparseEncoder {
    /// Builds the encoder under `vb` (BEVFusion's `backbone` keys, see the module docs).
    pub fn new(cfg: &SparseEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let bn_cfg = BatchNormConfig::bev();
        let subm = |c_in, c_out, key: &str, vb: VarBuilder| -> Result<ConvBn> {
            let conv = SubMConv3d::new(
                c_in,
                c_out,
                SparseConvConfig::cube(3),
                Some(IndexKey::from(key)),
                vb.pp("0"),
            )?;
            Ok(ConvBn {
                conv: SparseLayer::Subm(conv),
                bn: BatchNorm2d::new(c_out, bn_cfg, vb.pp("1"))?,
            })
        };
        let basic = |c: usize, key: &str, vb: VarBuilder| -> Result<Block> {
            let half = |n: usize| -> Result<ConvBn> {
                let conv = SubMConv3d::new(
                    c,
                    c,
                    SparseConvConfig::cube(3),
                    Some(IndexKey::from(key)),
                    vb.pp(format!("conv{n}")),
                )?;
                Ok(ConvBn {
                    conv: SparseLayer::Subm(conv),
                    bn: BatchNorm2d::new(c, bn_cfg, vb.pp(format!("bn{n}")))?,
                })
            };
            Ok(Block::Basic(Box::new((half(1)?, half(2)?))))
        };
        let strided = |c_in, c_out, sc: SparseConvConfig, key: &str, vb: VarBuilder| -> Result<ConvBn> {
            let conv = SparseConv3d::new(c_in, c_out, sc, Some(IndexKey::from(key)), vb.pp("0"))?;
            Ok(ConvBn {
                conv: SparseLayer::Strided(conv),
                bn: BatchNorm2d::new(c_out, bn_cfg, vb.pp("1"))?,
            })
        };
        let conv_input = subm(cfg.in_channels, cfg.base_channels, "subm1", vb.pp("conv_input"))?;
        let (mut c_in, mut stages) = (cfg.base_channels, Vec::new());
        let last = cfg.encoder_channels.len().saturating_sub(1);
        for (i, blocks) in cfg.encoder_channels.iter().enumerate() {
            let vb_stage = vb.pp("encoder_layers").pp(format!("encoder_layer{}", i + 1));
            let mut stage = Vec::new();
            for (j, &c_out) in blocks.iter().enumerate() {
                let vb_block = vb_stage.pp(j.to_string());
                if j + 1 == blocks.len() && i != last {
                    let pad = *cfg.down_paddings.get(i).ok_or_else(|| {
                        Error::InvalidArgument(format!("voxelnet: no down padding for stage {}", i + 1))
                    })?;
                    let sc = down_conv(pad);
                    stage.push(Block::Down(Box::new(strided(
                        c_in,
                        c_out,
                        sc,
                        &format!("spconv{}", i + 1),
                        vb_block,
                    )?)));
                } else {
                    if c_out != c_in {
                        return Err(Error::InvalidArgument(format!(
                            "voxelnet: basic block {j} of stage {} maps {c_in} to {c_out} channels",
                            i + 1
                        )));
                    }
                    stage.push(basic(c_out, &format!("subm{}", i + 1), vb_block)?);
                }
                c_in = c_out;
            }
            stages.push(stage);
        }
        let conv_out = strided(
            c_in,
            cfg.output_channels,
            out_conv(),
            "spconv_down2",
            vb.pp("conv_out"),
        )?;
        Ok(SparseEncoder {
            conv_input,
            stages,
            conv_out,
        })
    }

    /// # Shapes
    /// `x`: features `(voxels, in_channels)` on a `[X, Y, Z]` grid -> `(B, output_channels · Z', X', Y')`
    pub fn forward_t(&self, x: &SparseTensor, train: bool) -> Result<Tensor> {
        let mut cache = RulebookCache::new();
        let mut x = self.conv_input.forward(x, &mut cache, Activation::Relu, train)?;
        for stage in &self.stages {
            for block in stage {
                x = match block {
                    Block::Down(c) => c.forward(&x, &mut cache, Activation::Relu, train)?,
                    Block::Basic(pair) => {
                        let (a, b) = &**pair;
                        let y = a.forward(&x, &mut cache, Activation::Relu, train)?;
                        let y = b.forward(&y, &mut cache, Activation::Identity, train)?;
                        y.with_features((y.features() + x.features())?.relu()?)?
                    }
                };
            }
        }
        let out = self
            .conv_out
            .forward(&x, &mut cache, Activation::Relu, train)?
            .dense()?;
        let (b, c, nx, ny, nz) = out.dims5()?;
        Ok(out.permute((0, 1, 4, 2, 3))?.reshape((b, c * nz, nx, ny))?)
    }
}

/// The VoxelNet LiDAR encoder: voxelisation, mean VFE, [`SparseEncoder`], SECOND + SECONDFPN.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoxelNetConfig {
    /// Hard voxelisation.
    pub voxelize: HardVoxelConfig,
    /// The sparse encoder.
    pub encoder: SparseEncoderConfig,
    /// SECOND + SECONDFPN on the BEV map; `None` returns the encoder's map.
    pub bev_backbone: Option<BevBackboneConfig>,
}

impl VoxelNetConfig {
    /// BEVFusion's voxelnet_0p075 with its SECOND [128, 256] (5, 5 layers, strides 1, 2) + SECONDFPN [256, 256]
    /// (upsample 1, 2): 512 channels on 180 × 180.
    pub fn nuscenes() -> Self {
        VoxelNetConfig {
            voxelize: HardVoxelConfig::nuscenes(),
            encoder: SparseEncoderConfig::nuscenes(),
            bev_backbone: Some(BevBackboneConfig {
                backbone: super::SecondConfig {
                    in_channels: 256,
                    out_channels: vec![128, 256],
                    layer_nums: vec![5, 5],
                    layer_strides: vec![1, 2],
                },
                neck: super::SecondFpnConfig {
                    in_channels: vec![128, 256],
                    out_channels: vec![256, 256],
                    upsample_strides: vec![1.0, 2.0],
                },
            }),
        }
    }

    /// A CI-sized VoxelNet: 0.4 × 0.4 × 0.4 m voxels over [-12.8, 12.8]² × [-5, 3] m (64 × 64 × 20, sparse
    /// shape 64 × 64 × 21), 8 points a voxel, 8k / 8k voxels, stages [[4, 4, 8], [8, 8, 16], [16, 16]], 16 output
    /// channels (2 along z: 32 BEV channels on 16 × 16), SECOND [16, 16] + SECONDFPN [16, 16] (32 channels on
    /// 16 × 16).
    pub fn tiny() -> Self {
        VoxelNetConfig {
            voxelize: HardVoxelConfig {
                voxel_m: [0.4, 0.4, 0.4],
                range_m: [[-12.8, 12.8], [-12.8, 12.8], [-5.0, 3.0]],
                max_points_per_voxel: 8,
                max_voxels: [8000, 8000],
            },
            encoder: SparseEncoderConfig {
                in_channels: POINT_DIMS,
                sparse_shape: [64, 64, 21],
                base_channels: 4,
                output_channels: 16,
                encoder_channels: vec![vec![4, 4, 8], vec![8, 8, 16], vec![16, 16]],
                down_paddings: vec![[1; 3], [1; 3]],
            },
            bev_backbone: Some(BevBackboneConfig {
                backbone: super::SecondConfig {
                    in_channels: 32,
                    out_channels: vec![16, 16],
                    layer_nums: vec![1, 1],
                    layer_strides: vec![1, 2],
                },
                neck: super::SecondFpnConfig {
                    in_channels: vec![16, 16],
                    out_channels: vec![16, 16],
                    upsample_strides: vec![1.0, 2.0],
                },
            }),
        }
    }
}

impl VoxelNetConfig {
    /// The tiny pipeline's VoxelNet (what `lidar.backbone = "voxelnet"` means in the tiny pre-training,
    /// fine-tuning and table presets): [`VoxelNetConfig::tiny`]'s channels on the tiny pillars' ±51.2 m at
    /// 0.4 × 0.4 × 0.4 m (256 × 256 × 20, sparse shape 256 × 256 × 21), 16k voxels: 32 BEV channels on 64 × 64
    /// cells of 1.6 m, the table's LiDAR grid.
    pub fn tiny_wide() -> Self {
        let mut cfg = Self::tiny();
        cfg.voxelize.range_m[0] = [-51.2, 51.2];
        cfg.voxelize.range_m[1] = [-51.2, 51.2];
        cfg.voxelize.max_voxels = [16_000, 16_000];
        cfg.encoder.sparse_shape = [256, 256, 21];
        cfg
    }

    /// Channels of the encoder's output (0 for a geometry that [`VoxelNetEncoder::new`] refuses).
    pub fn out_channels(&self) -> usize {
        match &self.bev_backbone {
            Some(b) => b.neck.total_out_channels(),
            None => self
                .encoder
                .output_shape()
                .map_or(0, |s| self.encoder.output_channels * s[2]),
        }
    }

    /// The BEV grid of the encoder's output: the sparse grid's x and y extent from the range's minimum, in the
    /// cells of the strided convs and the BEV backbone (square voxels only).
    pub fn out_grid(&self) -> Result<OutGrid> {
        let v = &self.voxelize;
        let [sx, sy, _] = self.encoder.sparse_shape;
        let [nx, ny, _] = self.encoder.output_shape()?;
        let stride = match &self.bev_backbone {
            Some(b) => b.output_stride()?,
            None => 1.0,
        };
        let (nx, ny) = (
            (nx as f32 / stride).round() as usize,
            (ny as f32 / stride).round() as usize,
        );
        let cell_m = v.voxel_m[0] * sx as f32 / nx.max(1) as f32;
        if nx == 0 || ny == 0 || (v.voxel_m[1] * sy as f32 / ny as f32 - cell_m).abs() > 1e-4 * cell_m {
            return Err(Error::InvalidArgument(format!(
                "voxelnet: the BEV output ({nx} x {ny} cells of a {sx} x {sy} grid of {:?} m voxels) has no square cells",
                v.voxel_m
            )));
        }
        let (x0, y0) = (v.range_m[0][0], v.range_m[1][0]);
        Ok(OutGrid {
            x_range_m: [x0, x0 + cell_m * nx as f32],
            y_range_m: [y0, y0 + cell_m * ny as f32],
            cell_m,
            nx,
            ny,
        })
    }
}

/// The VoxelNet encoder's modules.
#[derive(Debug, Clone)]
pub struct VoxelNetEncoder {
    cfg: VoxelNetConfig,
    encoder: SparseEncoder,
    bev_backbone: Option<BevBackbone>,
}

impl VoxelNetEncoder {
    /// Builds `backbone.*` and `neck.*` under `vb` (`encoders.lidar` in a BEVFusion model).
    pub fn new(cfg: &VoxelNetConfig, vb: VarBuilder) -> Result<Self> {
        let grid = cfg.voxelize.grid()?;
        if (0..3).any(|a| grid[a] > cfg.encoder.sparse_shape[a]) {
            return Err(Error::InvalidArgument(format!(
                "voxelnet: voxel grid {grid:?} exceeds the sparse shape {:?}",
                cfg.encoder.sparse_shape
            )));
        }
        let [_, _, nz] = cfg.encoder.output_shape()?;
        if let Some(b) = &cfg.bev_backbone
            && b.backbone.in_channels != cfg.encoder.output_channels * nz
        {
            return Err(Error::InvalidArgument(format!(
                "voxelnet: bev_backbone.backbone.in_channels {} != the encoder's {} channels x {nz} along z",
                b.backbone.in_channels, cfg.encoder.output_channels
            )));
        }
        Ok(VoxelNetEncoder {
            cfg: cfg.clone(),
            encoder: SparseEncoder::new(&cfg.encoder, vb.pp("backbone"))?,
            bev_backbone: cfg
                .bev_backbone
                .as_ref()
                .map(|b| BevBackbone::new(b, vb.pp("neck")))
                .transpose()?,
        })
    }

    /// Voxelises (each cloud visited in `order`) and encodes a batch of point clouds.
    ///
    /// # Shapes
    /// -> `(B, C, X', Y')`
    pub fn encode_points(
        &self,
        batch: &[&[[f32; POINT_DIMS]]],
        dev: &Device,
        train: bool,
        order: PointOrder,
    ) -> Result<Tensor> {
        let v = hard_voxelize(&self.cfg.voxelize, batch, train, order)?;
        let n = v.coords.len();
        let feats = Tensor::from_vec(v.means, (n, POINT_DIMS), dev)?;
        let x = SparseTensor::from_coords(feats, v.coords, self.cfg.encoder.sparse_shape, batch.len())?;
        let bev = self.encoder.forward_t(&x, train)?;
        match &self.bev_backbone {
            Some(b) => b.forward_t(&bev, train),
            None => Ok(bev),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;
    use rand::Rng;

    fn cloud(seed: u64, n: usize) -> Vec<[f32; POINT_DIMS]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let (x, y) = (rng.random_range(-13.0..13.0f32), rng.random_range(-13.0..13.0f32));
                // Clustered in z so that voxels have neighbours (a ground and some walls).
                let z = if rng.random_bool(0.6) {
                    -1.8
                } else {
                    rng.random_range(-1.8..1.0f32)
                };
                [x, y, z, rng.random_range(0.0..1.0), 0.0]
            })
            .collect()
    }

    #[test]
    fn the_backbone_key_defaults_to_pointpillars_and_is_closed() {
        use super::super::{LidarBackbone, LidarEncoderConfig};
        let mut cfg = LidarEncoderConfig::tiny();
        let mut old = serde_json::to_value(&cfg).unwrap();
        assert_eq!(old["backbone"], "pointpillars");
        assert!(old.get("voxelnet").is_none());
        old.as_object_mut().unwrap().remove("backbone");
        let read: LidarEncoderConfig = serde_json::from_value(old.clone()).unwrap();
        assert_eq!(
            read.backbone,
            LidarBackbone::PointPillars,
            "a config without the key"
        );
        old["backbone"] = "pillars".into();
        assert!(
            serde_json::from_value::<LidarEncoderConfig>(old).is_err(),
            "a closed enum"
        );
        cfg.backbone = LidarBackbone::VoxelNet;
        cfg.voxelnet = Some(VoxelNetConfig::tiny());
        let back: LidarEncoderConfig = serde_json::from_value(serde_json::to_value(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let err = super::super::PillarEncoder::new(&cfg, vb.clone());
        assert!(err.is_err(), "the pillar encoder refuses a voxelnet config");
        let enc = super::super::LidarEncoder::new(&cfg, vb).unwrap();
        assert!(matches!(enc.net(), super::super::LidarNet::VoxelNet(_)));
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        assert!(
            names.iter().all(|n| n.starts_with("backbone.conv")
                || n.starts_with("backbone.encoder_layers")
                || n.starts_with("neck.")),
            "{names:?}"
        );
        assert_eq!(cfg.out_channels(), 32);
        let g = cfg.out_grid().unwrap();
        assert_eq!((g.nx, g.ny, g.cell_m, g.x_range_m), (16, 16, 1.6, [-12.8, 12.8]));
        cfg.voxelnet = None;
        assert!(
            super::super::LidarEncoder::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))
                .is_err(),
            "voxelnet without its section"
        );
    }

    #[test]
    fn output_grids_follow_the_strided_convs() {
        let n = VoxelNetConfig::nuscenes();
        assert_eq!(n.encoder.output_shape().unwrap(), [180, 180, 2]);
        let g = n.out_grid().unwrap();
        assert_eq!((g.nx, g.ny, n.out_channels()), (180, 180, 512));
        assert!(
            (g.cell_m - 0.6).abs() < 1e-6 && (g.x_range_m[1] - 54.0).abs() < 1e-4,
            "{g:?}"
        );
        let w = VoxelNetConfig::tiny_wide();
        let g = w.out_grid().unwrap();
        assert_eq!(
            (g.nx, g.cell_m, g.x_range_m, w.out_channels()),
            (64, 1.6, [-51.2, 51.2], 32)
        );
        let mut raw = VoxelNetConfig::tiny();
        raw.bev_backbone = None;
        assert_eq!(raw.out_channels(), 16 * 2, "C·Z' without a BEV backbone");
        raw.encoder.down_paddings.clear();
        assert!(raw.encoder.output_shape().is_err() && raw.out_channels() == 0);
    }

    #[test]
    fn kept_points_are_the_points_a_voxel_averages() {
        let cfg = HardVoxelConfig {
            voxel_m: [1.0; 3],
            range_m: [[0.0, 4.0], [0.0, 4.0], [0.0, 2.0]],
            max_points_per_voxel: 2,
            max_voxels: [1, 3],
        };
        let p = |x: f32| [x, 0.5, 0.5, 1.0, 0.0];
        let pts = [p(0.5), p(0.6), p(0.7), p(2.5), p(9.0)];
        assert_eq!(
            hard_voxel_kept_points(&cfg, &pts, false).unwrap(),
            vec![true, true, false, true, false]
        );
        assert_eq!(
            hard_voxel_kept_points(&cfg, &pts, true).unwrap(),
            vec![true, true, false, false, false]
        );
    }

    #[test]
    fn voxels_keep_the_first_points_and_average_them() {
        let cfg = HardVoxelConfig {
            voxel_m: [1.0; 3],
            range_m: [[0.0, 4.0], [0.0, 4.0], [0.0, 2.0]],
            max_points_per_voxel: 2,
            max_voxels: [2, 3],
        };
        let p = |x: f32, v: f32| [x, 0.5, 0.5, v, 0.0];
        let pts = [
            p(0.5, 1.0),
            p(0.6, 3.0),
            p(0.7, 100.0),
            p(2.5, 4.0),
            p(9.0, 0.0),
            p(3.5, 5.0),
        ];
        let v = hard_voxelize(&cfg, &[&pts], true, PointOrder::AsGiven).unwrap();
        assert_eq!(
            v.coords,
            vec![[0, 0, 0, 0], [0, 2, 0, 0]],
            "max 2 voxels in training"
        );
        assert_eq!(v.means[3], 2.0, "mean of the first two points");
        assert_eq!(v.means[POINT_DIMS + 3], 4.0);
        let test = hard_voxelize(&cfg, &[&pts], false, PointOrder::AsGiven).unwrap();
        assert_eq!(
            test.coords.len(),
            3,
            "3 voxels in testing, the out-of-range point dropped"
        );
        let a = hard_voxelize(&cfg, &[&pts], true, PointOrder::shuffled(7)).unwrap();
        let b = hard_voxelize(&cfg, &[&pts], true, PointOrder::shuffled(7)).unwrap();
        assert_eq!((a.coords.clone(), a.means.clone()), (b.coords, b.means), "seeded");
        assert_eq!(HardVoxelConfig::nuscenes().grid().unwrap(), [1440, 1440, 40]);
    }

    #[test]
    fn every_tiny_voxelnet_variable_gets_a_gradient() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let cfg = VoxelNetConfig::tiny();
        let enc = VoxelNetEncoder::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        let (a, b) = (cloud(1, 6000), cloud(2, 5000));
        let bev = enc
            .encode_points(&[&a, &b], &dev, true, PointOrder::shuffled(3))
            .unwrap();
        assert_eq!(bev.dims(), &[2, 32, 16, 16]);
        let grads = bev.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let missing = crate::nn::vars_without_gradient(&vm, &grads).unwrap();
        assert!(missing.is_empty(), "no gradient: {missing:?}");
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        for key in [
            "backbone.conv_input.0.weight",
            "backbone.conv_input.1.running_mean",
            "backbone.encoder_layers.encoder_layer1.0.conv1.weight",
            "backbone.encoder_layers.encoder_layer1.1.bn2.weight",
            "backbone.encoder_layers.encoder_layer1.2.0.weight",
            "backbone.encoder_layers.encoder_layer3.1.conv2.weight",
            "backbone.conv_out.0.weight",
            "neck.neck.deblocks.1.0.weight",
        ] {
            assert!(names.iter().any(|n| n == key), "{key} missing from {names:?}");
        }
    }
}
