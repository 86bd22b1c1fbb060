//! Semantic-pooling region ids per keyframe, read from the cache of `cargo xtask pool` and computed (then
//! cached) on demand when absent.
//!
//! The cache layout is the one `cargo xtask pool` writes (`xtask/src/pool.rs`):
//!
//! ```text
//! <cache>/<params-hash>/config.json               the PoolingConfig as pretty JSON
//! <cache>/<params-hash>/<sample_data_token>.i32   one little-endian i32 per point of the keyframe
//!                                                 LIDAR_TOP .pcd.bin, in file order (-1 semantic-less)
//! ```
//!
//! `<params-hash>` is FNV-1a 64 (hex) of `"calico-pool-v1\n" + config JSON`, so a pooling config change starts
//! a new cache and both writers share files. calico-cluster exposes the pooling but not the cache, so this is a
//! private adapter that follows that layout exactly; points with a non-finite coordinate get -1, as there.

use std::path::{Path, PathBuf};

use calico_cluster::{PoolingConfig, SemanticPooling, StridedPoints};
use calico_data::nuscenes::lidar::read_pcd_bin_floats;
use calico_data::nuscenes::{LIDAR_CHANNEL, NuScenes};
use rayon::prelude::*;

use crate::error::{Error, Result, io_err};

/// Version tag of the cache format, part of the parameter hash (as in `cargo xtask pool`).
const CACHE_FORMAT: &str = "calico-pool-v1";

/// The region-id cache of one pooling config.
#[derive(Debug, Clone)]
pub struct RegionCache {
    dir: PathBuf,
    config: PoolingConfig,
}

/// What [`RegionCache::ensure`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PoolReport {
    /// Keyframes whose ids were already cached.
    pub cached: usize,
    /// Keyframes pooled now (and written to the cache).
    pub computed: usize,
}

impl RegionCache {
    /// Opens (creating it if needed) the cache folder of `config` under `cache_root`.
    pub fn open(cache_root: &Path, config: &PoolingConfig) -> Result<Self> {
        config.validate()?;
        let json = serde_json::to_string_pretty(config)
            .map_err(|e| Error::InvalidArgument(format!("pooling config does not serialise: {e}")))?;
        let hash = fnv1a64(format!("{CACHE_FORMAT}\n{json}").as_bytes());
        let dir = cache_root.join(format!("{hash:016x}"));
        std::fs::create_dir_all(&dir).map_err(io_err("create folder", &dir))?;
        let config_path = dir.join("config.json");
        if !config_path.exists() {
            calico_train::write_atomic(&config_path, json.as_bytes())?;
        }
        Ok(Self {
            dir,
            config: config.clone(),
        })
    }

    /// The folder holding the `.i32` files.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn path_of(&self, nusc: &NuScenes, sample: usize) -> Result<(PathBuf, PathBuf)> {
        let sd = nusc.keyframe(sample, LIDAR_CHANNEL)?;
        let rec = &nusc.tables().sample_data[sd];
        if rec.token.is_empty()
            || !rec
                .token
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(Error::InvalidArgument(format!(
                "sample_data token {:?} is not a plain file name",
                rec.token
            )));
        }
        let points = nusc.blob_path("sample_data", &rec.token, &rec.filename)?;
        Ok((points, self.dir.join(format!("{}.i32", rec.token))))
    }

    /// Pools every keyframe of `samples` that is not cached yet (in parallel) and writes its ids.
    pub fn ensure(&self, nusc: &NuScenes, samples: &[usize]) -> Result<PoolReport> {
        let flags: Vec<bool> = samples
            .par_iter()
            .map_init(
                || SemanticPooling::new(self.config.clone()),
                |pooling, &sample| {
                    let (points_path, ids_path) = self.path_of(nusc, sample)?;
                    let floats = read_pcd_bin_floats(&points_path)?;
                    if read_ids(&ids_path, floats.len() / 5)?.is_some() {
                        return Ok(false);
                    }
                    let pooling = pooling
                        .as_mut()
                        .map_err(|e| Error::InvalidArgument(e.to_string()))?;
                    let ids = pool_finite(pooling, &floats)?;
                    let bytes: Vec<u8> = ids.iter().flat_map(|r| r.to_le_bytes()).collect();
                    calico_train::write_atomic(&ids_path, &bytes)?;
                    Ok(true)
                },
            )
            .collect::<Result<_>>()?;
        let computed = flags.iter().filter(|&&c| c).count();
        Ok(PoolReport {
            cached: flags.len() - computed,
            computed,
        })
    }

    /// The region ids of `sample` (file order) and the raw `.pcd.bin` floats they align with; pools and caches
    /// the keyframe if it is not cached yet.
    pub fn regions(&self, nusc: &NuScenes, sample: usize) -> Result<(Vec<i32>, Vec<f32>)> {
        let (points_path, ids_path) = self.path_of(nusc, sample)?;
        let floats = read_pcd_bin_floats(&points_path)?;
        if let Some(ids) = read_ids(&ids_path, floats.len() / 5)? {
            return Ok((ids, floats));
        }
        let mut pooling = SemanticPooling::new(self.config.clone())?;
        let ids = pool_finite(&mut pooling, &floats)?;
        let bytes: Vec<u8> = ids.iter().flat_map(|r| r.to_le_bytes()).collect();
        calico_train::write_atomic(&ids_path, &bytes)?;
        Ok((ids, floats))
    }
}

