//! The LiDAR BEV encoder: PointPillars pillarisation + PillarFeatureNet + scatter, then a SECOND
//! backbone and SECONDFPN neck (BEVFusion `configs/nuscenes/det/.../lidar/pointpillars.yaml`).
//! The VoxelNet encoder of `voxelnet_0p075` (sparse 3-D convolutions) is [`VoxelNetEncoder`]; a config picks one
//! with [`LidarEncoderConfig::backbone`], and [`LidarEncoder`] is either, behind one `encode` (points → BEV map)
//! that the model, the pre-training stages and fine-tuning call. [`PillarEncoder`] is the pillar one.
//!
//! The encoder output is the LiDAR BEV map that PRC contrasts (docs/method.md §2.3, §11 choice 10): in the
//! nuScenes preset 384 channels on a 128×128 grid of 0.8 m cells.
//!
//! Deliberate deviation from BEVFusion: the PillarFeatureNet runs on the real points only and
//! reduces each pillar with a segment max ([`segment_max`]), as mmdet3d's dynamic pillar encoder,
//! instead of on pillars zero-padded to `max_points_per_pillar`. The result is the same max, the
//! batch-norm statistics are no longer diluted by padded zeros, and the work drops by the padding
//! factor (3.9× on the tiny preset's synthetic sweep: 32 425 points in 7 880 pillars × 16 slots).
//!
//! Parameter paths (under `encoders.lidar`):
//! - `backbone.pts_voxel_encoder.pfn_layers.{i}.{linear,norm}`: exactly BEVFusion's keys;
//! - `neck.backbone.blocks.*` and `neck.neck.deblocks.*`: the SECOND + SECONDFPN that BEVFusion's
//!   LiDAR-only PointPillars config keeps as `decoder.backbone.*` / `decoder.neck.*`; a BEVFusion
//!   checkpoint loads after renaming the prefix `decoder.` → `encoders.lidar.neck.`.

mod pillar_net;
mod pillarize;
mod second;
mod segment_max;
mod voxelnet;

pub use pillar_net::{PillarFeatureNet, PillarFeatureNetConfig, scatter_to_bev};
pub use pillarize::{DECORATED_DIMS, POINT_DIMS, PillarBatch, PillarConfig, Pillars, kept_points, pillarize};
pub(crate) use second::ConvBnRelu;
pub use second::{Second, SecondConfig, SecondFpn, SecondFpnConfig};
pub use segment_max::segment_max;
pub use voxelnet::{
    HardVoxelConfig, SparseEncoder, SparseEncoderConfig, VoxelBatch, VoxelNetConfig, VoxelNetEncoder,
    hard_voxel_kept_points, hard_voxelize,
};

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// SECOND backbone + SECONDFPN neck applied to a BEV map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevBackboneConfig {
    /// The strided 2-D backbone.
    pub backbone: SecondConfig,
    /// The neck that brings every stage to one resolution.
    pub neck: SecondFpnConfig,
}

impl BevBackboneConfig {
    /// Stride of the output relative to the input (from the first stage and its upsampling).
    pub fn output_stride(&self) -> Result<f32> {
        let s0 = *self
            .backbone
            .layer_strides
            .first()
            .ok_or_else(|| Error::InvalidArgument("bev backbone: no stage".into()))? as f32;
        let u0 = *self
            .neck
            .upsample_strides
            .first()
            .ok_or_else(|| Error::InvalidArgument("bev backbone: no neck stage".into()))?;
        Ok(s0 / u0)
    }
}

/// SECOND + SECONDFPN as one module.
#[derive(Debug, Clone)]
pub struct BevBackbone {
    backbone: Second,
    neck: SecondFpn,
}

impl BevBackbone {
    /// Builds `backbone.*` and `neck.*` under `vb`.
    pub fn new(cfg: &BevBackboneConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.backbone.out_channels != cfg.neck.in_channels {
            return Err(Error::InvalidArgument(format!(
                "bev backbone: neck in_channels {:?} != backbone out_channels {:?}",
                cfg.neck.in_channels, cfg.backbone.out_channels
            )));
        }
        Ok(Self {
            backbone: Second::new(&cfg.backbone, vb.pp("backbone"))?,
            neck: SecondFpn::new(&cfg.neck, vb.pp("neck"))?,
        })
    }

