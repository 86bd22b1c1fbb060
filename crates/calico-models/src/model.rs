//! The composed BEVFusion-style model (Liu et al., "BEVFusion: Multi-Task Multi-Sensor Fusion with
//! Unified Bird's-Eye View Representation", ICRA 2023): encoders → fuser → decoder → heads, and
//! safetensors save/load of its weights.
//!
//! Parameter paths: `encoders.lidar.*`, `encoders.camera.*`, `fuser.*`, `decoder.*`,
//! `heads.object.*`, `heads.map.*`.

use std::path::Path;

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder, VarMap};

use crate::camera::{CameraEncoder, CameraGeometry};
use crate::config::{BevFusionConfig, DetectionHead};
use crate::decoder::BevDecoder;
use crate::fuser::ConvFuser;
use crate::heads::{
    BevSegmentationHead, CenterPointHead, CenterPointTaskOutput, Detection, GtBox, TransFusionHead,
    TransFusionOutput,
};
use crate::lidar::{LidarEncoder, LidarPoints, OutGrid};
use crate::{Error, Result};

/// Prefix of the LiDAR encoder's variables (BEVFusion's checkpoint keys).
pub const LIDAR_PREFIX: &str = "encoders.lidar.";
/// Prefix of the camera encoder's variables.
pub const CAMERA_PREFIX: &str = "encoders.camera.";

/// The fuser's conv weight (what [`crate::fuser::FuserInit::PassThrough`] sets).
pub const FUSER_WEIGHT: &str = "fuser.0.weight";

/// Sensor inputs of a batch.
#[derive(Debug, Clone, Copy)]
pub struct BevFusionInput<'a> {
    /// One point cloud per sample (x, y, z, intensity, time lag), in the (augmented) LiDAR frame, and the
    /// order the voxelisation visits them in (a seeded shuffle in training, as BEVFusion's `PointShuffle`).
    pub points: Option<LidarPoints<'a>>,
    /// Normalised images `(b, n_cam, 3, h, w)`.
    pub images: Option<&'a Tensor>,
    /// Camera calibration and augmentation of every image.
    pub camera_geometry: Option<&'a CameraGeometry>,
}

/// The detection head's raw output.
#[derive(Debug, Clone)]
pub enum ObjectOutput {
    /// TransFusion queries.
    TransFusion(TransFusionOutput),
    /// CenterPoint dense maps, one entry per task group.
    CenterPoint(Vec<CenterPointTaskOutput>),
}

/// Everything a forward pass produces.
#[derive(Debug, Clone)]
pub struct BevFusionOutput {
    /// LiDAR encoder output `(b, c_l, nx, ny)` (what PRC contrasts).
    pub lidar_bev: Option<Tensor>,
    /// Camera encoder output `(b, c_c, nx, ny)`.
    pub camera_bev: Option<Tensor>,
    /// Decoder output, the heads' input `(b, c, nx, ny)`.
    pub bev: Tensor,
    /// Detection head output.
    pub object: Option<ObjectOutput>,
    /// Map logits `(b, classes, nx_map, ny_map)`.
    pub map: Option<Tensor>,
}

/// Training targets of a batch.
#[derive(Debug, Clone, Copy, Default)]
pub struct BevFusionTargets<'a> {
    /// Ground-truth boxes per sample, in the (augmented) LiDAR frame.
    pub boxes: Option<&'a [Vec<GtBox>]>,
    /// Binary map masks `(b, classes, nx_map, ny_map)`.
    pub map: Option<&'a Tensor>,
}

/// The losses of a batch.
#[derive(Debug, Clone)]
pub struct BevFusionLosses {
    /// Detection loss (heatmap + classification + box).
    pub object: Option<Tensor>,
    /// Map segmentation loss (sum of per-class focal losses).
    pub map: Option<Tensor>,
    /// Sum of the present losses.
    pub total: Tensor,
}

#[derive(Debug, Clone)]
enum ObjectHead {
    TransFusion(Box<TransFusionHead>),
    CenterPoint(Box<CenterPointHead>),
}

