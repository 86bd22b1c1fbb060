//! Pooling a dataset's keyframes into the region cache as a job (what `cargo xtask pool` runs, and what
//! pre-training runs before its first region-aware stage): per keyframe, the cached ids are read back or the
//! keyframe is pooled and written; statistics, the regions' score against the ground-truth boxes, optional
//! bird's-eye pictures, and the manifest of the whole job.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use calico_cluster::pooling::rejection_names;
use calico_cluster::{PoolingStats, SemanticPooling};
use calico_data::AnyDataset;
use calico_eval::regions::{RegionScore, score_regions};
use calico_geometry::Box3d;
use nalgebra::Point3;
use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::regions::{PoolCache, pool_stored};

/// Which share of the keyframes a process pools: keyframe `k` (in job order) when `k % count == index`, so
/// that `count` processes (an MPI job's ranks, an array job's tasks) pool disjoint shares into one cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This process's share, `0..count`.
    pub index: usize,
    /// The number of shares.
    pub count: usize,
}

impl Shard {
    /// Everything (one share).
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Checks `index < count`.
    pub fn new(index: usize, count: usize) -> Result<Self> {
        if count == 0 || index >= count {
            return Err(Error::InvalidArgument(format!(
                "shard {index}/{count}: the index must be below the count"
            )));
        }
        Ok(Shard { index, count })
    }

    /// The keyframes of `all` in this share.
    pub fn of<T: Copy>(&self, all: &[T]) -> Vec<T> {
        all.iter()
            .enumerate()
            .filter(|(k, _)| k % self.count == self.index)
            .map(|(_, &v)| v)
            .collect()
    }
}

impl std::str::FromStr for Shard {
    type Err = Error;
    /// `i/n`, e.g. `0/4`.
    fn from_str(s: &str) -> Result<Self> {
        let bad = || Error::InvalidArgument(format!("shard `{s}`: expected i/n with i < n, e.g. 0/4"));
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        Shard::new(
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        )
    }
}

/// Whether keyframes already in the cache are pooled again.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Recompute {
    /// Read cached ids back (the default).
    #[default]
    Cached,
    /// Pool every keyframe again and overwrite its file.
    All,
}

/// What a pooling job does besides filling the cache.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoolJob {
    /// Cached keyframes: read back or recomputed.
    pub recompute: Recompute,
    /// Score the regions against the keyframes' boxes.
    pub score: bool,
    /// Draw the first `.1` keyframes of the job as bird's-eye PNGs into the folder `.0`.
    pub pictures: Option<(PathBuf, usize)>,
}

/// One keyframe of a job.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct KeyframePooling {
    /// Pooling statistics (from the ids alone for a cached keyframe: no ground or rejection counts).
    pub stats: PoolingStats,
    /// Whether the ids came from the cache.
    pub cached: bool,
    /// Milliseconds of pooling (0 for a cached keyframe).
    pub pool_ms: f64,
    /// Points of each region.
    pub region_sizes: Vec<usize>,
    /// The regions against the boxes (when asked and the keyframe has boxes).
    pub score: Option<RegionScore>,
}

/// Pools (or reads back) `indices` of `dataset` into `cache` on the rayon pool, calling `done` after each
/// keyframe. A keyframe that fails is reported in the second list (the others still finish).
pub fn pool_keyframes(
    dataset: &AnyDataset,
    indices: &[usize],
    cache: &PoolCache,
    job: &PoolJob,
    done: &(dyn Fn() + Sync),
) -> (Vec<KeyframePooling>, Vec<String>) {
    let errors = Mutex::new(Vec::new());
    let frames: Vec<Option<KeyframePooling>> = indices
        .par_iter()
        .enumerate()
        .map_init(
            || SemanticPooling::new(cache.config().clone()),
            |pooling, (k, &index)| {
                let result = pooling
                    .as_mut()
                    .map_err(|e| Error::InvalidArgument(e.to_string()))
                    .and_then(|p| {
                        let picture = job
                            .pictures
                            .as_ref()
                            .filter(|(_, count)| k < *count)
                            .map(|(dir, _)| dir.as_path());
                        pool_keyframe(dataset, index, p, cache, job, picture)
                    });
                done();
                result
                    .map_err(|e| {
                        if let Ok(mut errs) = errors.lock() {
                            errs.push(e.to_string());
                        }
                    })
                    .ok()
            },
        )
        .collect();
    let mut errors = errors.into_inner().unwrap_or_default();
    if let Some((dir, _)) = &job.pictures
        && let Err(e) = write_picture_events(dir)
    {
        errors.push(e.to_string());
    }
    (frames.into_iter().flatten().collect(), errors)
}

