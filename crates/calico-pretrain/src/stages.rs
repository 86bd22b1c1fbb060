//! The trainable model of each stage and its loss on a [`Batch`].
//!
//! Parameter names follow BEVFusion's checkpoint layout: `encoders.lidar.*`, `encoders.camera.*`, plus the
//! pre-training heads under `heads.*` (`heads.prc` for every LiDAR stage, `heads.rad`, `heads.bevdistill`,
//! `heads.simipu_camera`). The RAD/BEVDistill teacher is the final checkpoint of the LiDAR stage, rebuilt in
//! its own `VarMap`, run in eval mode and detached, so no gradient reaches it and the optimizer never sees it.

use std::path::Path;

use calico_contrast::{BevFrame, ProjectionHead, ProjectionHeadConfig, foreground_weights};
use calico_models::camera::{CameraEncoder, CameraGeometry, ImportReport};
use calico_models::lidar::{LidarEncoder, LidarPoints, PointOrder};
use calico_models::model::seeded_var_builder;
use calico_train::LoadedCheckpoint;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Conv2d, Module, VarBuilder, VarMap};

use crate::config::{PretrainConfig, Stage};
use crate::data::Batch;
use crate::error::{Error, Result};
use crate::ops;
use crate::train::LossTerms;

/// LiDAR encoder + projection head.
struct LidarBranch {
    encoder: LidarEncoder,
    head: ProjectionHead,
    frame: BevFrame,
}

impl LidarBranch {
    fn new(cfg: &PretrainConfig, vb: &VarBuilder) -> Result<Self> {
        let encoder = LidarEncoder::new(&cfg.lidar, vb.pp("encoders").pp("lidar"))?;
        let grid = cfg.lidar.out_grid()?;
        let head_cfg = head_config(cfg, cfg.lidar.out_channels());
        let head = ProjectionHead::new(&head_cfg, vb.pp("heads").pp("prc"))?;
        Ok(Self {
            encoder,
            head,
            frame: BevFrame::new(grid.x_range_m[0], grid.y_range_m[0], grid.cell_m)?,
        })
    }

    fn bev(&self, clouds: &[&[[f32; 5]]], order: PointOrder, dev: &Device, train: bool) -> Result<Tensor> {
        Ok(self.encoder.encode(LidarPoints { clouds, order }, dev, train)?)
    }

    fn embed(&self, bev: &Tensor, batch_index: &[u32], xy: &[[f32; 2]], train: bool) -> Result<Tensor> {
        let feats = ops::sample_bev(bev, &self.frame, batch_index, xy)?; // (n, c)
        Ok(self.head.forward(&feats, train)?) // (n, d), unit rows
    }
}

/// Camera encoder + its head (RAD adaptation head, SimIPU head or BEVDistill 1x1 adapter).
struct CameraBranch {
    encoder: CameraEncoder,
    head: Option<ProjectionHead>,
    adapter: Option<Conv2d>,
    frame: BevFrame,
    dims: [usize; 2],
}

impl CameraBranch {
    fn new(cfg: &PretrainConfig, vb: &VarBuilder, stage: Stage) -> Result<Self> {
        let encoder = CameraEncoder::new(&cfg.camera, vb.pp("encoders").pp("camera"))?;
        let (c, dims) = cfg.camera.output_dims()?;
        let (head, adapter) = match stage {
            Stage::Rad => (
                Some(ProjectionHead::new(
                    &head_config(cfg, c),
                    vb.pp("heads").pp("rad"),
                )?),
                None,
            ),
            Stage::SimIpu => (
                Some(ProjectionHead::new(
                    &head_config(cfg, c),
                    vb.pp("heads").pp("simipu_camera"),
                )?),
                None,
            ),
            Stage::BevDistill => {
                let conv = candle_nn::conv2d(
                    c,
                    cfg.lidar.out_channels(),
                    1,
                    Default::default(),
                    vb.pp("heads").pp("bevdistill"),
                )?;
                (None, Some(conv))
            }
            _ => (None, None),
        };
        let v = &cfg.camera.vtransform;
        let cell = v.grid.x_bound_m[2] * v.downsample.max(1) as f64;
        let frame = BevFrame::new(
            v.grid.x_bound_m[0] as f32,
            v.grid.y_bound_m[0] as f32,
            cell as f32,
        )?;
        Ok(Self {
            encoder,
            head,
            adapter,
            frame,
            dims,
        })
    }

