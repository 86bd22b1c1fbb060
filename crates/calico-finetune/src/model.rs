//! The fine-tune model: BEVFusion built from the config with seeded random weights, the pre-trained encoders
//! loaded from a pre-training run, and the forward pass on an [`InputBatch`].

use std::path::{Path, PathBuf};

use calico_models::config::Modality;
use calico_models::model::{BevFusion, BevFusionInput, BevFusionOutput};
use calico_pretrain::{PretrainConfig, Stage};
use calico_train::{LoadedCheckpoint, named_vars};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::Serialize;

use crate::config::FinetuneConfig;
use crate::data::InputBatch;
use crate::error::{Error, Result};

/// Prefix of the LiDAR encoder's variables (BEVFusion's checkpoint keys).
pub const LIDAR_PREFIX: &str = "encoders.lidar.";
/// Prefix of the camera encoder's variables.
pub const CAMERA_PREFIX: &str = "encoders.camera.";

/// A model and its variables.
pub struct Network {
    /// The model.
    pub model: BevFusion,
    /// All its variables.
    pub varmap: VarMap,
    /// The device.
    pub device: Device,
}

impl std::fmt::Debug for Network {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Network")
            .field("model", &self.model)
            .finish_non_exhaustive()
    }
}

/// What [`load_init`] put in place.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct InitReport {
    /// The pre-training run folder.
    pub run: PathBuf,
    /// Its method.
    pub method: String,
    /// Per encoder: `(prefix, checkpoint, tensors loaded, elements loaded)`.
    pub loaded: Vec<LoadedPart>,
    /// Variables of the model left at their random initialisation.
    pub random_tensors: usize,
}

/// One encoder loaded from one checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoadedPart {
    /// `encoders.lidar.` or `encoders.camera.`.
    pub prefix: String,
    /// The stage whose final checkpoint it came from.
    pub stage: String,
    /// The checkpoint file.
    pub checkpoint: PathBuf,
    /// Tensors copied.
    pub tensors: usize,
    /// Scalars copied.
    pub elements: usize,
}

impl Network {
    /// Builds the model of `cfg` with weights drawn from `cfg.seed` (random init everywhere).
    pub fn new(cfg: &FinetuneConfig) -> Result<Self> {
        let device = cfg.device.device()?;
        let varmap = VarMap::new();
        let model = BevFusion::new_seeded(&cfg.model, &varmap, cfg.seed, DType::F32, &device)?;
        Ok(Self {
            model,
            varmap,
            device,
        })
    }

    /// Forward pass on a batch.
    pub fn forward(&self, input: &InputBatch, train: bool) -> Result<BevFusionOutput> {
        let refs: Vec<&[[f32; 5]]> = input.points.iter().map(|p| p.as_slice()).collect();
        let images = match &input.images {
            Some(im) => {
                let [h, w] = im.size_hw;
                let b = input.points.len();
                Some(Tensor::from_slice(
                    &im.pixels,
                    (b, im.cameras, 3, h, w),
                    &self.device,
                )?)
            }
            None => None,
        };
        let has_lidar = self.model.lidar_encoder().is_some();
        let inp = BevFusionInput {
            points: has_lidar.then_some(refs.as_slice()),
            images: images.as_ref(),
            camera_geometry: input.images.as_ref().map(|im| &im.geometry),
        };
        Ok(self.model.forward_t(&inp, &self.device, train)?)
    }
}

/// The final checkpoint of `stage` in a pre-training run folder.
pub fn stage_checkpoint(run: &Path, stage: Stage) -> PathBuf {
    run.join(stage.name())
        .join("checkpoints")
        .join("final.safetensors")
}