/// The bird's-eye pictures of a job's picture folder (every `*.png`, by name) as TensorBoard images, tagged
/// with their keyframe keys ([`calico_train::OUTPUT_EVENTS`] in the folder).
fn write_picture_events(dir: &Path) -> Result<()> {
    if !dir.is_dir() {
        return Ok(());
    }
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(calico_io::io_err("list", dir))? {
        let name = entry.map_err(calico_io::io_err("list", dir))?.file_name();
        let name = name.to_string_lossy();
        if let Some(stem) = name.strip_suffix(".png")
            && !name.starts_with('.')
        {
            names.push(stem.to_string());
        }
    }
    names.sort();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    Ok(calico_train::write_output_events(dir, 0, &[], &names)?)
}

fn pool_keyframe(
    dataset: &AnyDataset,
    index: usize,
    pooling: &mut SemanticPooling,
    cache: &PoolCache,
    job: &PoolJob,
    picture: Option<&Path>,
) -> Result<KeyframePooling> {
    let stored = dataset.stored_keyframe(index)?;
    let floats = &stored.floats;
    let mut frame = KeyframePooling::default();
    let cached = match job.recompute {
        Recompute::All => None,
        Recompute::Cached => cache.read(&stored.key, stored.len())?,
    };
    let regions = match cached {
        Some(r) => {
            frame.cached = true;
            frame.stats = stats_from_regions(&r);
            r
        }
        None => {
            let t = Instant::now();
            let mut r = Vec::new();
            frame.stats = pool_stored(pooling, floats, &mut r)?;
            frame.pool_ms = t.elapsed().as_secs_f64() * 1e3;
            cache.write(&stored.key, &r)?;
            r
        }
    };
    let k = regions
        .iter()
        .copied()
        .max()
        .map_or(0, |m| (m + 1).max(0) as usize);
    frame.region_sizes = vec![0; k];
    for &r in regions.iter().filter(|&&r| r >= 0) {
        frame.region_sizes[r as usize] += 1;
    }
    let points = || -> Vec<Point3<f32>> {
        floats
            .chunks_exact(5)
            .map(|p| Point3::new(p[0], p[1], p[2]))
            .collect()
    };
    if job.score && !stored.boxes.is_empty() {
        frame.score = Some(score_regions(&points(), &regions, &stored.boxes));
    }
    if let Some(dir) = picture {
        let png = bev_picture_png(&points(), &regions, &stored.boxes)?;
        calico_io::write_atomic(&dir.join(format!("{}.png", stored.key)), &png)?;
    }
    Ok(frame)
}

/// Statistics recoverable from cached region ids alone (ground and rejection counts are not).
fn stats_from_regions(regions: &[i32]) -> PoolingStats {
    let regions_n = regions
        .iter()
        .copied()
        .max()
        .map_or(0, |m| (m + 1).max(0) as usize);
    PoolingStats {
        points: regions.len(),
        regions: regions_n,
        region_points: regions.iter().filter(|&&r| r >= 0).count(),
        ..PoolingStats::default()
    }
}

