//! The labelled data path: the label-fraction keyframes, the typed training batches (a pure function of
//! `(seed, epoch, batch index)`), and the model inputs and targets built from [`Sample`]s.
//!
//! Training batches apply one BEVFusion global augmentation per keyframe to its points, its boxes, the camera
//! geometry and (segmentation) its map target; the images get their own random resize / crop / flip / rotate,
//! undone by the LSS geometry. Only the fraction's own keyframes are ever loaded, and there is no ground-truth
//! paste, so no annotation from outside the fraction can reach the model.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use calico_data::nuscenes::{NuScenes, NuScenesSplit};
use calico_data::{AnyDataset, ClassLabel, DatasetKind, DatasetSpec, LoadOptions, Sample, SceneDataset};
use calico_geometry::camera::ImageAugmentationConfig;
use calico_geometry::{BevAugmentation, BevGrid};
pub use calico_images::ImageBatch;
use calico_images::{SampleImages, augment_images};
use calico_models::config::{BevFusionConfig, NUSCENES_CLASSES};
use calico_models::heads::GtBox;
use calico_models::lidar::{OutGrid, PointOrder};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::config::{FinetuneConfig, Task};
use crate::error::{Error, Result};

/// The labelled keyframes of a run: every `round(1/fraction)`-th scene (nuScenes) or segment (Waymo) of the
/// training split, opened through [`calico_data::open_dataset`].
///
/// `S` is the keyframe source: [`AnyDataset`] (either format; what [`crate::run`] trains on, from
/// [`FinetuneData::open_any`]) or a nuScenes [`NuScenesSplit`] ([`FinetuneData::open`], with
/// [`FinetuneData::split`] for the scene tables).
#[derive(Debug)]
pub struct FinetuneData<S = AnyDataset> {
    split: S,
    cache: Option<Mutex<HashMap<usize, Arc<Sample>>>>,
}

/// A source of labelled keyframes for [`FinetuneData`]: a [`SceneDataset`] that names its sequences and, for
/// nuScenes, rasterises map targets.
pub trait LabelSource: SceneDataset + std::fmt::Debug {
    /// The format.
    fn format(&self) -> DatasetKind;
    /// The names of its sequences (nuScenes scenes, Waymo segment contexts), in dataset order.
    fn sequence_names(&self) -> Vec<String>;
    /// The BEVFusion map target of keyframe `index` (see [`map_target`]); refused for Waymo, which has no map.
    fn map_target_of(
        &self,
        index: usize,
        sample: &Sample,
        aug: &BevAugmentation,
        grid: &OutGrid,
    ) -> Result<Vec<u8>>;
}

impl LabelSource for NuScenesSplit {
    fn format(&self) -> DatasetKind {
        DatasetKind::NuScenes
    }

    fn sequence_names(&self) -> Vec<String> {
        let t = self.nuscenes().tables();
        self.scenes().iter().map(|&s| t.scene[s].name.clone()).collect()
    }

    fn map_target_of(
        &self,
        index: usize,
        sample: &Sample,
        aug: &BevAugmentation,
        grid: &OutGrid,
    ) -> Result<Vec<u8>> {
        let s = *self.sample_indices().get(index).ok_or_else(|| {
            Error::InvalidArgument(format!("keyframe {index} of a split of {} keyframes", self.len()))
        })?;
        map_target(self.nuscenes(), s, sample, aug, grid)
    }
}

impl LabelSource for AnyDataset {
    fn format(&self) -> DatasetKind {
        self.kind()
    }

    fn sequence_names(&self) -> Vec<String> {
        match self {
            AnyDataset::NuScenes(split) => split.sequence_names(),
            AnyDataset::Waymo(ds) => ds.segment_files().map(segment_name).collect(),
        }
    }

    fn map_target_of(
        &self,
        index: usize,
        sample: &Sample,
        aug: &BevAugmentation,
        grid: &OutGrid,
    ) -> Result<Vec<u8>> {
        match self {
            AnyDataset::NuScenes(split) => split.map_target_of(index, sample, aug, grid),
            AnyDataset::Waymo(_) => Err(Error::InvalidArgument(
                "the Waymo Open Dataset has no map, so there is no BEV map target".into(),
            )),
        }
    }
}

/// The context name of a Waymo segment file (`segment-<context>_with_camera_labels.tfrecord`), else its stem.
fn segment_name(path: &std::path::Path) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let s = stem.strip_prefix("segment-").unwrap_or(&stem);
    s.strip_suffix("_with_camera_labels").unwrap_or(s).to_string()
}