/// The model.
#[derive(Debug)]
pub struct BevFusion {
    cfg: BevFusionConfig,
    lidar: Option<LidarEncoder>,
    camera: Option<CameraEncoder>,
    fuser: Option<ConvFuser>,
    decoder: Option<BevDecoder>,
    object: Option<ObjectHead>,
    map: Option<BevSegmentationHead>,
    head_grid: OutGrid,
}

/// The BEV grid of the camera encoder's output.
fn camera_grid(cfg: &crate::camera::CameraEncoderConfig) -> Result<OutGrid> {
    let (_, [nx, ny]) = cfg.output_dims()?;
    let g = &cfg.vtransform.grid;
    let s = cfg.vtransform.downsample.max(1) as f32;
    let x = [g.x_bound_m[0] as f32, g.x_bound_m[1] as f32];
    let y = [g.y_bound_m[0] as f32, g.y_bound_m[1] as f32];
    Ok(OutGrid {
        x_range_m: x,
        y_range_m: y,
        cell_m: g.x_bound_m[2] as f32 * s,
        nx,
        ny,
    })
}

fn same_grid(a: &OutGrid, b: &OutGrid) -> bool {
    a.nx == b.nx
        && a.ny == b.ny
        && (a.cell_m - b.cell_m).abs() < 1e-4
        && (a.x_range_m[0] - b.x_range_m[0]).abs() < 1e-3
}