    /// # Shapes
    /// - `x`: `(b, c_in, nx, ny)`
    /// - output: `(b, Σ neck.out_channels, nx / stride, ny / stride)`
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let stages = self.backbone.forward_t(x, train)?;
        self.neck.forward_t(&stages, train)
    }
}

/// Which LiDAR backbone a model uses (`lidar.backbone`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum LidarBackbone {
    /// PointPillars: pillars, PillarFeatureNet, scatter, SECOND + SECONDFPN (the default).
    #[default]
    #[serde(rename = "pointpillars")]
    PointPillars,
    /// VoxelNet: hard voxels, mean VFE, the sparse `SparseEncoder`, SECOND + SECONDFPN
    /// ([`LidarEncoderConfig::voxelnet`]).
    #[serde(rename = "voxelnet")]
    VoxelNet,
}

impl LidarBackbone {
    /// The config and command-line name (`pointpillars`, `voxelnet`).
    pub fn name(self) -> &'static str {
        match self {
            Self::PointPillars => "pointpillars",
            Self::VoxelNet => "voxelnet",
        }
    }
}

impl std::str::FromStr for LidarBackbone {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "pointpillars" => Ok(Self::PointPillars),
            "voxelnet" => Ok(Self::VoxelNet),
            other => Err(Error::InvalidArgument(format!(
                "unknown lidar backbone {other:?} (expected pointpillars or voxelnet)"
            ))),
        }
    }
}

/// LiDAR encoder configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarEncoderConfig {
    /// `pointpillars` or `voxelnet`; configs written before the key existed read as `pointpillars`.
    #[serde(default)]
    pub backbone: LidarBackbone,
    /// Pillar grid and capacities.
    pub voxelize: PillarConfig,
    /// PillarFeatureNet widths.
    pub pillar_net: PillarFeatureNetConfig,
    /// SECOND + SECONDFPN on the pseudo-image; `None` returns the raw pseudo-image.
    pub bev_backbone: Option<BevBackboneConfig>,
    /// The VoxelNet encoder (`backbone = "voxelnet"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voxelnet: Option<VoxelNetConfig>,
}

impl LidarEncoderConfig {
    /// BEVFusion PointPillars: 512×512 @ 0.2 m pseudo-image (64 ch) → SECOND [64, 128, 256]
    /// layers [3, 5, 5] strides [2, 2, 2] → FPN [128; 3] upsample [0.5, 1, 2] → 384 ch @ 128×128.
    pub fn nuscenes() -> Self {
        Self {
            backbone: LidarBackbone::PointPillars,
            voxelnet: None,
            voxelize: PillarConfig::nuscenes(),
            pillar_net: PillarFeatureNetConfig::nuscenes(),
            bev_backbone: Some(BevBackboneConfig {
                backbone: SecondConfig::pointpillars(),
                neck: SecondFpnConfig::pointpillars(),
            }),
        }
    }

    /// Small preset: 128×128 @ 0.8 m pseudo-image (32 ch) → SECOND [32, 64, 64] layers [1, 1, 1]
    /// strides [1, 2, 2] → FPN [32; 3] upsample [1, 2, 4] → 96 ch @ 128×128 (0.8 m).
    pub fn tiny() -> Self {
        Self {
            backbone: LidarBackbone::PointPillars,
            voxelnet: None,
            voxelize: PillarConfig::tiny(),
            pillar_net: PillarFeatureNetConfig::tiny(),
            bev_backbone: Some(BevBackboneConfig {
                backbone: SecondConfig {
                    in_channels: 32,
                    out_channels: vec![32, 64, 64],
                    layer_nums: vec![1, 1, 1],
                    layer_strides: vec![1, 2, 2],
                },
                neck: SecondFpnConfig {
                    in_channels: vec![32, 64, 64],
                    out_channels: vec![32, 32, 32],
                    upsample_strides: vec![1.0, 2.0, 4.0],
                },
            }),
        }
    }