/// The load options of a model: the config's sweeps and close-point radius, images when it has a camera.
pub fn load_options(cfg: &FinetuneConfig) -> LoadOptions {
    LoadOptions {
        sweeps: cfg.data.sweeps,
        min_distance_m: cfg.data.min_distance_m,
        load_images: cfg.model.camera.is_some(),
    }
}

/// The [`DatasetSpec`] of split `split` of `root` in `cfg`'s format (a Waymo split `""` is the root itself).
pub fn dataset_spec(cfg: &FinetuneConfig, root: &std::path::Path, split: &str) -> DatasetSpec {
    let split = match cfg.data.format {
        DatasetKind::Waymo if split.is_empty() => None,
        _ => Some(split.to_string()),
    };
    DatasetSpec {
        kind: cfg.data.format,
        root: root.to_path_buf(),
        version: cfg.data.version.clone(),
        split,
        load: load_options(cfg),
    }
}

impl FinetuneData<AnyDataset> {
    /// Opens the training split of `cfg` in its `data.format` and takes its label fraction (whole scenes or
    /// segments).
    pub fn open_any(cfg: &FinetuneConfig) -> Result<Self> {
        let spec = dataset_spec(cfg, &cfg.data.root, &cfg.data.train_split);
        let split = calico_data::open_dataset(&spec)?.label_fraction(cfg.fraction)?;
        Self::new(split, cfg)
    }
}

impl FinetuneData<NuScenesSplit> {
    /// Opens the training split of a nuScenes `cfg` and takes its label fraction (as [`FinetuneData::open_any`];
    /// a Waymo config is refused).
    pub fn open(cfg: &FinetuneConfig) -> Result<Self> {
        match FinetuneData::open_any(cfg)? {
            FinetuneData {
                split: AnyDataset::NuScenes(split),
                cache,
            } => Ok(Self { split, cache }),
            FinetuneData { .. } => Err(Error::InvalidArgument(format!(
                "FinetuneData::open opens nuScenes splits; data.format is {} (use FinetuneData::open_any)",
                cfg.data.format.name()
            ))),
        }
    }

    /// The fraction's split (its scenes, keyframes and dataset).
    pub fn split(&self) -> &NuScenesSplit {
        &self.split
    }
}

impl<S: LabelSource> FinetuneData<S> {
    fn new(split: S, cfg: &FinetuneConfig) -> Result<Self> {
        if split.is_empty() {
            return Err(Error::InvalidArgument(format!(
                "split {:?} of {} has no keyframes at fraction {}",
                cfg.data.train_split,
                cfg.data.root.display(),
                cfg.fraction
            )));
        }
        Ok(Self {
            split,
            cache: cfg.data.cache_samples.then(|| Mutex::new(HashMap::new())),
        })
    }

    /// Number of labelled keyframes.
    pub fn len(&self) -> usize {
        self.split.len()
    }

    /// Whether there are none (never true for an opened fraction).
    pub fn is_empty(&self) -> bool {
        self.split.is_empty()
    }

    /// The keyframe source of the fraction.
    pub fn source(&self) -> &S {
        &self.split
    }

    /// The format of the data.
    pub fn format(&self) -> DatasetKind {
        self.split.format()
    }

    /// The scene (nuScenes) or segment (Waymo) names of the fraction, in dataset order.
    pub fn scene_names(&self) -> Vec<String> {
        self.split.sequence_names()
    }

    /// Keyframe `index` of the fraction (from the in-memory cache when enabled).
    pub fn sample(&self, index: usize) -> Result<Arc<Sample>> {
        if let Some(cache) = &self.cache {
            if let Some(s) = cache.lock().ok().and_then(|c| c.get(&index).cloned()) {
                return Ok(s);
            }
            let s = Arc::new(self.split.get(index)?);
            if let Ok(mut c) = cache.lock() {
                c.insert(index, s.clone());
            }
            return Ok(s);
        }
        Ok(Arc::new(self.split.get(index)?))
    }
}

/// The model inputs of a batch (training or evaluation).
#[derive(Debug, Clone)]
pub struct InputBatch {
    /// Sample tokens.
    pub tokens: Vec<String>,
    /// Points per sample, in the (augmented) LiDAR frame.
    pub points: Vec<Vec<[f32; 5]>>,
    /// Images (models with a camera).
    pub images: Option<ImageBatch>,
    /// The order the LiDAR voxelisation visits the clouds in: [`lidar_order`] in training (BEVFusion's
    /// `PointShuffle`; only VoxelNet reads it), as given at evaluation.
    pub lidar_order: PointOrder,
}

