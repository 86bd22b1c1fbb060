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

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use calico_cluster::PoolingConfig;
use calico_data::{DatasetSpec, LoadOptions, SceneDataset, open_dataset};
use calico_pretrain::{
    JobPlace, PoolCache, PoolJob, PoolManifest, Recompute, Shard, default_pooling, pool_keyframes,
};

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
    /// Pool only share `i` of `n` (keyframe `k` when `k % n == i`), for array jobs of any scheduler: `n`
    /// processes with `--shard 0/n` ... `--shard n-1/n` fill one cache; each writes
    /// `manifest-shard-i-of-n.json`.
    #[arg(long, value_parser = parse_shard, default_value = "0/1")]
    shard: Shard,
}

fn parse_shard(s: &str) -> Result<Shard, String> {
    s.parse().map_err(|e: calico_pretrain::Error| e.to_string())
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
    let mut all: Vec<usize> = (0..dataset.len()).collect();
    if let Some(n) = args.limit {
        all.truncate(n);
    }
    let samples = args.shard.of(&all);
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
    let job = PoolJob {
        recompute: if args.force {
            Recompute::All
        } else {
            Recompute::Cached
        },
        score: true,
        pictures: args.viz.clone().map(|dir| (dir, args.viz_count)),
    };
    let t0 = Instant::now();
    let (frames, errors) = pool.install(|| pool_keyframes(&dataset, &samples, &cache, &job, &|| bar.inc(1)));
    bar.finish_and_clear();
    let place = JobPlace {
        root: &args.root,
        dataset: kind,
        version: args.version.as_deref(),
        cache: &cache,
    };
    let manifest = PoolManifest::new(
        place,
        &frames,
        samples.len(),
        errors.len(),
        t0.elapsed().as_secs_f64(),
    );
    let name = match args.shard.count {
        1 => "manifest.json".to_string(),
        n => format!("manifest-shard-{}-of-{n}.json", args.shard.index),
    };
    let json = serde_json::to_string_pretty(&manifest)?;
    calico_io::write_atomic(&cache.dir().join(name), json.as_bytes())?;
    println!("{json}");
    if let Some(e) = errors.first() {
        bail!(
            "{} of {} keyframes failed; first: {e}",
            errors.len(),
            samples.len()
        );
    }
    Ok(())
}