    fn bev(&self, batch: &Batch, dev: &Device) -> Result<Tensor> {
        let images = batch
            .images
            .as_ref()
            .ok_or_else(|| Error::InvalidArgument("batch has no images".into()))?;
        let [h, w] = images.size_hw;
        let b = batch.scenes.len();
        let pixels = Tensor::from_slice(&images.pixels, (b, images.cameras, 3, h, w), dev)?;
        let geometry: &CameraGeometry = &images.geometry;
        Ok(self.encoder.forward_t(&pixels, geometry, true)?)
    }

    fn embed(&self, bev: &Tensor, batch_index: &[u32], xy: &[[f32; 2]]) -> Result<Tensor> {
        let head = self
            .head
            .as_ref()
            .ok_or_else(|| Error::InvalidArgument("camera branch has no head".into()))?;
        let feats = ops::sample_bev(bev, &self.frame, batch_index, xy)?;
        Ok(head.forward(&feats, true)?)
    }
}

fn head_config(cfg: &PretrainConfig, in_dim: usize) -> ProjectionHeadConfig {
    ProjectionHeadConfig {
        hidden_dim: cfg.head.hidden_dim,
        out_dim: cfg.head.out_dim,
        ..ProjectionHeadConfig::calico(in_dim)
    }
}

/// The model of one stage: trainable variables, branches, and the frozen teacher for distillation.
pub(crate) struct StageModel {
    stage: Stage,
    varmap: VarMap,
    lidar: Option<LidarBranch>,
    camera: Option<CameraBranch>,
    teacher: Option<(VarMap, LidarBranch)>,
    cfg: PretrainConfig,
    device: Device,
}

/// Offsets of one scene's sampled points in the stacked point features.
struct SceneRows {
    first: usize,
    second: usize,
    len: usize,
}