    /// The config of the VoxelNet encoder ([`LidarEncoderConfig::voxelnet`]); an error when it is missing.
    pub fn voxelnet_config(&self) -> Result<&VoxelNetConfig> {
        self.voxelnet.as_ref().ok_or_else(|| {
            Error::InvalidArgument("lidar.backbone = \"voxelnet\" needs a lidar.voxelnet section".into())
        })
    }

    /// Switches the backbone: `voxelnet` becomes `Some(voxelnet)` with its z range set to the pillars' (the
    /// dataset's frame, e.g. Waymo's vehicle frame) for [`LidarBackbone::VoxelNet`], `None` for PointPillars.
    pub fn set_backbone(&mut self, backbone: LidarBackbone, mut voxelnet: VoxelNetConfig) {
        self.backbone = backbone;
        voxelnet.voxelize.range_m[2] = self.voxelize.z_range_m;
        self.voxelnet = (backbone == LidarBackbone::VoxelNet).then_some(voxelnet);
    }

    /// Sets the z range of the points both encoders keep (the pillars' and, if present, the voxels').
    pub fn set_z_range_m(&mut self, z_range_m: [f32; 2]) {
        self.voxelize.z_range_m = z_range_m;
        if let Some(v) = self.voxelnet.as_mut() {
            v.voxelize.range_m[2] = z_range_m;
        }
    }

    /// The x and y ranges of the points the chosen encoder reads (m).
    pub fn xy_range_m(&self) -> Result<([f32; 2], [f32; 2])> {
        Ok(match self.backbone {
            LidarBackbone::PointPillars => (self.voxelize.x_range_m, self.voxelize.y_range_m),
            LidarBackbone::VoxelNet => {
                let r = &self.voxelnet_config()?.voxelize.range_m;
                (r[0], r[1])
            }
        })
    }

    /// Which points of one cloud (in the order given) the chosen encoder's voxelisation keeps, as at
    /// evaluation (`train = false`: the test-time voxel budget of VoxelNet).
    pub fn kept_points(&self, points: &[[f32; POINT_DIMS]], train: bool) -> Result<Vec<bool>> {
        match self.backbone {
            LidarBackbone::PointPillars => kept_points(&self.voxelize, points),
            LidarBackbone::VoxelNet => {
                hard_voxel_kept_points(&self.voxelnet_config()?.voxelize, points, train)
            }
        }
    }

    /// Channels of the encoder output (0 for a VoxelNet geometry that [`VoxelNetEncoder::new`] refuses).
    pub fn out_channels(&self) -> usize {
        if self.backbone == LidarBackbone::VoxelNet {
            return self.voxelnet.as_ref().map_or(0, VoxelNetConfig::out_channels);
        }
        match &self.bev_backbone {
            Some(b) => b.neck.total_out_channels(),
            None => self.pillar_net.out_channels(),
        }
    }

    /// Output BEV grid: `(x_range_m, y_range_m, cell_m, nx, ny)`.
    pub fn out_grid(&self) -> Result<OutGrid> {
        if self.backbone == LidarBackbone::VoxelNet {
            return self.voxelnet_config()?.out_grid();
        }
        let stride = match &self.bev_backbone {
            Some(b) => b.output_stride()?,
            None => 1.0,
        };
        let v = &self.voxelize;
        let (nx, ny) = v.grid_dims();
        let nx = (nx as f32 / stride).round() as usize;
        let ny = (ny as f32 / stride).round() as usize;
        Ok(OutGrid {
            x_range_m: v.x_range_m,
            y_range_m: v.y_range_m,
            cell_m: v.pillar_m * stride,
            nx,
            ny,
        })
    }
}

/// A BEV grid description (range, cell size and size in cells) of a feature map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutGrid {
    /// x range in metres.
    pub x_range_m: [f32; 2],
    /// y range in metres.
    pub y_range_m: [f32; 2],
    /// Cell edge in metres.
    pub cell_m: f32,
    /// Cells along x (first spatial axis).
    pub nx: usize,
    /// Cells along y (second spatial axis).
    pub ny: usize,
}