/// The manifest of a job (`manifest.json`): counts and statistics over its keyframes. Means and medians of
/// nothing are `null`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoolManifest {
    /// The dataset root.
    pub root: String,
    /// Its format.
    pub dataset: &'static str,
    /// Its version (nuScenes).
    pub version: Option<String>,
    /// The cache folder.
    pub cache_dir: String,
    /// The pooling config's hash (hex).
    pub params_hash: String,
    /// Keyframes asked for.
    pub keyframes: usize,
    /// Keyframes pooled or read back.
    pub pooled: usize,
    /// Of those, pooled now.
    pub computed: usize,
    /// Of those, read from the cache.
    pub cached: usize,
    /// Keyframes that failed.
    pub failed: usize,
    /// Wall time of the job, seconds.
    pub wall_s: f64,
    /// Pooling milliseconds per computed keyframe.
    pub pool_ms_per_keyframe_mean: Option<f64>,
    /// Their median.
    pub pool_ms_per_keyframe_median: Option<f64>,
    /// DBSCAN clusters per computed keyframe.
    pub dbscan_clusters_per_frame_mean_computed_frames: Option<f64>,
    /// Ground share of the in-range points of the computed keyframes.
    pub ground_fraction_of_in_range_computed_frames: Option<f64>,
    /// Regions per keyframe.
    pub regions_per_frame_mean: Option<f64>,
    /// Their median.
    pub regions_per_frame_median: Option<f64>,
    /// Points per region.
    pub points_per_region_mean: Option<f64>,
    /// Their median.
    pub points_per_region_median: Option<f64>,
    /// Share of the points with a region id.
    pub semantic_rich_fraction: Option<f64>,
    /// Clusters dropped by each filter, over the computed keyframes.
    pub rejected_clusters_computed_frames: serde_json::Map<String, serde_json::Value>,
    /// Boxes with enough points to be scored.
    pub gt_boxes_with_5_points: usize,
    /// Their recall by the regions.
    pub gt_box_recall: Option<f64>,
    /// Mean purity of the regions.
    pub region_purity_mean: Option<f64>,
}

/// Where a job ran: the dataset and the cache (for the manifest).
#[derive(Debug, Clone, Copy)]
pub struct JobPlace<'a> {
    /// The dataset root.
    pub root: &'a Path,
    /// Its format.
    pub dataset: calico_data::DatasetKind,
    /// Its version (nuScenes).
    pub version: Option<&'a str>,
    /// The cache.
    pub cache: &'a PoolCache,
}

impl PoolManifest {
    /// The manifest of `frames` (of `asked` keyframes, `failed` of which failed) pooled in `wall_s`.
    pub fn new(
        place: JobPlace,
        frames: &[KeyframePooling],
        asked: usize,
        failed: usize,
        wall_s: f64,
    ) -> Self {
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        let median = |mut v: Vec<f64>| -> Option<f64> {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied()
        };
        let ratio = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
        let regions: Vec<f64> = frames.iter().map(|f| f.stats.regions as f64).collect();
        let sizes: Vec<f64> = frames
            .iter()
            .flat_map(|f| f.region_sizes.iter().map(|&s| s as f64))
            .collect();
        let points: usize = frames.iter().map(|f| f.stats.points).sum();
        let region_points: usize = frames.iter().map(|f| f.stats.region_points).sum();
        let computed: Vec<&KeyframePooling> = frames.iter().filter(|f| !f.cached).collect();
        let ms: Vec<f64> = computed.iter().map(|f| f.pool_ms).collect();
        let clusters: Vec<f64> = computed.iter().map(|f| f.stats.clusters as f64).collect();
        let in_range: usize = computed.iter().map(|f| f.stats.in_range).sum();
        let ground: usize = computed.iter().map(|f| f.stats.ground).sum();
        let mut rejected = serde_json::Map::new();
        for (i, name) in rejection_names().iter().enumerate() {
            let n: usize = computed.iter().map(|f| f.stats.rejected[i]).sum();
            rejected.insert(name.to_string(), n.into());
        }
        let score = frames
            .iter()
            .filter_map(|f| f.score)
            .fold(RegionScore::default(), |a, b| a + b);
        PoolManifest {
            root: place.root.display().to_string(),
            dataset: place.dataset.name(),
            version: place.version.map(str::to_string),
            cache_dir: place.cache.dir().display().to_string(),
            params_hash: format!("{:016x}", place.cache.hash()),
            keyframes: asked,
            pooled: frames.len(),
            computed: computed.len(),
            cached: frames.len() - computed.len(),
            failed,
            wall_s,
            pool_ms_per_keyframe_mean: mean(&ms),
            pool_ms_per_keyframe_median: median(ms.clone()),
            dbscan_clusters_per_frame_mean_computed_frames: mean(&clusters),
            ground_fraction_of_in_range_computed_frames: ratio(ground, in_range),
            regions_per_frame_mean: mean(&regions),
            regions_per_frame_median: median(regions.clone()),
            points_per_region_mean: mean(&sizes),
            points_per_region_median: median(sizes),
            semantic_rich_fraction: ratio(region_points, points),
            rejected_clusters_computed_frames: rejected,
            gt_boxes_with_5_points: score.boxes,
            gt_box_recall: score.recall(),
            region_purity_mean: score.mean_purity(),
        }
    }
}

