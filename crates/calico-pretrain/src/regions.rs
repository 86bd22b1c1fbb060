//! Semantic-pooling region ids per keyframe: the on-disk pool cache ([`PoolCache`], shared with
//! `cargo xtask pool`) and the pre-training view of it ([`RegionCache`]), which computes and caches missing
//! keyframes on demand, for any [`AnyDataset`].
//!
//! Cache layout (one implementation, used by `cargo xtask pool` and by pre-training):
//!
//! ```text
//! <cache>/<params-hash>/config.json      the PoolingConfig as pretty JSON
//! <cache>/<params-hash>/<key>.i32        one little-endian i32 per stored keyframe point, in storage order
//!                                        (-1 semantic-less)
//! <cache>/<params-hash>/manifest.json    written by `cargo xtask pool` only: dataset, counts, statistics
//! ```
//!
//! `<key>` and the stored points are those of [`calico_data::StoredKeyframe`]: the nuScenes LIDAR_TOP
//! `sample_data` token and its `.pcd.bin` in file order, or the Waymo `<context>_<timestamp_micros>` and the
//! frame's converted points (all lasers, the reader's return selection) in the reader's order.
//! `<params-hash>` is FNV-1a 64 (hex) of `"calico-pool-v1\n" + config JSON`, so a pooling config change starts
//! a new cache. Points with a non-finite coordinate get -1.

use std::path::{Path, PathBuf};

use calico_cluster::GroundRemoval;
use calico_cluster::{PoolingConfig, PoolingStats, SemanticPooling, StridedPoints};
use calico_data::{AnyDataset, DatasetKind, StoredKeyframe};

use calico_io::io_err;

use crate::error::{Error, Result};
use crate::pool_job::{PoolJob, pool_keyframes};

/// Version tag of the cache format, part of the parameter hash.
pub const CACHE_FORMAT: &str = "calico-pool-v1";

/// The default pooling of a dataset format. nuScenes points are in the LIDAR_TOP frame (ground at about
/// -1.84 m): the development code's values. Waymo points are in the vehicle frame (ground at z = 0): the same
/// parameters with the sensor height set to 0 and the top-of-cluster limits moved up by the 1.841 m the
/// nuScenes values are relative to (`min_top_z_m` 0.25 m, `max_top_z_m` 4.841 m above the ground); the
/// ego-exclusion test stays centred on the frame origin (Waymo's rear axle, nuScenes' LiDAR).
pub fn default_pooling(kind: DatasetKind) -> PoolingConfig {
    let mut cfg = PoolingConfig::nuscenes();
    if kind == DatasetKind::Waymo {
        const NUSCENES_SENSOR_HEIGHT_M: f32 = 1.841;
        if let GroundRemoval::Gpf(g) = &mut cfg.ground {
            g.sensor_height_m = 0.0;
        }
        cfg.filter.min_top_z_m += NUSCENES_SENSOR_HEIGHT_M;
        cfg.filter.max_top_z_m += NUSCENES_SENSOR_HEIGHT_M;
    }
    cfg
}

/// The files of one pooling config's cache.
#[derive(Debug, Clone)]
pub struct PoolCache {
    dir: PathBuf,
    hash: u64,
    config: PoolingConfig,
}

impl PoolCache {
    /// Opens (creating it if needed) the folder of `config` under `cache_root` and writes its `config.json`
    /// when absent.
    ///
    /// A cache is never reached through, nor holds, a symbolic link (a dataset that ships `calico_cache` as a
    /// link must not make pooling write or read outside it): the cache folder, its config folder, their
    /// entries and, in the default layout `<root>/calico_cache/pool`, `calico_cache` itself must be real
    /// folders and files ([`Error::RegionCache`] names the link).
    pub fn open(cache_root: &Path, config: &PoolingConfig) -> Result<Self> {
        config.validate()?;
        let json = serde_json::to_string_pretty(config)
            .map_err(|e| Error::InvalidArgument(format!("pooling config does not serialise: {e}")))?;
        let hash = fnv1a64(format!("{CACHE_FORMAT}\n{json}").as_bytes());
        let dir = cache_root.join(format!("{hash:016x}"));
        let default_parent = cache_root
            .parent()
            .filter(|p| cache_root.ends_with("pool") && p.ends_with("calico_cache"));
        for folder in default_parent.into_iter().chain([cache_root, dir.as_path()]) {
            refuse_symlink(folder)?;
        }
        std::fs::create_dir_all(&dir).map_err(io_err("create folder", &dir))?;
        let entries = std::fs::read_dir(&dir).map_err(io_err("list", &dir))?;
        for entry in entries {
            refuse_symlink(&entry.map_err(io_err("list", &dir))?.path())?;
        }
        calico_io::remove_stale_temporaries(&dir, 0)?;
        let config_path = dir.join("config.json");
        if !config_path.exists() {
            calico_io::write_atomic(&config_path, json.as_bytes())?;
        }
        Ok(Self {
            dir,
            hash,
            config: config.clone(),
        })
    }

