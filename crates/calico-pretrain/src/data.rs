//! The data path: keyframes with region ids, the per-stage typed batches, and the seed derivation that makes a
//! batch a pure function of `(seed, stage, epoch, batch)`.
//!
//! [`PretrainData`] opens the dataset of `data.format` (nuScenes or Waymo, through
//! [`calico_data::open_dataset`]) and its [`RegionCache`]; [`PretrainData::keyframe`] loads one [`Keyframe`]
//! (points in the keyframe LiDAR frame, the vehicle frame for Waymo, one region id per keyframe point).
//! [`build_batch`] turns the keyframes of one batch into a [`Batch`]: augmented views, sampled points, warped
//! images and the camera geometry (any number of cameras: six for nuScenes, five for Waymo). Nothing in a batch
//! depends on which thread built it or when.

use calico_contrast::{BevBox, SamplerConfig, Shortfall, random_grid_regions, sample_points};
use calico_data::{
    AnyDataset, CameraFrame, DatasetKind, DatasetSpec, LoadOptions, SceneDataset, open_dataset,
};
use calico_geometry::{BevAugmentation, Box3d};
use calico_models::lidar::PointOrder;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::config::{PretrainConfig, Stage};
use crate::error::{Error, Result};
use crate::regions::{PoolReport, RegionCache, kept_ids};
use calico_images::{ImageBatch, SampleImages, augment_images};

/// The region ids [`PretrainData::keyframe`] gives the points.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RegionIds {
    /// The pooled ids of the region cache.
    Pooled,
    /// -1 for every point (methods that use no regions).
    SemanticLess,
}

/// Whether [`PretrainData::keyframe`] loads the camera images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraImages {
    /// Load and decode them.
    Load,
    /// Leave them out.
    Skip,
}

/// One keyframe as the pre-training needs it.
#[derive(Debug, Clone)]
pub struct Keyframe {
    /// The sample token.
    pub token: String,
    /// Points `[x, y, z, intensity, time_lag_s]` in the keyframe LiDAR frame, keyframe sweep first.
    pub points: Vec<[f32; 5]>,
    /// Region id of each of the first `regions.len()` (keyframe) points; sweep points have none (-1).
    pub regions: Vec<i32>,
    /// Camera images with calibration (empty when not loaded).
    pub cameras: Vec<CameraFrame>,
    /// Ground-truth boxes in the keyframe LiDAR frame (used only by the BEVDistill baseline's masks).
    pub boxes: Vec<Box3d>,
}

/// The keyframes of a run and their region ids.
#[derive(Debug)]
pub struct PretrainData {
    dataset: AnyDataset,
    samples: Vec<usize>,
    cache: RegionCache,
    sweeps: usize,
    min_distance_m: f32,
}

impl PretrainData {
    /// Opens the dataset of `cfg.data` and the region cache of `cfg.pooling`.
    pub fn open(cfg: &PretrainConfig) -> Result<Self> {
        let dataset = open_dataset(&DatasetSpec {
            kind: cfg.data.format,
            root: cfg.data.root.clone(),
            version: cfg.data.version.clone(),
            split: None,
            load: LoadOptions {
                sweeps: cfg.data.sweeps,
                min_distance_m: cfg.data.min_distance_m,
                load_images: false,
            },
        })?;
        let mut samples: Vec<usize> = (0..dataset.len()).collect();
        if let Some(n) = cfg.data.limit {
            samples.truncate(n);
        }
        if samples.is_empty() {
            return Err(Error::InvalidArgument(format!(
                "dataset {} has no keyframes",
                cfg.data.root.display()
            )));
        }
        let cache = RegionCache::open(&cfg.pool_cache_root(), &cfg.pooling)?;
        Ok(Self {
            dataset,
            samples,
            cache,
            sweeps: cfg.data.sweeps,
            min_distance_m: cfg.data.min_distance_m,
        })
    }

    /// Number of keyframes.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether there are no keyframes (never true for an opened dataset).
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The format of the dataset.
    pub fn kind(&self) -> DatasetKind {
        self.dataset.kind()
    }

    /// The region cache.
    pub fn cache(&self) -> &RegionCache {
        &self.cache
    }

    /// Pools every keyframe missing from the cache.
    pub fn ensure_regions(&self) -> Result<PoolReport> {
        self.cache.ensure(&self.dataset, &self.samples)
    }

