//! The fine-tune model: BEVFusion built from the config with seeded random weights, the pre-trained encoders
//! loaded from a pre-training run, and the forward pass on an [`InputBatch`].

use std::path::{Path, PathBuf};

use calico_models::camera::{CameraEncoderConfig, ImportReport};
use calico_models::config::Modality;
use calico_models::lidar::{LidarEncoderConfig, LidarPoints};
use calico_models::model::{BevFusion, BevFusionInput, BevFusionOutput, CAMERA_PREFIX, LIDAR_PREFIX};
use calico_train::{ExportedPart, Exports, LoadedCheckpoint, named_vars};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::Serialize;

use crate::config::FinetuneConfig;
use crate::data::InputBatch;
use crate::error::{Error, Result};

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

/// What the run started from (`init.json`): the pre-trained encoders [`load_init`] put in place and the image
/// backbone weights [`load_backbone_init`] loaded (`camera.backbone_init`).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitReport {
    /// The pre-training run folder (`None`: no pre-trained encoders).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<PathBuf>,
    /// Its method.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// Per encoder: `(prefix, checkpoint, tensors loaded, elements loaded)`.
    pub loaded: Vec<LoadedPart>,
    /// Variables of the model left at their random initialisation.
    pub random_tensors: usize,
    /// The camera backbone's ImageNet weights (`None`: none loaded, or the pre-trained camera encoder replaced
    /// them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone: Option<ImportReport>,
}

/// One encoder loaded from one checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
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
            points: has_lidar.then_some(LidarPoints {
                clouds: refs.as_slice(),
                order: input.lidar_order,
            }),
            images: images.as_ref(),
            camera_geometry: input.images.as_ref().map(|im| &im.geometry),
        };
        Ok(self.model.forward_t(&inp, &self.device, train)?)
    }
}

/// Loads the pre-trained encoders of the pre-training run `run` into `net`, through the run's `encoders.json`
/// ([`calico_train::Exports`]): `encoders.lidar.*` and `encoders.camera.*` from the checkpoints that export
/// them, for the encoders the model has. Each exported part's config must equal the model's; fails when
/// nothing matches.
pub fn load_init(net: &Network, cfg: &FinetuneConfig, run: &Path) -> Result<InitReport> {
    let bad = |reason: String| Error::Init {
        path: run.to_path_buf(),
        reason,
    };
    let exports = Exports::read(run).map_err(|e| {
        bad(format!(
            "{e} (a pre-training run writes it when it ends; `cargo xtask pretrain --resume RUN` writes it for \
             a run made before it existed)"
        ))
    })?;
    let mut parts: Vec<&ExportedPart> = Vec::new();
    if let (Some(model), Some(part)) = (&cfg.model.lidar, exports.part(LIDAR_PREFIX)) {
        let pre: LidarEncoderConfig = part_config(part).map_err(&bad)?;
        if &pre != model {
            return Err(bad(format!(
                "its LiDAR encoder config differs from the fine-tune model's (pre-trained {pre:?} vs model \
                 {model:?})"
            )));
        }
        parts.push(part);
    }
    if let (Some(model), Some(part)) = (&cfg.model.camera, exports.part(CAMERA_PREFIX)) {
        let pre: CameraEncoderConfig = part_config(part).map_err(&bad)?;
        // Where the backbone's weights started from (`backbone_init`) is no part of the architecture.
        if pre.architecture() != model.architecture() {
            return Err(bad(format!(
                "its camera encoder config differs from the fine-tune model's (a fusion fine-tune needs the \
                 camera BEV on the LiDAR grid: pre-train with --set camera.vtransform.downsample=1); \
                 pre-trained {:?} vs model {:?}",
                pre.vtransform, model.vtransform
            )));
        }
        parts.push(part);
    }
    let vars = named_vars(&net.varmap);
    let mut loaded = Vec::new();
    for part in parts {
        let path = run.join(&part.checkpoint);
        if !path.is_file() {
            return Err(bad(format!(
                "stage {} has no final checkpoint {}",
                part.phase,
                path.display()
            )));
        }
        let ckpt = LoadedCheckpoint::read(&path, &net.device)?;
        let (mut tensors, mut elements) = (0, 0);
        for (name, var) in vars.iter().filter(|(n, _)| n.starts_with(&part.prefix)) {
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
            prefix: part.prefix.clone(),
            stage: part.phase.clone(),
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
            exports.method
        )));
    }
    Ok(InitReport {
        run: Some(run.to_path_buf()),
        method: Some(exports.method.clone()),
        random_tensors: vars.len() - total,
        loaded,
        backbone: None,
    })
}

/// Loads the camera backbone's `camera.backbone_init` into `net` unless the pre-trained init `report` already
/// put a camera encoder in place (which replaces every camera variable), and returns `report` with it
/// (`None`: neither loaded anything).
pub fn load_backbone_init(net: &Network, report: Option<InitReport>) -> Result<Option<InitReport>> {
    let Some(camera) = net.model.camera_encoder() else {
        return Ok(report);
    };
    if report
        .as_ref()
        .is_some_and(|r| r.loaded.iter().any(|p| p.prefix == CAMERA_PREFIX))
    {
        return Ok(report);
    }
    let Some(imported) = camera.load_backbone_init(&net.varmap, CAMERA_PREFIX)? else {
        return Ok(report);
    };
    let mut report = report.unwrap_or_else(|| InitReport {
        run: None,
        method: None,
        loaded: Vec::new(),
        random_tensors: named_vars(&net.varmap).len(),
        backbone: None,
    });
    report.random_tensors = report.random_tensors.saturating_sub(imported.loaded);
    report.backbone = Some(imported);
    Ok(Some(report))
}

/// The config of an exported part as the model's config type.
fn part_config<C: serde::de::DeserializeOwned>(part: &ExportedPart) -> std::result::Result<C, String> {
    serde_json::from_value(part.config.clone())
        .map_err(|e| format!("the config of its part `{}` does not read: {e}", part.prefix))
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