/// The point order of training batch `index` of `epoch`: a seeded shuffle with its own seed, so the batch
/// generator's draws are those of a run without it.
pub fn lidar_order(seed: u64, epoch: u64, index: u64) -> PointOrder {
    PointOrder::shuffled(calico_train::derive_seed(seed, &[0xF17E, 0x5A0F, epoch, index]))
}

/// One typed training batch.
#[derive(Debug, Clone)]
pub struct TrainBatch {
    /// Epoch (0-based).
    pub epoch: u64,
    /// Batch index within the epoch.
    pub index: u64,
    /// Indexes of the batch's keyframes within the fraction.
    pub keyframes: Vec<usize>,
    /// Model inputs.
    pub input: InputBatch,
    /// Ground-truth boxes per sample (detection), augmented, labels as [`class_index`] numbers them.
    pub boxes: Vec<Vec<GtBox>>,
    /// Map masks `(b, 6, nx, ny)` row-major as 0/1 floats (segmentation), augmented.
    pub map: Option<Vec<f32>>,
}

/// Batches per epoch (the last incomplete batch is dropped).
pub fn steps_per_epoch(n: usize, batch_size: usize) -> Result<u64> {
    Ok(calico_train::steps_per_epoch(n, batch_size)?)
}

/// Total optimizer steps of a run of `cfg` on `n` labelled keyframes: the epochs, raised until
/// `train.min_steps` is reached, capped by `train.max_steps`. Returns `(steps per epoch, total steps)`.
pub fn schedule_steps(cfg: &FinetuneConfig, n: usize) -> Result<(u64, u64)> {
    let per_epoch = steps_per_epoch(n, cfg.train.batch_size)?;
    let epochs = (cfg.train.epochs as u64).max(cfg.train.min_steps.div_ceil(per_epoch));
    let full = per_epoch * epochs;
    Ok((per_epoch, cfg.train.max_steps.map_or(full, |m| m.min(full))))
}

/// The keyframe order of `epoch`: a seeded permutation ([`calico_train::epoch_order`]).
pub fn epoch_order(seed: u64, epoch: u64, n: usize) -> Vec<usize> {
    calico_train::epoch_order(seed, &[0xF17E], epoch, n)
}

/// The generator of batch `index` of `epoch` ([`calico_train::batch_rng`]).
pub fn batch_rng(seed: u64, epoch: u64, index: u64) -> ChaCha8Rng {
    calico_train::batch_rng(seed, &[0xF17E, 0xBA7C], epoch, index)
}

/// Builds the batch of optimizer step `step` (a pure function of the config, the data and `step`).
pub fn build_batch<S: LabelSource>(
    data: &FinetuneData<S>,
    cfg: &FinetuneConfig,
    step: u64,
) -> Result<TrainBatch> {
    build_shard(data, cfg, step, 0..cfg.train.batch_size)
}

/// Builds positions `shard` of the batch of step `step` (a data-parallel rank's share): the same keyframes,
/// augmentations and point order as those positions of [`build_batch`]'s batch, since every sample's
/// generator is drawn from the batch generator in global position order.
pub fn build_shard<S: LabelSource>(
    data: &FinetuneData<S>,
    cfg: &FinetuneConfig,
    step: u64,
    shard: std::ops::Range<usize>,
) -> Result<TrainBatch> {
    let b = cfg.train.batch_size;
    if shard.start >= shard.end || shard.end > b {
        return Err(Error::InvalidArgument(format!(
            "positions {shard:?} are not a share of a batch of {b}"
        )));
    }
    let per_epoch = steps_per_epoch(data.len(), b)?;
    let (epoch, index) = (step / per_epoch, step % per_epoch);
    let order = epoch_order(cfg.seed, epoch, data.len());
    let start = index as usize * b;
    let mut rng = batch_rng(cfg.seed, epoch, index);
    let seeds: Vec<u64> = (0..b).map(|_| rng.next_u64()).collect();
    let ids: Vec<usize> = order[start + shard.start..start + shard.end].to_vec();
    let items: Vec<TrainItem> = ids
        .par_iter()
        .zip(&seeds[shard.clone()])
        .map(|(&i, &s)| train_item(data, cfg, i, s))
        .collect::<Result<_>>()?;
    let n = ids.len();
    let mut tokens = Vec::with_capacity(n);
    let mut points = Vec::with_capacity(n);
    let mut boxes = Vec::with_capacity(n);
    let mut map: Option<Vec<f32>> = None;
    let mut images: Vec<SampleImages> = Vec::new();
    for it in items {
        tokens.push(it.token);
        points.push(it.points);
        boxes.push(it.boxes);
        if let Some(m) = it.map {
            map.get_or_insert_with(Vec::new)
                .extend(m.iter().map(|&v| f32::from(v)));
        }
        images.extend(it.images);
    }
    Ok(TrainBatch {
        epoch,
        index,
        keyframes: ids,
        input: InputBatch {
            tokens,
            points,
            images: ImageBatch::stack(images)?,
            lidar_order: lidar_order(cfg.seed, epoch, index).from_position(shard.start),
        },
        boxes,
        map,
    })
}