impl StageModel {
    /// Builds the stage's model with seeded weights; distillation stages load the teacher from `teacher_ckpt`.
    pub(crate) fn new(
        cfg: &PretrainConfig,
        stage: Stage,
        device: &Device,
        teacher_ckpt: Option<&Path>,
    ) -> Result<Self> {
        let varmap = VarMap::new();
        let seed = calico_train::derive_seed(cfg.seed, &[stage.id(), 0x1417]);
        let vb = seeded_var_builder(&varmap, seed, DType::F32, device);
        let lidar = if stage.is_distillation() {
            None
        } else {
            Some(LidarBranch::new(cfg, &vb)?)
        };
        let camera = if stage.needs_images() {
            Some(CameraBranch::new(cfg, &vb, stage)?)
        } else {
            None
        };
        let teacher = if stage.is_distillation() {
            let path = teacher_ckpt.ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "stage {} needs the LiDAR stage's checkpoint as teacher",
                    stage.name()
                ))
            })?;
            let tmap = VarMap::new();
            let tvb = seeded_var_builder(&tmap, 0, DType::F32, device);
            let branch = LidarBranch::new(cfg, &tvb)?;
            LoadedCheckpoint::read(path, device)?.restore_model(&tmap)?;
            Some((tmap, branch))
        } else {
            None
        };
        Ok(Self {
            stage,
            varmap,
            lidar,
            camera,
            teacher,
            cfg: cfg.clone(),
            device: device.clone(),
        })
    }

    /// Loads `camera.backbone_init` into the camera encoder's backbone (`None`: the stage has no camera branch
    /// or the config no init).
    pub(crate) fn load_backbone_init(&self) -> Result<Option<ImportReport>> {
        let Some(camera) = &self.camera else {
            return Ok(None);
        };
        Ok(camera
            .encoder
            .load_backbone_init(&self.varmap, calico_models::model::CAMERA_PREFIX)?)
    }

    /// The trainable (and saved) variables.
    pub(crate) fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The stage loss of `batch` (mean over its scenes), with the graph for the backward pass, and the values
    /// of its terms where it has several (PRC: PLRC and RAPC, evaluated without gradient).
    pub(crate) fn loss(&self, batch: &Batch) -> Result<(Tensor, LossTerms)> {
        match self.stage {
            Stage::Prc | Stage::PointContrast | Stage::PlrcGrid | Stage::SimIpu => self.two_view_loss(batch),
            Stage::Rad => Ok((self.rad_loss(batch)?, LossTerms::default())),
            Stage::BevDistill => Ok((self.bevdistill_loss(batch)?, LossTerms::default())),
        }
    }

    fn branch<'a, T>(v: &'a Option<T>, what: &str) -> Result<&'a T> {
        v.as_ref()
            .ok_or_else(|| Error::InvalidArgument(format!("stage model has no {what}")))
    }

    /// Sampled-point coordinates of view `v` of every scene, with batch indices offset by `offset`.
    fn points_of(
        batch: &Batch,
        v: usize,
        offset: u32,
        bidx: &mut Vec<u32>,
        xy: &mut Vec<[f32; 2]>,
    ) -> Vec<usize> {
        let mut starts = Vec::with_capacity(batch.scenes.len());
        for (s, scene) in batch.scenes.iter().enumerate() {
            starts.push(xy.len());
            let view = &scene.views[v];
            bidx.extend(std::iter::repeat_n(offset + s as u32, view.sampled_xy_m.len()));
            xy.extend_from_slice(&view.sampled_xy_m);
        }
        starts
    }

    fn two_view_loss(&self, batch: &Batch) -> Result<(Tensor, LossTerms)> {
        let lidar = Self::branch(&self.lidar, "lidar branch")?;
        let b = batch.scenes.len();
        let mut clouds: Vec<&[[f32; 5]]> = batch
            .scenes
            .iter()
            .map(|s| s.views[0].points.as_slice())
            .collect();
        clouds.extend(batch.scenes.iter().map(|s| s.views[1].points.as_slice()));
        let bev = lidar.bev(&clouds, batch.lidar_order, &self.device, true)?; // (2b, c, x, y): both views through one encoder
        let (mut bidx, mut xy) = (Vec::new(), Vec::new());
        let first = Self::points_of(batch, 0, 0, &mut bidx, &mut xy);
        let second = Self::points_of(batch, 1, b as u32, &mut bidx, &mut xy);
        let z = lidar.embed(&bev, &bidx, &xy, true)?;
        let rows: Vec<SceneRows> = batch
            .scenes
            .iter()
            .enumerate()
            .map(|(s, scene)| SceneRows {
                first: first[s],
                second: second[s],
                len: scene.regions.len(),
            })
            .collect();
        let z_cam = match self.stage {
            Stage::SimIpu => {
                let camera = Self::branch(&self.camera, "camera branch")?;
                let cam_bev = camera.bev(batch, &self.device)?;
                let (mut cb, mut cxy) = (Vec::new(), Vec::new());
                Self::points_of(batch, 0, 0, &mut cb, &mut cxy);
                Some(camera.embed(&cam_bev, &cb, &cxy)?)
            }
            _ => None,
        };
        let mut losses = Vec::with_capacity(b);
        let (mut plrc, mut rapc) = (0.0, 0.0);
        for (scene, r) in batch.scenes.iter().zip(&rows) {
            if r.len == 0 {
                continue;
            }
            let z1 = z.narrow(0, r.first, r.len)?;
            let z2 = z.narrow(0, r.second, r.len)?;
            if self.stage == Stage::Prc {
                let (d1, d2) = (z1.detach(), z2.detach());
                plrc += ops::scalar(&ops::plrc(&d1, &d2, &scene.regions, &self.cfg.loss)?)?;
                rapc += ops::scalar(&ops::rapc(&d1, &d2, &scene.regions, &self.cfg.loss)?)?;
            }
            let loss = match self.stage {
                Stage::Prc => ops::prc(&z1, &z2, &scene.regions, &self.cfg.loss)?,
                Stage::PointContrast => ops::point_contrast(&z1, &z2, &self.cfg.loss)?,
                Stage::PlrcGrid => ops::plrc_grid(&z1, &z2, &scene.regions, &self.cfg.loss)?,
                _ => {
                    let zc = Self::branch(&z_cam, "camera embedding")?.narrow(0, r.first, r.len)?;
                    ops::simipu(&z1, &z2, &zc, &self.cfg.loss)?
                }
            };
            losses.push(loss);
        }
        if losses.is_empty() {
            return Err(Error::InvalidArgument(
                "no scene of the batch has sampled points".into(),
            ));
        }
        let n = losses.len() as f64;
        let terms = match self.stage {
            Stage::Prc => LossTerms {
                plrc: Some(plrc / n),
                rapc: Some(rapc / n),
            },
            _ => LossTerms::default(),
        };
        Ok((ops::mean(&losses)?, terms))
    }

    fn teacher_bev(&self, batch: &Batch) -> Result<(&LidarBranch, Tensor)> {
        let (_, teacher) = Self::branch(&self.teacher, "teacher")?;
        let clouds: Vec<&[[f32; 5]]> = batch
            .scenes
            .iter()
            .map(|s| s.views[0].points.as_slice())
            .collect();
        Ok((
            teacher,
            teacher
                .bev(&clouds, batch.lidar_order, &self.device, false)?
                .detach(),
        ))
    }

    fn rad_loss(&self, batch: &Batch) -> Result<Tensor> {
        let camera = Self::branch(&self.camera, "camera branch")?;
        let (teacher, t_bev) = self.teacher_bev(batch)?;
        let (mut bidx, mut xy) = (Vec::new(), Vec::new());
        let starts = Self::points_of(batch, 0, 0, &mut bidx, &mut xy);
        let z_t = teacher.embed(&t_bev, &bidx, &xy, false)?.detach();
        let cam_bev = camera.bev(batch, &self.device)?;
        let z_s = camera.embed(&cam_bev, &bidx, &xy)?;
        let mut losses = Vec::new();
        for (scene, &start) in batch.scenes.iter().zip(&starts) {
            let n = scene.regions.len();
            if n > 0 {
                losses.push(ops::rad(
                    &z_s.narrow(0, start, n)?,
                    &z_t.narrow(0, start, n)?,
                    &scene.regions,
                    &self.cfg.loss,
                )?);
            }
        }
        if losses.is_empty() {
            return Err(Error::InvalidArgument(
                "no scene of the batch has sampled points".into(),
            ));
        }
        ops::mean(&losses)
    }

    fn bevdistill_loss(&self, batch: &Batch) -> Result<Tensor> {
        let camera = Self::branch(&self.camera, "camera branch")?;
        let adapter = Self::branch(&camera.adapter, "bevdistill adapter")?;
        let (_, t_bev) = self.teacher_bev(batch)?;
        let student = adapter.forward(&camera.bev(batch, &self.device)?)?; // (b, c_lidar, x_s, y_s)
        let [nx, ny] = camera.dims;
        let (_, _, tx, ty) = t_bev.dims4()?;
        let teacher = if (tx, ty) == (nx, ny) {
            t_bev
        } else if tx % nx == 0 && ty % ny == 0 && tx / nx == ty / ny {
            t_bev.avg_pool2d(tx / nx)?
        } else {
            return Err(Error::InvalidArgument(format!(
                "bevdistill: teacher BEV {tx}x{ty} is not an integer multiple of the camera BEV {nx}x{ny}"
            )));
        };
        let d = &self.cfg.loss.bevdistill;
        let mut weights = Vec::with_capacity(batch.scenes.len() * nx * ny);
        for scene in &batch.scenes {
            weights.extend(foreground_weights(
                &scene.boxes,
                &camera.frame,
                nx,
                ny,
                d.min_overlap,
                d.min_radius_cells,
            ));
        }
        ops::bevdistill(&student, &teacher, &weights, &self.cfg.loss)
    }
}