    /// The folder holding the `.i32` files.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The parameter hash (the folder name).
    pub fn hash(&self) -> u64 {
        self.hash
    }

    /// The pooling config.
    pub fn config(&self) -> &PoolingConfig {
        &self.config
    }

    /// The id file of `key` (refused unless the key is a plain file name).
    pub fn path_of(&self, key: &str) -> Result<PathBuf> {
        if !calico_data::dataset::is_plain_key(key) {
            return Err(Error::InvalidArgument(format!(
                "keyframe key {key:?} is not a plain file name"
            )));
        }
        Ok(self.dir.join(format!("{key}.i32")))
    }

    /// The cached ids of `key`: `None` when absent, an error when the file does not hold `n_points` ids.
    pub fn read(&self, key: &str, n_points: usize) -> Result<Option<Vec<i32>>> {
        let path = self.path_of(key)?;
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io_err("read", &path)(e).into()),
        };
        if bytes.len() != 4 * n_points {
            return Err(Error::RegionCache {
                path,
                reason: format!(
                    "{} bytes for a keyframe of {n_points} points (expected {}); the dataset changed since \
                     it was pooled (re-pool with `cargo xtask pool --force`)",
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

    /// Writes the ids of `key` atomically.
    pub fn write(&self, key: &str, ids: &[i32]) -> Result<()> {
        let path = self.path_of(key)?;
        let bytes: Vec<u8> = ids.iter().flat_map(|r| r.to_le_bytes()).collect();
        calico_io::write_atomic(&path, &bytes)?;
        Ok(())
    }
}

/// Refuses `path` when it is a symbolic link (a path that does not exist yet is fine).
fn refuse_symlink(path: &Path) -> Result<()> {
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.file_type().is_symlink() => Err(Error::RegionCache {
            path: path.to_path_buf(),
            reason: "is a symbolic link; a region cache is written only into real folders (give the link's \
                     target as --cache, or remove the link)"
                .to_string(),
        }),
        _ => Ok(()),
    }
}

/// Pools the stored points (`[x, y, z, ..]` with stride 5); points with a non-finite coordinate get -1.
pub fn pool_stored(
    pooling: &mut SemanticPooling,
    floats: &[f32],
    regions: &mut Vec<i32>,
) -> Result<PoolingStats> {
    let n = floats.len() / 5;
    let finite = |i: usize| floats[5 * i..5 * i + 3].iter().all(|v| v.is_finite());
    if (0..n).all(finite) {
        return Ok(pooling.run_into(&StridedPoints::new(floats, 5)?, regions)?);
    }
    let keep: Vec<usize> = (0..n).filter(|&i| finite(i)).collect();
    let pts: Vec<[f32; 3]> = keep
        .iter()
        .map(|&i| [floats[5 * i], floats[5 * i + 1], floats[5 * i + 2]])
        .collect();
    let mut sub = Vec::new();
    let mut stats = pooling.run_into(&pts, &mut sub)?;
    regions.clear();
    regions.resize(n, -1);
    for (&i, &r) in keep.iter().zip(&sub) {
        regions[i] = r;
    }
    stats.points = n;
    Ok(stats)
}

/// The region-id cache of one pooling config, as pre-training uses it.
#[derive(Debug, Clone)]
pub struct RegionCache {
    cache: PoolCache,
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
        Ok(Self {
            cache: PoolCache::open(cache_root, config)?,
        })
    }

    /// The folder holding the `.i32` files.
    pub fn dir(&self) -> &Path {
        self.cache.dir()
    }

    /// The shared cache underneath.
    pub fn pool_cache(&self) -> &PoolCache {
        &self.cache
    }

    /// Pools every keyframe of `indices` (dataset indices) that is not cached yet, in parallel.
    pub fn ensure(&self, dataset: &AnyDataset, indices: &[usize]) -> Result<PoolReport> {
        let (frames, errors) = pool_keyframes(dataset, indices, &self.cache, &PoolJob::default(), &|| {});
        if let Some(first) = errors.first() {
            return Err(Error::InvalidArgument(format!(
                "pooling failed for {} of {} keyframes; first: {first}",
                errors.len(),
                indices.len()
            )));
        }
        let computed = frames.iter().filter(|f| !f.cached).count();
        Ok(PoolReport {
            cached: frames.len() - computed,
            computed,
        })
    }

    /// The region ids (storage order) of a stored keyframe; pools and caches it if it is not cached yet.
    pub fn regions(&self, stored: &StoredKeyframe) -> Result<Vec<i32>> {
        if let Some(ids) = self.cache.read(&stored.key, stored.len())? {
            return Ok(ids);
        }
        let mut pooling = SemanticPooling::new(self.cache.config().clone())?;
        let mut ids = Vec::new();
        pool_stored(&mut pooling, &stored.floats, &mut ids)?;
        self.cache.write(&stored.key, &ids)?;
        Ok(ids)
    }
}

/// The ids of the points the reader keeps from a stored keyframe ([`StoredKeyframe::kept`]), in order.
pub(crate) fn kept_ids(file_ids: &[i32], stored: &StoredKeyframe, min_distance_m: f32) -> Vec<i32> {
    stored
        .kept(min_distance_m)
        .zip(file_ids)
        .filter(|(k, _)| *k)
        .map(|(_, &r)| r)
        .collect()
}

/// FNV-1a, 64 bits.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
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
        let stored = StoredKeyframe {
            key: "k".into(),
            floats: vec![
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
            ],
            boxes: Vec::new(),
        };
        assert_eq!(kept_ids(&[3, 4, 5, 6], &stored, 1.0), vec![4, 6]);
    }

    #[test]
    fn hash_is_stable() {
        // A known value guards against accidental changes of the cache folder names.
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
    }

    #[test]
    fn cache_files_round_trip_and_refuse_bad_keys_and_lengths() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = PoolingConfig::nuscenes();
        let cache = PoolCache::open(dir.path(), &cfg).unwrap();
        assert_eq!(cache.dir(), dir.path().join(format!("{:016x}", cache.hash())));
        assert!(cache.dir().join("config.json").is_file());
        assert_eq!(cache.read("abc", 3).unwrap(), None);
        cache.write("abc", &[1, -1, 7]).unwrap();
        assert_eq!(cache.read("abc", 3).unwrap(), Some(vec![1, -1, 7]));
        assert!(matches!(cache.read("abc", 4), Err(Error::RegionCache { .. })));
        assert!(cache.write("../x", &[1]).is_err() && cache.path_of("a/b").is_err());
        // Another config is another folder; the Waymo default differs from the nuScenes one.
        let waymo = PoolCache::open(dir.path(), &default_pooling(DatasetKind::Waymo)).unwrap();
        assert_ne!(waymo.dir(), cache.dir());
        assert_eq!(default_pooling(DatasetKind::NuScenes), cfg);
    }

    #[test]
    fn a_cache_reached_through_or_holding_a_symbolic_link_is_refused_naming_it() {
        let (root, outside) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let cfg = PoolingConfig::nuscenes();
        // A dataset that ships `calico_cache` as a link out of its root.
        std::os::unix::fs::symlink(outside.path(), root.path().join("calico_cache")).unwrap();
        let err = PoolCache::open(&root.path().join("calico_cache/pool"), &cfg).unwrap_err();
        assert!(
            matches!(&err, Error::RegionCache { path, .. } if path.ends_with("calico_cache")),
            "{err}"
        );
        assert!(err.to_string().contains("symbolic link"), "{err}");
        assert_eq!(
            std::fs::read_dir(outside.path()).unwrap().count(),
            0,
            "nothing written outside"
        );
        // A link inside the cache folder (a region file pointing elsewhere).
        let cache_root = root.path().join("cache");
        let cache = PoolCache::open(&cache_root, &cfg).unwrap();
        let secret = outside.path().join("secret");
        std::fs::write(&secret, [0u8; 12]).unwrap();
        std::os::unix::fs::symlink(&secret, cache.dir().join("abc.i32")).unwrap();
        let err = PoolCache::open(&cache_root, &cfg).unwrap_err();
        assert!(
            matches!(&err, Error::RegionCache { path, .. } if path.ends_with("abc.i32")),
            "{err}"
        );
        // The cache folder itself as a link.
        std::os::unix::fs::symlink(&cache_root, root.path().join("linked")).unwrap();
        assert!(PoolCache::open(&root.path().join("linked"), &cfg).is_err());
    }
}
