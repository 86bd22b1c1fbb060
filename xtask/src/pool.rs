//! `cargo xtask pool`: semantic pooling of every keyframe of a nuScenes or Waymo dataset, cached on disk.
//!
//! Cache layout (default `<root>/calico_cache/pool`, or `--cache DIR`), written through
//! `calico_pretrain::PoolCache`, the one implementation pre-training reads too:
//!
//! ```text
//! <cache>/<params-hash>/config.json        the resolved PoolingConfig
//! <cache>/<params-hash>/<key>.i32          one little-endian i32 region id per stored keyframe point, in storage
//!                                          order (-1 semantic-less); key and points: nuScenes the LIDAR_TOP
//!                                          sample_data token and its .pcd.bin, Waymo `<context>_<timestamp>` and
//!                                          the frame's converted points (all lasers, both returns)
//! <cache>/<params-hash>/manifest.json      written last: dataset, counts and statistics
//! ```
//!
//! `<params-hash>` is the FNV-1a 64-bit hash (hex) of the cache format tag and the config's JSON, so changing
//! any parameter starts a new cache. Every file is written atomically (temporary file, then rename), so an
//! interrupted run leaves only whole files and the next run resumes: a keyframe whose `.i32` exists with one
//! value per point is read back instead of recomputed (`--force` recomputes; a file of the wrong length is an
//! error). Points with a NaN or infinite coordinate get -1. The default pooling is
//! `calico_pretrain::default_pooling` of the format (Waymo: ground at z = 0 of the vehicle frame). With
//! `--viz DIR`, the first `--viz-count` keyframes are drawn as bird's-eye PNGs (±54 m, x up, y left; regions
//! coloured, semantic-less points grey, ground-truth boxes white).

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, bail};
use calico_cluster::pooling::rejection_names;
use calico_cluster::{PoolingConfig, PoolingStats, SemanticPooling};
use calico_data::{AnyDataset, DatasetSpec, LoadOptions, SceneDataset, open_dataset};
use calico_geometry::Box3d;
use calico_pretrain::{PoolCache, default_pooling, pool_stored};
use nalgebra::Point3;
use rayon::prelude::*;

use crate::cluster::write_atomic;
use crate::info::DatasetKind;

/// Arguments of `cargo xtask pool`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset root (nuScenes: the folder holding `samples/` and the version folder; Waymo: searched for
    /// `*.tfrecord` files).
    #[arg(long)]
    root: PathBuf,
    /// Table folder name (`v1.0-mini`, `v1.0-trainval`, ...); required for nuScenes.
    #[arg(long)]
    version: Option<String>,
    /// Which on-disk format `--root` holds.
    #[arg(long, value_enum, default_value_t = DatasetKind::Nuscenes)]
    dataset: DatasetKind,
    /// Cache folder (default `<root>/calico_cache/pool`).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Write bird's-eye PNGs of the first `--viz-count` keyframes here.
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Number of keyframes drawn with `--viz`.
    #[arg(long, default_value_t = 8)]
    viz_count: usize,
    /// Pool only the first N keyframes (dataset order).
    #[arg(long)]
    limit: Option<usize>,
    /// Worker threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
    /// Recompute keyframes already in the cache.
    #[arg(long)]
    force: bool,
    /// Pooling configuration as JSON (default: the format's default pooling).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// Per-keyframe results.
#[derive(Debug, Default, Clone)]
struct Frame {
    stats: PoolingStats,
    cached: bool,
    pool_ms: f64,
    region_sizes: Vec<usize>,
    /// (boxes with >= 5 points, boxes recalled, sum of region purities, regions scored)
    gt: Option<(usize, usize, f64, usize)>,
}