/// A bird's-eye PNG of a keyframe: 1080 px for ±54 m, x up, y left; regions coloured, semantic-less points
/// grey, boxes white.
pub fn bev_picture_png(points: &[Point3<f32>], regions: &[i32], boxes: &[Box3d]) -> Result<Vec<u8>> {
    const SIZE: u32 = 1080;
    const RANGE_M: f32 = 54.0;
    let scale = SIZE as f32 / (2.0 * RANGE_M);
    let to_px = |x: f32, y: f32| -> (i64, i64) {
        (
            ((RANGE_M - y) * scale).floor() as i64,
            ((RANGE_M - x) * scale).floor() as i64,
        )
    };
    let mut img = image::RgbImage::new(SIZE, SIZE);
    let put = |img: &mut image::RgbImage, c: i64, r: i64, rgb: [u8; 3]| {
        if c >= 0 && r >= 0 && (c as u32) < SIZE && (r as u32) < SIZE {
            img.put_pixel(c as u32, r as u32, image::Rgb(rgb));
        }
    };
    for (p, _) in points.iter().zip(regions).filter(|(_, r)| **r < 0) {
        let (c, r) = to_px(p.x, p.y);
        put(&mut img, c, r, [110, 110, 110]);
    }
    for (p, &reg) in points.iter().zip(regions).filter(|(_, r)| **r >= 0) {
        let (c, r) = to_px(p.x, p.y);
        let rgb = palette(reg as u32);
        for (dc, dr) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            put(&mut img, c + dc, r + dr, rgb);
        }
    }
    for b in boxes {
        // nuScenes corner order: 0 (+l, +w), 1 (+l, -w), 5 (-l, -w), 4 (-l, +w) trace the footprint.
        let corners = b.corners();
        let ring = [corners[0], corners[1], corners[5], corners[4]];
        for k in 0..4 {
            let (p, q) = (ring[k], ring[(k + 1) % 4]);
            let (c0, r0) = to_px(p.x, p.y);
            let (c1, r1) = to_px(q.x, q.y);
            let steps = (c1 - c0).abs().max((r1 - r0).abs()).max(1);
            for s in 0..=steps {
                put(
                    &mut img,
                    c0 + (c1 - c0) * s / steps,
                    r0 + (r1 - r0) * s / steps,
                    [255, 255, 255],
                );
            }
        }
    }
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| Error::InvalidArgument(format!("encoding a bird's-eye picture: {e}")))?;
    Ok(png)
}

/// A bright colour per region id (golden-angle hues).
fn palette(id: u32) -> [u8; 3] {
    let h = (id as f32 * 137.508) % 360.0 / 60.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let lift = |v: f32| (60.0 + 195.0 * v) as u8;
    [lift(r), lift(g), lift(b)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_keyframes_without_overlap() {
        let all: Vec<usize> = (0..10).collect();
        let shards: Vec<Vec<usize>> = (0..3).map(|i| Shard::new(i, 3).unwrap().of(&all)).collect();
        assert_eq!(shards[0], vec![0, 3, 6, 9]);
        let mut joined: Vec<usize> = shards.concat();
        joined.sort();
        assert_eq!(joined, all);
        assert_eq!("1/4".parse::<Shard>().unwrap(), Shard { index: 1, count: 4 });
        for bad in ["4/4", "1", "a/2", "0/0"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        assert_eq!(Shard::ALL.of(&all), all);
    }

    #[test]
    fn a_manifest_of_nothing_has_no_means() {
        let dir = tempfile::tempdir().unwrap();
        let cache = PoolCache::open(dir.path(), &calico_cluster::PoolingConfig::nuscenes()).unwrap();
        let place = JobPlace {
            root: dir.path(),
            dataset: calico_data::DatasetKind::NuScenes,
            version: Some("v1.0-mini"),
            cache: &cache,
        };
        let m = PoolManifest::new(place, &[], 3, 3, 0.5);
        assert_eq!((m.keyframes, m.pooled, m.failed), (3, 0, 3));
        assert!(m.regions_per_frame_mean.is_none() && m.gt_box_recall.is_none());
        let json = serde_json::to_value(&m).unwrap();
        assert!(json["pool_ms_per_keyframe_mean"].is_null());
        assert_eq!(
            json["rejected_clusters_computed_frames"]
                .as_object()
                .unwrap()
                .len(),
            6
        );
    }
}