    /// Pools the keyframes of rank `rank`'s share among `world` ranks that are missing from the cache: keyframes
    /// `rank`, `rank + world`, `rank + 2 world`, ... (shares differ by at most one keyframe, and each spans the
    /// scenes). Ranks pooling their shares at once fill one shared cache, whose region files are written
    /// atomically. A `rank` outside `0..world` is refused.
    pub fn ensure_regions_share(&self, rank: usize, world: usize) -> Result<PoolReport> {
        if rank >= world {
            return Err(Error::InvalidArgument(format!(
                "pooling share of rank {rank} among {world} ranks"
            )));
        }
        let share: Vec<usize> = self.samples.iter().skip(rank).step_by(world).copied().collect();
        self.cache.ensure(&self.dataset, &share)
    }

    /// Loads keyframe `index` (0-based among the run's keyframes); [`RegionIds::Pooled`] reads the pooled ids
    /// (computing them if absent), [`RegionIds::SemanticLess`] gives every point -1.
    pub fn keyframe(&self, index: usize, regions: RegionIds, images: CameraImages) -> Result<Keyframe> {
        let with_regions = regions == RegionIds::Pooled;
        let sample = *self.samples.get(index).ok_or_else(|| {
            Error::InvalidArgument(format!("keyframe {index} of {} requested", self.samples.len()))
        })?;
        let options = LoadOptions {
            sweeps: self.sweeps,
            min_distance_m: self.min_distance_m,
            load_images: images == CameraImages::Load,
        };
        let (s, stored) = if with_regions {
            let (s, stored) = self.dataset.sample_and_stored(sample, &options)?;
            (s, Some(stored))
        } else {
            (self.dataset.sample(sample, &options)?, None)
        };
        let regions = if let Some(stored) = stored {
            let file_ids = self.cache.regions(&stored)?;
            let ids = kept_ids(&file_ids, &stored, self.min_distance_m);
            if ids.len() != s.keyframe_points {
                return Err(Error::RegionCache {
                    path: self.cache.dir().to_path_buf(),
                    reason: format!(
                        "keyframe {} keeps {} points but {} ids",
                        s.token,
                        s.keyframe_points,
                        ids.len()
                    ),
                });
            }
            ids
        } else {
            vec![-1; s.keyframe_points]
        };
        let points = s
            .lidar
            .points
            .iter()
            .map(|p| [p.x_m, p.y_m, p.z_m, p.intensity, p.time_lag_s])
            .collect();
        let boxes = s.annotations.iter().map(|a| a.box_in_lidar).collect();
        Ok(Keyframe {
            token: s.token,
            points,
            regions,
            cameras: s.cameras,
            boxes,
        })
    }
}

/// One augmented view of a scene.
#[derive(Debug, Clone)]
pub struct View {
    /// The augmented points (network input).
    pub points: Vec<[f32; 5]>,
    /// Augmented `(x, y)` of the sampled points, in sample order.
    pub sampled_xy_m: Vec<[f32; 2]>,
    /// The augmentation.
    pub aug: BevAugmentation,
}

/// One scene of a batch.
#[derive(Debug, Clone)]
pub struct SceneItem {
    /// The sample token.
    pub token: String,
    /// Two views (two-view stages) or one (T3, distillation stages).
    pub views: Vec<View>,
    /// Region id of each sampled point (-1 semantic-less); grid-cell ids for PLRC-grid.
    pub regions: Vec<i32>,
    /// Ground-truth boxes in BEV after the view's augmentation (BEVDistill only; empty otherwise).
    pub boxes: Vec<BevBox>,
}

/// One typed batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Epoch (0-based).
    pub epoch: u64,
    /// Batch index within the epoch.
    pub index: u64,
    /// The scenes.
    pub scenes: Vec<SceneItem>,
    /// Images (stages that need them).
    pub images: Option<ImageBatch>,
    /// The order the LiDAR voxelisation visits every cloud of the batch in: a shuffle seeded by
    /// `lidar_order` (BEVFusion's `PointShuffle`; only VoxelNet reads it).
    pub lidar_order: PointOrder,
}

/// The point order of batch `index` of `epoch` in `stage`: a seeded shuffle, from its own seed (the batch
/// generator's draws are unchanged).
pub fn lidar_order(seed: u64, stage: Stage, epoch: u64, index: u64) -> PointOrder {
    PointOrder::shuffled(calico_train::derive_seed(
        seed,
        &[stage.id(), 0x5A0F, epoch, index],
    ))
}