/// Runs `cargo xtask pool`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let kind = args.dataset.kind();
    let config = match &args.config {
        Some(p) => serde_json::from_str::<PoolingConfig>(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => default_pooling(kind),
    };
    let cache_root = args
        .cache
        .clone()
        .unwrap_or_else(|| args.root.join("calico_cache").join("pool"));
    let cache = PoolCache::open(&cache_root, &config)?;
    if let Some(v) = &args.viz {
        std::fs::create_dir_all(v).with_context(|| format!("creating {}", v.display()))?;
    }
    let version = match kind {
        calico_data::DatasetKind::NuScenes => args
            .version
            .clone()
            .context("--version is required for a nuScenes dataset")?,
        calico_data::DatasetKind::Waymo => String::new(),
    };
    let dataset = open_dataset(&DatasetSpec {
        kind,
        root: args.root.clone(),
        version,
        split: None,
        load: LoadOptions::keyframe_lidar_only(),
    })
    .with_context(|| {
        format!(
            "opening the {} dataset under {}",
            kind.name(),
            args.root.display()
        )
    })?;
    let mut samples: Vec<usize> = (0..dataset.len()).collect();
    if let Some(n) = args.limit {
        samples.truncate(n);
    }
    let mut builder = rayon::ThreadPoolBuilder::new();
    if let Some(t) = args.threads {
        if t == 0 {
            bail!("--threads must be at least 1");
        }
        builder = builder.num_threads(t);
    }
    let pool = builder.build()?;
    let bar = indicatif::ProgressBar::new(samples.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "pool {bar:40} {pos}/{len} keyframes [{elapsed_precise} < {eta}]",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let errors = Mutex::new(Vec::new());
    let t0 = Instant::now();
    let frames: Vec<Option<Frame>> = pool.install(|| {
        samples
            .par_iter()
            .enumerate()
            .map_init(
                || SemanticPooling::new(config.clone()),
                |pooling, (k, &sample)| {
                    let result = pooling
                        .as_mut()
                        .map_err(|e| anyhow::anyhow!("{e}"))
                        .and_then(|p| {
                            let viz = args.viz.as_deref().filter(|_| k < args.viz_count);
                            pool_keyframe(&dataset, sample, p, &cache, args.force, viz)
                        });
                    bar.inc(1);
                    result
                        .map_err(|e| {
                            if let Ok(mut errs) = errors.lock() {
                                errs.push(format!("{e:#}"));
                            }
                        })
                        .ok()
                },
            )
            .collect()
    });
    bar.finish_and_clear();
    let errors = errors.into_inner().unwrap_or_default();
    let frames: Vec<Frame> = frames.into_iter().flatten().collect();
    let summary = summarize(
        &frames,
        &args,
        cache.dir(),
        cache.hash(),
        t0.elapsed().as_secs_f64(),
        samples.len(),
        &errors,
    );
    write_atomic(
        &cache.dir().join("manifest.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    println!("{summary}");
    if let Some(e) = errors.first() {
        bail!(
            "{} of {} keyframes failed; first: {e}",
            errors.len(),
            samples.len()
        );
    }
    Ok(())
}

/// Pools (or reads back) one keyframe and computes its statistics.
fn pool_keyframe(
    dataset: &AnyDataset,
    index: usize,
    pooling: &mut SemanticPooling,
    cache: &PoolCache,
    force: bool,
    viz: Option<&Path>,
) -> anyhow::Result<Frame> {
    let stored = dataset.stored_keyframe(index)?;
    let floats = &stored.floats;
    let mut frame = Frame::default();
    let mut regions = Vec::new();
    let cached = if force {
        None
    } else {
        cache.read(&stored.key, stored.len())?
    };
    if let Some(r) = cached {
        regions = r;
        frame.cached = true;
        frame.stats = stats_from_regions(&regions);
    } else {
        let t = Instant::now();
        frame.stats = pool_stored(pooling, floats, &mut regions)?;
        frame.pool_ms = t.elapsed().as_secs_f64() * 1e3;
        cache.write(&stored.key, &regions)?;
    }
    let k = regions
        .iter()
        .copied()
        .max()
        .map_or(0, |m| (m + 1).max(0) as usize);
    frame.region_sizes = vec![0; k];
    for &r in &regions {
        if r >= 0 {
            frame.region_sizes[r as usize] += 1;
        }
    }
    let boxes = &stored.boxes;
    if !boxes.is_empty() {
        frame.gt = Some(gt_scores(floats, &regions, boxes, k));
    }
    if let Some(v) = viz {
        draw_bev(&v.join(format!("{}.png", stored.key)), floats, &regions, boxes)?;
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

/// Box recall and region purity against ground-truth boxes: a point belongs to the first box containing it;
/// a region's purity is the share of its points in its most common box (0 when that is "no box"); a box with
/// at least 5 points is recalled when one region has it as most common box and holds half its points or more.
fn gt_scores(floats: &[f32], regions: &[i32], boxes: &[Box3d], k: usize) -> (usize, usize, f64, usize) {
    let nb = boxes.len();
    let mut box_points = vec![0usize; nb];
    // counts[r * (nb + 1) + b]: points of region r in box b (b = nb: in no box).
    let mut counts = vec![0usize; k * (nb + 1)];
    for (i, &r) in regions.iter().enumerate() {
        let p = Point3::new(floats[5 * i], floats[5 * i + 1], floats[5 * i + 2]);
        let b = boxes.iter().position(|bx| bx.contains(&p)).unwrap_or(nb);
        if b < nb {
            box_points[b] += 1;
        }
        if r >= 0 {
            counts[r as usize * (nb + 1) + b] += 1;
        }
    }
    let mut recalled = vec![false; nb];
    let mut purity_sum = 0.0;
    for r in 0..k {
        let row = &counts[r * (nb + 1)..(r + 1) * (nb + 1)];
        let total: usize = row.iter().sum();
        if total == 0 {
            continue;
        }
        let (best, &best_n) = row[..nb]
            .iter()
            .enumerate()
            .max_by_key(|(_, c)| **c)
            .unwrap_or((0, &0));
        purity_sum += best_n as f64 / total as f64;
        if nb > 0 && best_n > 0 && 2 * best_n >= box_points[best] {
            recalled[best] = true;
        }
    }
    let eligible: Vec<usize> = (0..nb).filter(|&b| box_points[b] >= 5).collect();
    let hit = eligible.iter().filter(|&&b| recalled[b]).count();
    (eligible.len(), hit, purity_sum, k)
}

fn summarize(
    frames: &[Frame],
    args: &Args,
    dir: &Path,
    hash: u64,
    wall_s: f64,
    asked: usize,
    errors: &[String],
) -> serde_json::Value {
    let median = |mut v: Vec<f64>| -> f64 {
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let regions: Vec<f64> = frames.iter().map(|f| f.stats.regions as f64).collect();
    let sizes: Vec<f64> = frames
        .iter()
        .flat_map(|f| f.region_sizes.iter().map(|&s| s as f64))
        .collect();
    let points: usize = frames.iter().map(|f| f.stats.points).sum();
    let region_points: usize = frames.iter().map(|f| f.stats.region_points).sum();
    let computed: Vec<&Frame> = frames.iter().filter(|f| !f.cached).collect();
    let ms: Vec<f64> = computed.iter().map(|f| f.pool_ms).collect();
    let dbscan_clusters: Vec<f64> = computed.iter().map(|f| f.stats.clusters as f64).collect();
    let in_range: usize = computed.iter().map(|f| f.stats.in_range).sum();
    let ground: usize = computed.iter().map(|f| f.stats.ground).sum();
    let mut rejected = serde_json::Map::new();
    for (i, name) in rejection_names().iter().enumerate() {
        rejected.insert(
            name.to_string(),
            computed.iter().map(|f| f.stats.rejected[i]).sum::<usize>().into(),
        );
    }
    let (mut boxes, mut hits, mut purity, mut scored) = (0usize, 0usize, 0.0f64, 0usize);
    for (b, h, p, s) in frames.iter().filter_map(|f| f.gt) {
        (boxes, hits, purity, scored) = (boxes + b, hits + h, purity + p, scored + s);
    }
    serde_json::json!({
        "root": args.root.display().to_string(),
        "dataset": args.dataset.kind().name(),
        "version": args.version,
        "cache_dir": dir.display().to_string(),
        "params_hash": format!("{hash:016x}"),
        "keyframes": asked,
        "pooled": frames.len(),
        "computed": computed.len(),
        "cached": frames.len() - computed.len(),
        "failed": errors.len(),
        "wall_s": wall_s,
        "pool_ms_per_keyframe_mean": mean(&ms),
        "pool_ms_per_keyframe_median": median(ms.clone()),
        "dbscan_clusters_per_frame_mean_computed_frames": mean(&dbscan_clusters),
        "ground_fraction_of_in_range_computed_frames": if in_range > 0 { ground as f64 / in_range as f64 } else { f64::NAN },
        "regions_per_frame_mean": mean(&regions),
        "regions_per_frame_median": median(regions.clone()),
        "points_per_region_mean": mean(&sizes),
        "points_per_region_median": median(sizes.clone()),
        "semantic_rich_fraction": if points > 0 { region_points as f64 / points as f64 } else { f64::NAN },
        "rejected_clusters_computed_frames": rejected,
        "gt_boxes_with_5_points": boxes,
        "gt_box_recall": if boxes > 0 { hits as f64 / boxes as f64 } else { f64::NAN },
        "region_purity_mean": if scored > 0 { purity / scored as f64 } else { f64::NAN },
    })
}

/// A bird's-eye PNG: 1080 px for ±54 m, x up, y left.
fn draw_bev(path: &Path, floats: &[f32], regions: &[i32], boxes: &[Box3d]) -> anyhow::Result<()> {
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
    for (i, &reg) in regions.iter().enumerate() {
        let (c, r) = to_px(floats[5 * i], floats[5 * i + 1]);
        if reg < 0 {
            put(&mut img, c, r, [110, 110, 110]);
        }
    }
    for (i, &reg) in regions.iter().enumerate() {
        if reg >= 0 {
            let (c, r) = to_px(floats[5 * i], floats[5 * i + 1]);
            let rgb = palette(reg as u32);
            for (dc, dr) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                put(&mut img, c + dc, r + dr, rgb);
            }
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
                let c = c0 + (c1 - c0) * s / steps;
                let r = r0 + (r1 - r0) * s / steps;
                put(&mut img, c, r, [255, 255, 255]);
            }
        }
    }
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    write_atomic(path, &png)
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