/// Loads the pre-trained encoders of the pre-training run `run` into `net`: `encoders.lidar.*` from the LiDAR
/// stage's final checkpoint (PRC, PointContrast, PLRC-grid or SimIPU) and `encoders.camera.*` from the camera
/// stage's (RAD, BEVDistill or SimIPU), for the encoders the model has. The run's `config.toml` must describe
/// the same encoders as the model; fails when nothing matches.
pub fn load_init(net: &Network, cfg: &FinetuneConfig, run: &Path) -> Result<InitReport> {
    let bad = |reason: String| Error::Init {
        path: run.to_path_buf(),
        reason,
    };
    let pre = PretrainConfig::load(&run.join("config.toml")).map_err(|e| bad(e.to_string()))?;
    let stages = pre.method.stages();
    let lidar_stage = stages.iter().copied().find(|s| {
        matches!(
            s,
            Stage::Prc | Stage::PointContrast | Stage::PlrcGrid | Stage::SimIpu
        )
    });
    let camera_stage = stages
        .iter()
        .copied()
        .find(|s| matches!(s, Stage::Rad | Stage::BevDistill | Stage::SimIpu));
    let mut parts: Vec<(&str, Stage)> = Vec::new();
    if let (Some(l), Some(stage)) = (&cfg.model.lidar, lidar_stage) {
        if l != &pre.lidar {
            return Err(bad(format!(
                "its LiDAR encoder config differs from the fine-tune model's (pre-trained {:?} vs model {:?})",
                pre.lidar, l
            )));
        }
        parts.push((LIDAR_PREFIX, stage));
    }
    if let (Some(c), Some(stage)) = (&cfg.model.camera, camera_stage) {
        if c != &pre.camera {
            return Err(bad(format!(
                "its camera encoder config differs from the fine-tune model's (a fusion fine-tune needs the \
                 camera BEV on the LiDAR grid: pre-train with --set camera.vtransform.downsample=1); \
                 pre-trained {:?} vs model {:?}",
                pre.camera.vtransform, c.vtransform
            )));
        }
        parts.push((CAMERA_PREFIX, stage));
    }
    let vars = named_vars(&net.varmap);
    let mut loaded = Vec::new();
    for (prefix, stage) in parts {
        let path = stage_checkpoint(run, stage);
        if !path.is_file() {
            return Err(bad(format!(
                "stage {} has no final checkpoint {}",
                stage.name(),
                path.display()
            )));
        }
        let ckpt = LoadedCheckpoint::read(&path, &net.device)?;
        let (mut tensors, mut elements) = (0, 0);
        for (name, var) in vars.iter().filter(|(n, _)| n.starts_with(prefix)) {
            let key = format!("model.{name}");
            let t = ckpt
                .tensor(&key)
                .ok_or_else(|| bad(format!("{} has no tensor `{key}`", path.display())))?;
            if t.shape() != var.as_tensor().shape() {
                return Err(bad(format!(
                    "`{key}` has shape {:?} in {}, the model {:?}",
                    t.shape(),
                    path.display(),
                    var.as_tensor().shape()
                )));
            }
            var.set(&t.to_dtype(var.as_tensor().dtype())?)?;
            tensors += 1;
            elements += t.elem_count();
        }
        loaded.push(LoadedPart {
            prefix: prefix.to_string(),
            stage: stage.name().to_string(),
            checkpoint: path,
            tensors,
            elements,
        });
    }
    let total: usize = loaded.iter().map(|p| p.tensors).sum();
    if total == 0 {
        return Err(bad(format!(
            "no tensor of the {:?} model matches the {} run's encoders",
            cfg.modality(),
            pre.method.name()
        )));
    }
    Ok(InitReport {
        run: run.to_path_buf(),
        method: pre.method.name().to_string(),
        random_tensors: vars.len() - total,
        loaded,
    })
}

/// The meta block of the submission for a modality.
pub fn submission_meta(m: Modality) -> calico_eval::Meta {
    match m {
        Modality::Lidar => calico_eval::Meta::lidar(),
        Modality::Fusion => calico_eval::Meta::fusion(),
        Modality::Camera => calico_eval::Meta {
            use_camera: true,
            ..calico_eval::Meta::default()
        },
    }
}