/// The PointPillars encoder (`lidar.backbone = "pointpillars"`).
#[derive(Debug, Clone)]
pub struct PillarEncoder {
    cfg: LidarEncoderConfig,
    pillar_net: PillarFeatureNet,
    bev_backbone: Option<BevBackbone>,
}

impl PillarEncoder {
    /// Builds the encoder under `vb` (normally `encoders.lidar`).
    pub fn new(cfg: &LidarEncoderConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.backbone != LidarBackbone::PointPillars {
            return Err(Error::InvalidArgument(format!(
                "the pillar encoder needs lidar.backbone = \"pointpillars\", not {:?} (LidarEncoder builds either)",
                cfg.backbone
            )));
        }
        cfg.voxelize.validate()?;
        let pillar_net = PillarFeatureNet::new(&cfg.pillar_net, vb.pp("backbone").pp("pts_voxel_encoder"))?;
        let bev_backbone = match &cfg.bev_backbone {
            Some(b) => {
                if b.backbone.in_channels != cfg.pillar_net.out_channels() {
                    return Err(Error::InvalidArgument(format!(
                        "lidar encoder: backbone in_channels {} != pillar net out {}",
                        b.backbone.in_channels,
                        cfg.pillar_net.out_channels()
                    )));
                }
                Some(BevBackbone::new(b, vb.pp("neck"))?)
            }
            None => None,
        };
        Ok(Self {
            cfg: cfg.clone(),
            pillar_net,
            bev_backbone,
        })
    }

    /// The configuration the encoder was built with.
    pub fn config(&self) -> &LidarEncoderConfig {
        &self.cfg
    }

    /// Pillarises a batch of point clouds (x, y, z, intensity, time lag) on the CPU.
    pub fn pillarize(&self, batch: &[&[[f32; POINT_DIMS]]], dev: &Device) -> Result<PillarBatch> {
        PillarBatch::new(&self.cfg.voxelize, batch, dev)
    }

    /// The dense pseudo-image before the SECOND backbone.
    ///
    /// # Shapes
    /// - output: `(b, c_pfn, nx, ny)`
    pub fn pseudo_image(&self, pillars: &PillarBatch, train: bool) -> Result<Tensor> {
        let feats = self.pillar_net.forward_t(pillars, train)?; // (p, c)
        scatter_to_bev(&feats, pillars) // (b, c, nx, ny)
    }

    /// Encodes pillarised points into the LiDAR BEV map.
    ///
    /// # Shapes
    /// - output: `(b, out_channels, out_grid.nx, out_grid.ny)`
    pub fn forward_t(&self, pillars: &PillarBatch, train: bool) -> Result<Tensor> {
        let x = self.pseudo_image(pillars, train)?;
        match &self.bev_backbone {
            Some(b) => b.forward_t(&x, train),
            None => Ok(x),
        }
    }

    /// Convenience: pillarise then encode.
    pub fn encode_points(&self, batch: &[&[[f32; POINT_DIMS]]], dev: &Device, train: bool) -> Result<Tensor> {
        let pillars = self.pillarize(batch, dev)?;
        self.forward_t(&pillars, train)
    }
}

/// The order in which a voxelisation visits a cloud's points (it keeps the first points of a voxel and the
/// first voxels of a cloud, so the order decides what is dropped).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PointOrder {
    /// The order given (evaluation, and the pillar encoder always).
    #[default]
    AsGiven,
    /// A seeded shuffle of each cloud (BEVFusion's training `PointShuffle`; sample `i` of the clouds given
    /// shuffles with `seed ^ (first + i)`); only VoxelNet's hard voxelisation takes it, pillarisation keeps
    /// the order given.
    Shuffled {
        /// The batch's shuffle seed (a pure function of the run's seed and the batch).
        seed: u64,
        /// The position of the first cloud given in the global batch (a data-parallel rank's shard start),
        /// so that every sample shuffles the same way on any number of ranks.
        first: u64,
    },
}