/// Reads a cached id file; `None` when absent, an error when its length does not match the keyframe.
fn read_ids(path: &Path, n_points: usize) -> Result<Option<Vec<i32>>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => {
            return Err(Error::Io {
                op: "read",
                path: path.to_path_buf(),
                source: e,
            });
        }
    };
    if bytes.len() != 4 * n_points {
        return Err(Error::RegionCache {
            path: path.to_path_buf(),
            reason: format!(
                "{} bytes for a keyframe of {n_points} points (expected {})",
                bytes.len(),
                4 * n_points
            ),
        });
    }
    Ok(Some(
        bytes
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    ))
}

/// Pools the finite points of a `.pcd.bin` buffer; points with a non-finite coordinate get -1.
fn pool_finite(pooling: &mut SemanticPooling, floats: &[f32]) -> Result<Vec<i32>> {
    let n = floats.len() / 5;
    let finite = |i: usize| floats[5 * i..5 * i + 3].iter().all(|v| v.is_finite());
    let mut regions = Vec::new();
    if (0..n).all(finite) {
        pooling.run_into(&StridedPoints::new(floats, 5)?, &mut regions)?;
        return Ok(regions);
    }
    let keep: Vec<usize> = (0..n).filter(|&i| finite(i)).collect();
    let pts: Vec<[f32; 3]> = keep
        .iter()
        .map(|&i| [floats[5 * i], floats[5 * i + 1], floats[5 * i + 2]])
        .collect();
    let mut sub = Vec::new();
    pooling.run_into(&pts, &mut sub)?;
    regions.resize(n, -1);
    for (&i, &r) in keep.iter().zip(&sub) {
        regions[i] = r;
    }
    Ok(regions)
}

/// The ids of the points the nuScenes reader keeps from a keyframe file (finite x, y, z, intensity and outside
/// the `min_distance_m` square, the rule of `calico_data::nuscenes::lidar::transform_sweep`), in order.
pub(crate) fn kept_ids(file_ids: &[i32], floats: &[f32], min_distance_m: f32) -> Vec<i32> {
    floats
        .chunks_exact(5)
        .zip(file_ids)
        .filter(|(p, _)| {
            let finite = p[..4].iter().all(|v| v.is_finite());
            finite && !(p[0].abs() < min_distance_m && p[1].abs() < min_distance_m)
        })
        .map(|(_, &r)| r)
        .collect()
}

/// FNV-1a, 64 bits.
fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_ids_follow_the_readers_filter() {
        let floats = [
            0.5,
            0.5,
            0.0,
            1.0,
            0.0,
            5.0,
            0.0,
            0.0,
            1.0,
            0.0,
            f32::NAN,
            9.0,
            0.0,
            1.0,
            0.0,
            0.0,
            7.0,
            1.0,
            2.0,
            0.0,
        ];
        assert_eq!(kept_ids(&[3, 4, 5, 6], &floats, 1.0), vec![4, 6]);
    }

    #[test]
    fn hash_matches_the_pool_command_format() {
        // The same function as xtask/src/pool.rs; a known value guards against accidental changes.
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