impl BevFusion {
    /// Builds the model in `varmap` with weights drawn from `seed` ([`seeded_var_builder`]) and applies
    /// the initialisations that need the variables themselves ([`crate::fuser::FuserInit::PassThrough`]). What the
    /// fine-tuning uses; same seed → same weights.
    pub fn new_seeded(
        cfg: &BevFusionConfig,
        varmap: &VarMap,
        seed: u64,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self> {
        let model = Self::build(cfg, seeded_var_builder(varmap, seed, dtype, dev))?;
        if let Some(f) = &cfg.fuser {
            f.apply_init(varmap, FUSER_WEIGHT)?;
        }
        Ok(model)
    }

    /// Builds every module under `vb` with BEVFusion's key layout, every weight at its module's random
    /// initialisation. A [`crate::fuser::FuserInit::PassThrough`] fuser is refused (it needs the variables:
    /// [`BevFusion::new_seeded`]), so a config never silently gets another initialisation than it names.
    pub fn new(cfg: &BevFusionConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.fuser.as_ref().is_some_and(|f| !f.init.is_random()) {
            return Err(Error::InvalidArgument(
                "model config: fuser.init = pass-through needs BevFusion::new_seeded (it sets the variables)"
                    .into(),
            ));
        }
        Self::build(cfg, vb)
    }

    fn build(cfg: &BevFusionConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let lidar = cfg
            .lidar
            .as_ref()
            .map(|c| LidarEncoder::new(c, vb.pp("encoders").pp("lidar")))
            .transpose()?;
        let camera = cfg
            .camera
            .as_ref()
            .map(|c| CameraEncoder::new(c, vb.pp("encoders").pp("camera")))
            .transpose()?;
        let lidar_grid = cfg.lidar.as_ref().map(|c| c.out_grid()).transpose()?;
        let camera_grid = cfg.camera.as_ref().map(camera_grid).transpose()?;
        let mut grid = match (lidar_grid, camera_grid) {
            (Some(l), Some(c)) if !same_grid(&l, &c) => {
                return Err(Error::InvalidArgument(format!(
                    "model config: lidar BEV grid {l:?} != camera BEV grid {c:?}"
                )));
            }
            (Some(l), _) => l,
            (None, Some(c)) => c,
            (None, None) => return Err(Error::InvalidArgument("model config: no encoder".into())),
        };
        let fuser = cfg
            .fuser
            .as_ref()
            .map(|c| ConvFuser::new(c, vb.pp("fuser")))
            .transpose()?;
        let decoder = match &cfg.decoder {
            Some(d) => {
                let s = d.output_stride()?;
                grid = OutGrid {
                    cell_m: grid.cell_m * s,
                    nx: (grid.nx as f32 / s).round() as usize,
                    ny: (grid.ny as f32 / s).round() as usize,
                    ..grid
                };
                Some(BevDecoder::new(d, vb.pp("decoder"))?)
            }
            None => None,
        };
        let vbh = vb.pp("heads");
        let object = match &cfg.heads.object {
            Some(DetectionHead::TransFusion(c)) => Some(ObjectHead::TransFusion(Box::new(
                TransFusionHead::new(c, grid, vbh.pp("object"))?,
            ))),
            Some(DetectionHead::CenterPoint(c)) => Some(ObjectHead::CenterPoint(Box::new(
                CenterPointHead::new(c, grid, vbh.pp("object"))?,
            ))),
            None => None,
        };
        let map = cfg
            .heads
            .map
            .as_ref()
            .map(|c| BevSegmentationHead::new(c, grid, vbh.pp("map")))
            .transpose()?;
        Ok(Self {
            cfg: cfg.clone(),
            lidar,
            camera,
            fuser,
            decoder,
            object,
            map,
            head_grid: grid,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &BevFusionConfig {
        &self.cfg
    }

    /// The LiDAR encoder, if any (the module PRC pre-trains): PointPillars or VoxelNet.
    pub fn lidar_encoder(&self) -> Option<&LidarEncoder> {
        self.lidar.as_ref()
    }

    /// The camera encoder, if any (the module RAD pre-trains).
    pub fn camera_encoder(&self) -> Option<&CameraEncoder> {
        self.camera.as_ref()
    }

    /// The BEV grid the heads see.
    pub fn head_grid(&self) -> OutGrid {
        self.head_grid
    }

    /// Runs encoders, fuser, decoder and heads.
    pub fn forward_t(&self, input: &BevFusionInput, dev: &Device, train: bool) -> Result<BevFusionOutput> {
        let lidar_bev = match (&self.lidar, input.points) {
            (Some(enc), Some(points)) => Some(enc.encode(points, dev, train)?),
            (Some(_), None) => {
                return Err(Error::MissingInput {
                    what: "model input points",
                });
            }
            (None, _) => None,
        };
        let camera_bev = match (&self.camera, input.images, input.camera_geometry) {
            (Some(enc), Some(images), Some(geom)) => Some(enc.forward_t(images, geom, train)?),
            (Some(_), _, _) => {
                return Err(Error::MissingInput {
                    what: "model input images or camera geometry",
                });
            }
            (None, _, _) => None,
        };
        let fused = match (&self.fuser, &camera_bev, &lidar_bev) {
            (Some(f), Some(c), Some(l)) => f.forward_t(&[c, l], train)?,
            (_, Some(c), None) => c.clone(),
            (_, None, Some(l)) => l.clone(),
            _ => {
                return Err(Error::MissingInput {
                    what: "fuser input BEV map",
                });
            }
        };
        let bev = match &self.decoder {
            Some(d) => d.forward_t(&fused, train)?,
            None => fused,
        };
        let object = match &self.object {
            Some(ObjectHead::TransFusion(h)) => Some(ObjectOutput::TransFusion(h.forward_t(&bev, train)?)),
            Some(ObjectHead::CenterPoint(h)) => Some(ObjectOutput::CenterPoint(h.forward_t(&bev, train)?)),
            None => None,
        };
        let map = self.map.as_ref().map(|h| h.forward_t(&bev, train)).transpose()?;
        Ok(BevFusionOutput {
            lidar_bev,
            camera_bev,
            bev,
            object,
            map,
        })
    }

    /// Losses of a forward pass against targets (every present head needs its targets).
    pub fn loss(&self, out: &BevFusionOutput, targets: &BevFusionTargets) -> Result<BevFusionLosses> {
        let object = match (&self.object, &out.object, targets.boxes) {
            (Some(ObjectHead::TransFusion(h)), Some(ObjectOutput::TransFusion(o)), Some(gt)) => {
                Some(h.loss(o, gt)?.total)
            }
            (Some(ObjectHead::CenterPoint(h)), Some(ObjectOutput::CenterPoint(o)), Some(gt)) => {
                Some(h.loss(o, gt)?.total)
            }
            (None, _, _) => None,
            _ => {
                return Err(Error::MissingInput {
                    what: "detection output or ground-truth boxes",
                });
            }
        };
        let map = match (&self.map, &out.map, targets.map) {
            (Some(h), Some(logits), Some(t)) => Some(h.loss(logits, t)?.1),
            (None, _, _) => None,
            _ => {
                return Err(Error::MissingInput {
                    what: "map output or map target",
                });
            }
        };
        let total = match (&object, &map) {
            (Some(a), Some(b)) => (a + b)?,
            (Some(a), None) => a.clone(),
            (None, Some(b)) => b.clone(),
            (None, None) => return Err(Error::MissingInput { what: "model head" }),
        };
        Ok(BevFusionLosses { object, map, total })
    }

    /// Decoded detections per sample (score ≥ `score_threshold`, at most 500 per task for
    /// CenterPoint).
    pub fn detections(&self, out: &BevFusionOutput, score_threshold: f32) -> Result<Vec<Vec<Detection>>> {
        match (&self.object, &out.object) {
            (Some(ObjectHead::TransFusion(h)), Some(ObjectOutput::TransFusion(o))) => {
                h.decode(o, score_threshold)
            }
            (Some(ObjectHead::CenterPoint(h)), Some(ObjectOutput::CenterPoint(o))) => {
                h.decode(o, score_threshold, 500)
            }
            _ => Err(Error::MissingInput {
                what: "detection head output",
            }),
        }
    }
}

/// Saves all variables as safetensors, atomically (temporary file in the same folder, then rename).
pub fn save_weights(varmap: &VarMap, path: &Path) -> Result<()> {
    let file_name = path.file_name().ok_or_else(|| {
        Error::InvalidArgument(format!("save weights: {} has no file name", path.display()))
    })?;
    let mut tmp_name = file_name.to_os_string();
    tmp_name.push(".tmp");
    let tmp = path.with_file_name(tmp_name);
    varmap.save(&tmp)?;
    std::fs::rename(&tmp, path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Loads safetensors weights into existing variables (build the model first); every variable of
/// the map must be in the file.
pub fn load_weights(varmap: &mut VarMap, path: &Path) -> Result<()> {
    if !path.is_file() {
        return Err(Error::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such weights file"),
        });
    }
    Ok(varmap.load(path)?)
}

/// A [`VarBuilder`] over `varmap` whose new variables are drawn from a ChaCha8 stream seeded by
/// `seed` and the variable's name, with the distribution the module asked for (candle's CPU
/// initialisers draw from the thread RNG and cannot be seeded). Variables already in the map are
/// returned as they are. Same seed → same weights, whatever the build order or thread count.
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, dtype: DType, dev: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededVarMap {
            varmap: varmap.clone(),
            seed,
        }),
        dtype,
        dev.clone(),
    )
}

struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

/// FNV-1a of the name mixed with the seed.
fn name_seed(seed: u64, name: &str) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64 ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

fn seeded_values(init: Init, shape: &Shape, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, StandardNormal};
    let n = shape.elem_count();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let uniform = |lo: f64, up: f64, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f32> {
        (0..n)
            .map(|_| (lo + (up - lo) * rng.random::<f64>()) as f32)
            .collect()
    };
    let normal = |mean: f64, std: f64, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f32> {
        (0..n)
            .map(|_| {
                let z: f64 = StandardNormal.sample(rng);
                (mean + std * z) as f32
            })
            .collect()
    };
    match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => uniform(lo, up, &mut rng),
        Init::Randn { mean, stdev } => normal(mean, stdev, &mut rng),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape).max(1) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    uniform(-b, b, &mut rng)
                }
                candle_nn::init::NormalOrUniform::Normal => normal(0.0, std, &mut rng),
            }
        }
    }
}

impl candle_nn::var_builder::SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape())
            }
            return Ok(v.as_tensor().clone());
        }
        let values = seeded_values(h, &s, name_seed(self.seed, name));
        let var = Var::from_tensor(&Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("seeded var map: no unchecked access to {name}")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}