impl PointOrder {
    /// A shuffle with `seed` of a batch given whole.
    pub fn shuffled(seed: u64) -> Self {
        PointOrder::Shuffled { seed, first: 0 }
    }

    /// The same order for the clouds of a shard starting at position `first` of the global batch.
    pub fn from_position(self, first: usize) -> Self {
        match self {
            PointOrder::AsGiven => PointOrder::AsGiven,
            PointOrder::Shuffled { seed, .. } => PointOrder::Shuffled {
                seed,
                first: first as u64,
            },
        }
    }

    /// The shuffle seed of cloud `sample` of the clouds given, `None` for [`PointOrder::AsGiven`].
    pub fn sample_seed(self, sample: usize) -> Option<u64> {
        match self {
            PointOrder::AsGiven => None,
            PointOrder::Shuffled { seed, first } => Some(seed ^ (first + sample as u64)),
        }
    }
}

/// The LiDAR input of a batch: one point cloud per sample (x, y, z, intensity, time lag) and their order.
#[derive(Debug, Clone, Copy)]
pub struct LidarPoints<'a> {
    /// One cloud per sample, in the (augmented) LiDAR frame.
    pub clouds: &'a [&'a [[f32; POINT_DIMS]]],
    /// How the voxelisation visits each cloud.
    pub order: PointOrder,
}

impl<'a> LidarPoints<'a> {
    /// The clouds in the order given.
    pub fn as_given(clouds: &'a [&'a [[f32; POINT_DIMS]]]) -> Self {
        LidarPoints {
            clouds,
            order: PointOrder::AsGiven,
        }
    }
}

/// The encoder a [`LidarEncoder`] runs.
#[derive(Debug, Clone)]
pub enum LidarNet {
    /// Pillars (`lidar.backbone = "pointpillars"`).
    PointPillars(Box<PillarEncoder>),
    /// Sparse voxels (`lidar.backbone = "voxelnet"`).
    VoxelNet(Box<VoxelNetEncoder>),
}

/// The LiDAR BEV encoder (`encoders.lidar` in BEVFusion): PointPillars or VoxelNet, as
/// [`LidarEncoderConfig::backbone`] says, both under BEVFusion's keys of that encoder.
#[derive(Debug, Clone)]
pub struct LidarEncoder {
    cfg: LidarEncoderConfig,
    net: LidarNet,
}

impl LidarEncoder {
    /// Builds the encoder of `cfg.backbone` under `vb` (normally `encoders.lidar`).
    pub fn new(cfg: &LidarEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let net = match cfg.backbone {
            LidarBackbone::PointPillars => LidarNet::PointPillars(Box::new(PillarEncoder::new(cfg, vb)?)),
            LidarBackbone::VoxelNet => {
                LidarNet::VoxelNet(Box::new(VoxelNetEncoder::new(cfg.voxelnet_config()?, vb)?))
            }
        };
        Ok(Self {
            cfg: cfg.clone(),
            net,
        })
    }

    /// The configuration the encoder was built with.
    pub fn config(&self) -> &LidarEncoderConfig {
        &self.cfg
    }

    /// The encoder it runs.
    pub fn net(&self) -> &LidarNet {
        &self.net
    }

    /// Encodes a batch of point clouds into the LiDAR BEV map.
    ///
    /// # Shapes
    /// - output: `(b, out_channels, out_grid.nx, out_grid.ny)`
    pub fn encode(&self, points: LidarPoints, dev: &Device, train: bool) -> Result<Tensor> {
        match &self.net {
            LidarNet::PointPillars(p) => p.encode_points(points.clouds, dev, train),
            LidarNet::VoxelNet(v) => v.encode_points(points.clouds, dev, train, points.order),
        }
    }

    /// [`LidarEncoder::encode`] of the clouds in the order given.
    pub fn encode_points(&self, batch: &[&[[f32; POINT_DIMS]]], dev: &Device, train: bool) -> Result<Tensor> {
        self.encode(LidarPoints::as_given(batch), dev, train)
    }
}