struct TrainItem {
    token: String,
    points: Vec<[f32; 5]>,
    boxes: Vec<GtBox>,
    map: Option<Vec<u8>>,
    images: Option<SampleImages>,
}

fn train_item<S: LabelSource>(
    data: &FinetuneData<S>,
    cfg: &FinetuneConfig,
    index: usize,
    seed: u64,
) -> Result<TrainItem> {
    let sample = data.sample(index)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let aug = cfg.data.augmentation.sample(&mut rng)?;
    let points = augmented_points(&sample, &aug)?;
    let boxes = match cfg.task {
        Task::Detection => gt_boxes(&sample, &aug, &cfg.model)?,
        Task::Segmentation => Vec::new(),
    };
    let map = match (cfg.task, &cfg.model.heads.map) {
        (Task::Segmentation, Some(head)) => {
            Some(
                data.split
                    .map_target_of(index, &sample, &aug, &head.output_grid)?,
            )
        }
        _ => None,
    };
    let images = match &cfg.model.camera {
        Some(_) => Some(sample_images(&sample, &cfg.data.image_train, &aug, &mut rng)?),
        None => None,
    };
    Ok(TrainItem {
        token: sample.token.clone(),
        points,
        boxes,
        map,
        images,
    })
}

/// The points of a sample as `[x, y, z, intensity, time_lag_s]`, augmented.
pub fn augmented_points(sample: &Sample, aug: &BevAugmentation) -> Result<Vec<[f32; 5]>> {
    let mut flat = sample.lidar.as_flat().to_vec();
    aug.apply_to_points(&mut flat, 5)?;
    Ok(flat
        .chunks_exact(5)
        .map(|c| [c[0], c[1], c[2], c[3], c[4]])
        .collect())
}

/// The head index of a sample annotation's class within its dataset's class set: a nuScenes class in
/// BEVFusion's order ([`NUSCENES_CLASSES`]), a Waymo class in [`crate::WAYMO_CLASSES`] order (`None` for
/// signs). Each dataset's samples carry only its own labels, and `FinetuneConfig`'s [`validate`](calico_train::RunConfig::validate) checks that the
/// head predicts as many classes as the format has.
pub fn class_index(label: &ClassLabel) -> Option<usize> {
    match label {
        ClassLabel::Detection(c) => NUSCENES_CLASSES.iter().position(|n| *n == c.name()),
        ClassLabel::Waymo(c) => crate::waymo::waymo_class_index(*c),
    }
}

