//! `cargo xtask cluster`: DBSCAN alone on a raw float32 point file, for comparisons with other DBSCANs.
//!
//! Input: little-endian float32, `--stride` floats a point (5 = the nuScenes `.pcd.bin` layout x, y, z,
//! intensity, ring; 3 = x, y, z). Output: one little-endian i32 label per point (`-1` noise), written
//! atomically (and with `--core-out`, one byte per point, 1 for core points). Stdout: one JSON line `{"points": n, "clusters": k, "noise": m, "dbscan_ms": t}` where
//! `dbscan_ms` is the clustering time alone (the median over `--repeat` runs; no file input or output).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use calico_cluster::{BorderRule, Clustering, Dbscan, DbscanParams, Dims, StridedPoints};

/// Border-point rule on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum BorderArg {
    /// Cluster of the nearest core point (independent of the input order).
    NearestCore,
    /// scikit-learn's outcome (cluster with the smallest smallest-core-index).
    Sklearn,
}

/// Arguments of `cargo xtask cluster`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Raw little-endian float32 point file.
    #[arg(long)]
    points: PathBuf,
    /// DBSCAN radius in metres (inclusive).
    #[arg(long)]
    eps: f64,
    /// Minimum neighbourhood size of a core point, the point itself included.
    #[arg(long)]
    min_samples: usize,
    /// Cluster on x, y (2) or x, y, z (3).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(2..=3))]
    dims: u8,
    /// Floats per point in the file (at least 3; x, y, z first).
    #[arg(long, default_value_t = 5)]
    stride: usize,
    /// Output label file (one little-endian i32 per point).
    #[arg(long)]
    out: PathBuf,
    /// Optional output of core flags (one byte per point, 1 = core).
    #[arg(long)]
    core_out: Option<PathBuf>,
    /// Worker threads (default: rayon's default, one per core).
    #[arg(long)]
    threads: Option<usize>,
    /// Run DBSCAN this many times and report the median time.
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Border-point rule.
    #[arg(long, value_enum, default_value = "nearest-core")]
    border: BorderArg,
}

/// Runs `cargo xtask cluster`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let floats = read_f32_file(&args.points)?;
    let points = StridedPoints::new(&floats, args.stride)
        .with_context(|| format!("reading points from {}", args.points.display()))?;
    let params = DbscanParams {
        eps_m: args.eps,
        min_samples: args.min_samples,
        dims: if args.dims == 3 { Dims::Xyz } else { Dims::Xy },
        border: match args.border {
            BorderArg::NearestCore => BorderRule::NearestCore,
            BorderArg::Sklearn => BorderRule::SklearnOrder,
        },
    };
    let mut dbscan = Dbscan::new(params)?;
    let mut builder = rayon::ThreadPoolBuilder::new();
    if let Some(t) = args.threads {
        if t == 0 {
            bail!("--threads must be at least 1");
        }
        builder = builder.num_threads(t);
    }
    let pool = builder.build().context("building the thread pool")?;
    let mut out = Clustering::default();
    let mut times_ms = Vec::with_capacity(args.repeat.max(1));
    pool.install(|| -> anyhow::Result<()> {
        for _ in 0..args.repeat.max(1) {
            let t0 = Instant::now();
            dbscan.run_into(&points, &mut out)?;
            times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        Ok(())
    })?;
    times_ms.sort_by(f64::total_cmp);
    let median_ms = times_ms[times_ms.len() / 2];
    let bytes: Vec<u8> = out.labels.iter().flat_map(|l| l.to_le_bytes()).collect();
    calico_io::write_atomic(&args.out, &bytes)?;
    if let Some(path) = &args.core_out {
        let core: Vec<u8> = out.core.iter().map(|&c| c as u8).collect();
        calico_io::write_atomic(path, &core)?;
    }
    println!(
        "{{\"points\": {}, \"clusters\": {}, \"noise\": {}, \"dbscan_ms\": {:.3}}}",
        out.labels.len(),
        out.n_clusters,
        out.n_noise(),
        median_ms
    );
    Ok(())
}

/// Reads a whole file of little-endian float32 values.
pub(crate) fn read_f32_file(path: &Path) -> anyhow::Result<Vec<f32>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    if !bytes.len().is_multiple_of(4) {
        bail!(
            "{}: {} bytes is not a whole number of float32 values",
            path.display(),
            bytes.len()
        );
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}