/// The generator of batch `index` of `epoch` in `stage` ([`calico_train::batch_rng`] on the stage's tag).
/// Checkpoints store its position, so a resumed run can check it.
pub fn batch_rng(seed: u64, stage: Stage, epoch: u64, index: u64) -> ChaCha8Rng {
    calico_train::batch_rng(seed, &[stage.id()], epoch, index)
}

/// The keyframe order of `epoch` in `stage`: a seeded permutation ([`calico_train::epoch_order`]).
pub fn epoch_order(seed: u64, stage: Stage, epoch: u64, n: usize) -> Vec<usize> {
    calico_train::epoch_order(seed, &[stage.id(), 0xE90C], epoch, n)
}

/// Batches per epoch (the last incomplete batch is dropped).
pub fn steps_per_epoch(n_keyframes: usize, batch_size: usize) -> Result<u64> {
    Ok(calico_train::steps_per_epoch(n_keyframes, batch_size)?)
}

/// Builds the batch of optimizer step `step` of `stage` (a pure function of its arguments).
pub fn build_batch(data: &PretrainData, cfg: &PretrainConfig, stage: Stage, step: u64) -> Result<Batch> {
    build_shard(data, cfg, stage, step, 0..cfg.stage(stage).batch_size)
}

/// Builds positions `shard` of the global batch of step `step` of `stage` (a data-parallel rank's share):
/// the same keyframes, augmentations and point order as those positions of [`build_batch`]'s batch, since
/// every sample's generator is drawn from the batch generator in global position order.
pub fn build_shard(
    data: &PretrainData,
    cfg: &PretrainConfig,
    stage: Stage,
    step: u64,
    shard: std::ops::Range<usize>,
) -> Result<Batch> {
    let b = cfg.stage(stage).batch_size;
    if shard.start >= shard.end || shard.end > b {
        return Err(Error::InvalidArgument(format!(
            "positions {shard:?} are not a share of a batch of {b}"
        )));
    }
    let per_epoch = steps_per_epoch(data.len(), b)?;
    let (epoch, index) = (step / per_epoch, step % per_epoch);
    let order = epoch_order(cfg.seed, stage, epoch, data.len());
    let start = index as usize * b;
    let ids = &order[start..start + b];
    let mut rng = batch_rng(cfg.seed, stage, epoch, index);
    let seeds: Vec<u64> = ids.iter().map(|_| rng.next_u64()).collect();
    let items: Vec<(SceneItem, Option<SampleImages>)> = ids[shard.clone()]
        .par_iter()
        .zip(&seeds[shard.clone()])
        .map(|(&i, &s)| build_scene(data, cfg, stage, i, s))
        .collect::<Result<_>>()?;
    let mut scenes = Vec::with_capacity(shard.len());
    let mut images = Vec::new();
    for (scene, imgs) in items {
        scenes.push(scene);
        images.extend(imgs);
    }
    let images = ImageBatch::stack(images)?;
    Ok(Batch {
        epoch,
        index,
        scenes,
        images,
        lidar_order: lidar_order(cfg.seed, stage, epoch, index).from_position(shard.start),
    })
}