/// The training boxes of a sample: the dataset's classes with at least one LiDAR point (the devkit infos'
/// `valid_flag`), augmented, whose centres lie inside the LiDAR grid (BEVFusion's `ObjectRangeFilter`);
/// unknown (NaN) velocities become 0, as mmdet3d does.
pub fn gt_boxes(sample: &Sample, aug: &BevAugmentation, model: &BevFusionConfig) -> Result<Vec<GtBox>> {
    let (xr, yr) = model_range(model)?;
    let mut out = Vec::with_capacity(sample.annotations.len());
    for a in &sample.annotations {
        let Some(label) = class_index(&a.label) else {
            continue;
        };
        if a.num_lidar_pts == 0 {
            continue;
        }
        let mut bbox = aug.apply_to_box(&a.box_in_lidar);
        for v in &mut bbox.velocity_mps {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
        let (x, y) = (bbox.center.x, bbox.center.y);
        if x >= xr[0] && x < xr[1] && y >= yr[0] && y < yr[1] {
            out.push(GtBox { bbox, label });
        }
    }
    Ok(out)
}

fn model_range(model: &BevFusionConfig) -> Result<([f32; 2], [f32; 2])> {
    if let Some(l) = &model.lidar {
        return Ok(l.xy_range_m()?);
    }
    if let Some(c) = &model.camera {
        let g = &c.vtransform.grid;
        return Ok((
            [g.x_bound_m[0] as f32, g.x_bound_m[1] as f32],
            [g.y_bound_m[0] as f32, g.y_bound_m[1] as f32],
        ));
    }
    Err(Error::InvalidArgument("model has no encoder".into()))
}

/// The BEVFusion map target of a keyframe on `grid` in its BEV-augmented frame, `[class, x, y]` row-major.
///
/// For `p' = F·s·(R·p + t)` (rotation and translation, then scale, then flips), the target at augmented cell
/// centre `c'` is the map at `R⁻¹(F·c'/s − t)`: the map is rasterised on the grid scaled by `1/s` in the frame
/// `U = R·p + t` (an isometry of the LiDAR frame, exact), and flips mirror the cell indexes (the grid is
/// centred). With the identity this is exactly [`NuScenes::map_target`].
pub fn map_target(
    nusc: &NuScenes,
    sample_index: usize,
    sample: &Sample,
    aug: &BevAugmentation,
    grid: &OutGrid,
) -> Result<Vec<u8>> {
    let s = aug.scale;
    if !(s.is_finite() && s > 0.0) {
        return Err(Error::InvalidArgument(format!("augmentation scale {s}")));
    }
    let scaled = BevGrid::new(
        [grid.x_range_m[0] / s, grid.x_range_m[1] / s],
        [grid.y_range_m[0] / s, grid.y_range_m[1] / s],
        grid.cell_m / s,
    )?;
    if scaled.nx() != grid.nx || scaled.ny() != grid.ny {
        return Err(Error::InvalidArgument(format!(
            "map grid {grid:?} scaled by {s} has {}x{} cells",
            scaled.nx(),
            scaled.ny()
        )));
    }
    let t = aug.translation_m.map(f64::from);
    let u_from_lidar = Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), f64::from(aug.rotation_rad)),
    );
    let global_from_u = sample.global_from_lidar() * u_from_lidar.inverse();
    let geometry = nusc.map_geometry(nusc.location_of(sample_index)?)?;
    let target = geometry.rasterize(&global_from_u, &scaled)?;
    let (nx, ny) = (grid.nx, grid.ny);
    if !aug.flip_x && !aug.flip_y {
        return Ok(target.masks);
    }
    let mut out = vec![0u8; target.masks.len()];
    let cells = nx * ny;
    for (c, chunk) in out.chunks_exact_mut(cells).enumerate() {
        let src = &target.masks[c * cells..(c + 1) * cells];
        for ix in 0..nx {
            let sx = if aug.flip_x { nx - 1 - ix } else { ix };
            for iy in 0..ny {
                let sy = if aug.flip_y { ny - 1 - iy } else { iy };
                chunk[ix * ny + iy] = src[sx * ny + sy];
            }
        }
    }
    Ok(out)
}

fn sample_images(
    sample: &Sample,
    image: &ImageAugmentationConfig,
    bev_aug: &BevAugmentation,
    rng: &mut ChaCha8Rng,
) -> Result<SampleImages> {
    if sample.cameras.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "the model needs camera images but keyframe {} has none",
            sample.token
        )));
    }
    augment_images(&sample.cameras, image, bev_aug, rng).map_err(Into::into)
}

/// The evaluation inputs of samples: no BEV augmentation, the test-time image resize / crop.
pub fn eval_input(samples: &[Sample], cfg: &FinetuneConfig) -> Result<InputBatch> {
    let id = BevAugmentation::identity();
    let points = samples
        .iter()
        .map(|s| augmented_points(s, &id))
        .collect::<Result<Vec<_>>>()?;
    let images = match &cfg.model.camera {
        Some(_) => {
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let items = samples
                .iter()
                .map(|s| sample_images(s, &cfg.data.image_test, &id, &mut rng))
                .collect::<Result<Vec<_>>>()?;
            ImageBatch::stack(items)?
        }
        None => None,
    };
    Ok(InputBatch {
        tokens: samples.iter().map(|s| s.token.clone()).collect(),
        points,
        images,
        lidar_order: PointOrder::AsGiven,
    })
}