fn build_scene(
    data: &PretrainData,
    cfg: &PretrainConfig,
    stage: Stage,
    index: usize,
    seed: u64,
) -> Result<(SceneItem, Option<SampleImages>)> {
    let region_free = matches!(stage, Stage::PointContrast | Stage::PlrcGrid);
    let regions = match region_free {
        true => RegionIds::SemanticLess,
        false => RegionIds::Pooled,
    };
    let images = match stage.needs_images() {
        true => CameraImages::Load,
        false => CameraImages::Skip,
    };
    let kf = data.keyframe(index, regions, images)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Region-free baselines sample uniformly over the keyframe points (no pooling information).
    let sampled = if region_free {
        let n = cfg.sampler.n_rich + cfg.sampler.n_less;
        let all_less = vec![-1; kf.regions.len()];
        sample_points(
            &all_less,
            &SamplerConfig {
                n_rich: 0,
                n_less: n,
                shortfall: Shortfall::UseAll,
            },
            rng.next_u64(),
        )?
    } else {
        sample_points(&kf.regions, &cfg.sampler, rng.next_u64())?
    };
    let n_views = if stage.is_distillation() { 1 } else { 2 };
    let aug_cfg = if stage.is_distillation() {
        &cfg.data.t3
    } else {
        &cfg.data.views
    };
    let mut views = Vec::with_capacity(n_views);
    for _ in 0..n_views {
        let aug = aug_cfg.sample(&mut rng)?;
        views.push(augmented_view(&kf.points, &sampled.indices, aug)?);
    }
    let regions = if stage == Stage::PlrcGrid {
        let xy: Vec<[f32; 2]> = sampled
            .indices
            .iter()
            .map(|&i| xy_of(&kf.points[i as usize]))
            .collect();
        let (x_range_m, y_range_m) = cfg.lidar.xy_range_m()?;
        random_grid_regions(
            &xy,
            x_range_m,
            y_range_m,
            cfg.loss.plrc_grid.cells_per_axis,
            rng.next_u64(),
        )?
    } else {
        sampled.regions.clone()
    };
    let boxes = if stage == Stage::BevDistill {
        let aug = views[0].aug;
        kf.boxes
            .iter()
            .map(|b| {
                let b = aug.apply_to_box(b);
                BevBox {
                    center_xy_m: [b.center.x, b.center.y],
                    length_m: b.size_wlh_m[1],
                    width_m: b.size_wlh_m[0],
                    yaw_rad: b.yaw_rad,
                }
            })
            .collect()
    } else {
        Vec::new()
    };
    let images = if stage.needs_images() {
        Some(scene_images(cfg, &kf.cameras, &views[0].aug, &mut rng)?)
    } else {
        None
    };
    Ok((
        SceneItem {
            token: kf.token,
            views,
            regions,
            boxes,
        },
        images,
    ))
}

fn xy_of(p: &[f32; 5]) -> [f32; 2] {
    [p[0], p[1]]
}

fn augmented_view(points: &[[f32; 5]], sampled: &[u32], aug: BevAugmentation) -> Result<View> {
    let mut flat: Vec<f32> = points.iter().flatten().copied().collect();
    aug.apply_to_points(&mut flat, 5)?;
    let points: Vec<[f32; 5]> = flat
        .chunks_exact(5)
        .map(|c| [c[0], c[1], c[2], c[3], c[4]])
        .collect();
    let sampled_xy_m = sampled.iter().map(|&i| xy_of(&points[i as usize])).collect();
    Ok(View {
        points,
        sampled_xy_m,
        aug,
    })
}

/// Augments and normalises every camera image of a scene and records the geometry LSS needs.
fn scene_images(
    cfg: &PretrainConfig,
    cameras: &[CameraFrame],
    bev_aug: &BevAugmentation,
    rng: &mut ChaCha8Rng,
) -> Result<SampleImages> {
    if cameras.is_empty() {
        return Err(Error::InvalidArgument(
            "the stage needs camera images but the keyframe has none".into(),
        ));
    }
    let [w, h] = cfg.data.image.final_size_wh_px;
    let (w, h) = (w as usize, h as usize);
    if [h, w] != cfg.camera.vtransform.image_size_hw_px {
        return Err(Error::InvalidArgument(format!(
            "data.image.final_size_wh_px {:?} does not match camera.vtransform.image_size_hw_px {:?} (h, w)",
            cfg.data.image.final_size_wh_px, cfg.camera.vtransform.image_size_hw_px
        )));
    }
    Ok(augment_images(cameras, &cfg.data.image, bev_aug, rng)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_rngs_are_distinct_and_reproducible() {
        let a: Vec<u64> = (0..4)
            .map(|_| batch_rng(7, Stage::Prc, 1, 2).next_u64())
            .collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        let b = batch_rng(7, Stage::Prc, 1, 3).next_u64();
        let c = batch_rng(7, Stage::Prc, 2, 2).next_u64();
        let d = batch_rng(7, Stage::Rad, 1, 2).next_u64();
        assert!(a[0] != b && a[0] != c && a[0] != d && b != c);
        let mut o = epoch_order(1, Stage::Prc, 0, 10);
        assert_ne!(o, epoch_order(1, Stage::Prc, 1, 10));
        o.sort_unstable();
        assert_eq!(o, (0..10).collect::<Vec<_>>());
        assert!(steps_per_epoch(3, 4).is_err());
        assert_eq!(steps_per_epoch(9, 4).unwrap(), 2);
    }
}
