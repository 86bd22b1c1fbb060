//! [`NuScenes`]: an opened dataset (tables + checked indexes) and the typed loading of one keyframe.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use calico_geometry::frames::{isometry_from_wxyz, yaw_from_rotation};
use calico_geometry::{BevGrid, Box3d};
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use rayon::prelude::*;

use crate::camera_image::decode_image;
use crate::error::{Error, Result};
use crate::nuscenes::index::{Index, is_contained};
use crate::nuscenes::lidar::{SweepStats, read_pcd_bin_floats, transform_matrix, transform_sweep};
use crate::nuscenes::map::{BevMapTarget, MapExpansion, MapGeometry};
use crate::nuscenes::tables::{DetectionClass, Scene, Tables, VISIBILITY_LEVELS};
use crate::root::DatasetRoot;
use crate::sample::{
    Annotation, CameraFrame, CameraId, ClassLabel, LidarPoint, LoadOptions, PointCloud, Sample,
};

/// The reference LiDAR channel.
pub const LIDAR_CHANNEL: &str = "LIDAR_TOP";

/// An opened nuScenes v1.0 dataset: the 13 tables of `<root>/<version>/` with every token link resolved.
#[derive(Debug)]
pub struct NuScenes {
    root: DatasetRoot,
    version: String,
    tables: Tables,
    pub(crate) index: Index,
    maps: Mutex<HashMap<String, Arc<MapGeometry>>>,
}

/// The aggregated multi-sweep cloud of one keyframe.
#[derive(Debug, Clone)]
pub struct MultiSweep {
    /// Points in the keyframe LiDAR frame, keyframe sweep first.
    pub cloud: PointCloud,
    /// Number of leading points from the keyframe sweep.
    pub keyframe_points: usize,
    /// Number of sweeps actually read (fewer than asked at the start of a scene).
    pub sweeps_read: usize,
    /// Counts over all sweeps read.
    pub stats: SweepStats,
}

/// Per-keyframe counts (see [`NuScenes::keyframe_summary`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyframeSummary {
    /// The sample token.
    pub sample_token: String,
    /// Points in the keyframe LIDAR_TOP file.
    pub points: usize,
    /// Points of the devkit's 10-sweep aggregation with 1 m close-point removal.
    pub points_10_sweeps: usize,
    /// Annotations per detection class, indexed by [`DetectionClass::index`].
    pub annotations: [usize; 10],
}

impl NuScenes {
    /// Opens `<root>/<version>/` (`version` as `v1.0-mini`, `v1.0-trainval`, or a custom folder name).
    ///
    /// Reads the 13 tables and checks every token link (a dangling token is [`Error::DanglingToken`] naming the
    /// table, field and token), every pose quaternion, every `filename` (must stay inside `root`) and every
    /// scene's sample chain. No blob is read.
    pub fn open(root: impl AsRef<Path>, version: &str) -> Result<NuScenes> {
        let root = root.as_ref();
        if !is_contained(version) || version.contains('/') {
            return Err(Error::InvalidArgument(format!(
                "version {version:?} is not a plain folder name"
            )));
        }
        let tables = Tables::read_dir(&root.join(version))?;
        Self::from_tables(root, version, tables)
    }

    /// A dataset of tables already in memory (read elsewhere, or built by a test or a fuzzer): the same link,
    /// pose and filename checks as [`NuScenes::open`]; blobs are read from under `root` when asked for.
    pub fn from_tables(root: impl AsRef<Path>, version: &str, tables: Tables) -> Result<NuScenes> {
        let root = root.as_ref();
        let index = Index::build(&tables, root)?;
        Ok(NuScenes {
            root: DatasetRoot::new(root),
            version: version.to_string(),
            tables,
            index,
            maps: Mutex::default(),
        })
    }

    /// The dataset root.
    pub fn root(&self) -> &Path {
        self.root.given()
    }

    /// The version folder name.
    pub fn version(&self) -> &str {
        &self.version
    }

    /// The raw tables.
    pub fn tables(&self) -> &Tables {
        &self.tables
    }

    /// Sample indexes (into `tables().sample`) in dataset order: scenes in table order, each in chain order.
    pub fn ordered_samples(&self) -> impl Iterator<Item = usize> + '_ {
        self.index.scene_samples.iter().flatten().copied()
    }

    /// Sample indexes of scene `scene` (index into `tables().scene`) in chain order.
    pub fn scene_samples(&self, scene: usize) -> &[usize] {
        self.index
            .scene_samples
            .get(scene)
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }

    /// The index of a sample token.
    pub fn sample_index(&self, token: &str) -> Result<usize> {
        self.index
            .sample
            .get(token)
            .copied()
            .ok_or_else(|| Error::UnknownToken {
                table: "sample",
                token: token.to_string(),
            })
    }

    /// The index of a scene name.
    pub fn scene_by_name(&self, name: &str) -> Option<usize> {
        self.index.scene_by_name.get(name).copied()
    }

    /// The scene of a sample.
    pub fn scene_of(&self, sample: usize) -> Result<&Scene> {
        let s = *self
            .index
            .sample_scene
            .get(sample)
            .ok_or(self.out_of_range(sample))?;
        Ok(&self.tables.scene[s])
    }

    /// The map location (`log.location`) of a sample.
    pub fn location_of(&self, sample: usize) -> Result<&str> {
        let s = *self
            .index
            .sample_scene
            .get(sample)
            .ok_or(self.out_of_range(sample))?;
        Ok(&self.tables.log[self.index.scene_log[s]].location)
    }

    fn out_of_range(&self, index: usize) -> Error {
        Error::IndexOutOfRange {
            index,
            len: self.tables.sample.len(),
        }
    }

    /// The keyframe `sample_data` index of `channel` in `sample` (devkit `sample['data'][channel]`).
    pub fn keyframe(&self, sample: usize, channel: &str) -> Result<usize> {
        let keyframes = self
            .index
            .sample_keyframes
            .get(sample)
            .ok_or(self.out_of_range(sample))?;
        let sensor = self.index.sensor_by_channel.get(channel).copied();
        keyframes
            .iter()
            .find(|(s, _)| Some(*s) == sensor)
            .map(|&(_, sd)| sd)
            .ok_or_else(|| Error::MissingChannel {
                sample_token: self.tables.sample[sample].token.clone(),
                channel: channel.to_string(),
            })
    }

    /// Absolute path of a blob; refuses filenames that leave the root (checked at open too) and files that
    /// resolve outside it through a symbolic link ([`Error::LinkEscapesRoot`] naming the row).
    pub fn blob_path(&self, table: &'static str, token: &str, filename: &str) -> Result<PathBuf> {
        if !is_contained(filename) {
            return Err(Error::PathEscapesRoot {
                table,
                token: token.to_string(),
                filename: filename.to_string(),
                root: self.root.given().to_path_buf(),
            });
        }
        self.root.contain(self.root.given().join(filename), || {
            format!("{table} {token} filename {filename:?}")
        })
    }

    fn sd_path(&self, sd: usize) -> Result<PathBuf> {
        let r = &self.tables.sample_data[sd];
        self.blob_path("sample_data", &r.token, &r.filename)
    }

    /// Sensor → ego of a sample_data (its calibrated sensor).
    pub fn ego_from_sensor(&self, sd: usize) -> Isometry3<f64> {
        let cs = &self.tables.calibrated_sensor[self.index.sd[sd].calib];
        isometry_from_wxyz(cs.translation, cs.rotation)
    }

    /// Ego → global of a sample_data (its ego pose).
    pub fn global_from_ego(&self, sd: usize) -> Isometry3<f64> {
        let ep = &self.tables.ego_pose[self.index.sd[sd].ego_pose];
        isometry_from_wxyz(ep.translation, ep.rotation)
    }

    /// Number of points in the keyframe LIDAR_TOP file of `sample` (file length / 20, as the devkit counts).
    pub fn keyframe_point_count(&self, sample: usize) -> Result<usize> {
        let path = self.sd_path(self.keyframe(sample, LIDAR_CHANNEL)?)?;
        let len_bytes = std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?.len();
        if len_bytes % 20 != 0 {
            return Err(Error::BadPointFile { path, len_bytes });
        }
        usize::try_from(len_bytes / 20).map_err(|_| Error::BadPointFile { path, len_bytes })
    }

    /// `LidarPointCloud.from_file_multisweep(nusc, sample, 'LIDAR_TOP', 'LIDAR_TOP', sweeps, min_distance_m)`:
    /// the keyframe and up to `sweeps - 1` previous sweeps in the keyframe LiDAR frame, with time lags.
    pub fn multisweep(&self, sample: usize, sweeps: usize, min_distance_m: f32) -> Result<MultiSweep> {
        if sweeps == 0 {
            return Err(Error::InvalidArgument(
                "sweeps must be at least 1 (it includes the keyframe)".into(),
            ));
        }
        let ref_sd = self.keyframe(sample, LIDAR_CHANNEL)?;
        let ref_rec = &self.tables.sample_data[ref_sd];
        let ref_cs = &self.tables.calibrated_sensor[self.index.sd[ref_sd].calib];
        let ref_ep = &self.tables.ego_pose[self.index.sd[ref_sd].ego_pose];
        let ref_from_global = transform_matrix(ref_cs.translation, ref_cs.rotation, true)
            * transform_matrix(ref_ep.translation, ref_ep.rotation, true);
        let ref_time_s = 1e-6 * ref_rec.timestamp as f64;
        let mut chain = vec![ref_sd];
        while chain.len() < sweeps {
            match chain.last().and_then(|&sd| self.index.sd[sd].prev) {
                Some(prev) => chain.push(prev),
                None => break,
            }
        }
        let per_sweep: Vec<(Vec<LidarPoint>, SweepStats)> = chain
            .par_iter()
            .map(|&sd| {
                let rec = &self.tables.sample_data[sd];
                let cs = &self.tables.calibrated_sensor[self.index.sd[sd].calib];
                let ep = &self.tables.ego_pose[self.index.sd[sd].ego_pose];
                let m = ref_from_global
                    * transform_matrix(ep.translation, ep.rotation, false)
                    * transform_matrix(cs.translation, cs.rotation, false);
                let time_lag_s = (ref_time_s - 1e-6 * rec.timestamp as f64) as f32;
                let floats = read_pcd_bin_floats(&self.sd_path(sd)?)?;
                let mut stats = SweepStats::default();
                let pts = transform_sweep(&floats, &m, min_distance_m, time_lag_s, &mut stats);
                Ok((pts, stats))
            })
            .collect::<Result<_>>()?;
        let total = per_sweep.iter().map(|(p, _)| p.len()).sum();
        let mut points = Vec::with_capacity(total);
        let mut stats = SweepStats::default();
        let keyframe_points = per_sweep.first().map_or(0, |(p, _)| p.len());
        for (p, s) in &per_sweep {
            points.extend_from_slice(p);
            stats.raw_points += s.raw_points;
            stats.invalid_dropped += s.invalid_dropped;
            stats.close_dropped += s.close_dropped;
        }
        Ok(MultiSweep {
            cloud: PointCloud { points },
            keyframe_points,
            sweeps_read: chain.len(),
            stats,
        })
    }

    /// `NuScenes.box_velocity` (m/s, global frame): centred difference over prev/next using sample timestamps,
    /// NaN for a lone annotation or a gap above 1.5 s (3 s when centred).
    pub fn box_velocity(&self, ann: usize) -> [f64; 3] {
        let links = &self.index.ann[ann];
        if links.prev.is_none() && links.next.is_none() {
            return [f64::NAN; 3];
        }
        let first = links.prev.unwrap_or(ann);
        let last = links.next.unwrap_or(ann);
        let (a, b) = (
            &self.tables.sample_annotation[first],
            &self.tables.sample_annotation[last],
        );
        let ts = |i: usize| 1e-6 * self.tables.sample[self.index.ann[i].sample].timestamp as f64;
        let time_diff = ts(last) - ts(first);
        let max_time_diff = if links.prev.is_some() && links.next.is_some() {
            3.0
        } else {
            1.5
        };
        if time_diff > max_time_diff {
            return [f64::NAN; 3];
        }
        std::array::from_fn(|k| (b.translation[k] - a.translation[k]) / time_diff)
    }

    /// The annotations of a sample as boxes in its keyframe LiDAR frame (devkit `get_sample_data(lidar)` boxes,
    /// with `box_velocity` rotated into the same frame). Annotations whose category is none of the 10 detection
    /// classes are left out.
    pub fn annotations(&self, sample: usize) -> Result<Vec<Annotation>> {
        let sd = self.keyframe(sample, LIDAR_CHANNEL)?;
        let lidar_from_global = (self.global_from_ego(sd) * self.ego_from_sensor(sd)).inverse();
        let mut out = Vec::new();
        for &ai in &self.index.sample_anns[sample] {
            let a = &self.tables.sample_annotation[ai];
            let links = &self.index.ann[ai];
            let category = &self.tables.category[links.category].name;
            let Some(class) = DetectionClass::from_category(category) else {
                continue;
            };
            let global_from_box = isometry_from_wxyz(a.translation, a.rotation);
            let lidar_from_box = lidar_from_global * global_from_box;
            let center = lidar_from_box.translation.vector;
            let v = lidar_from_global.rotation * Vector3::from(self.box_velocity(ai));
            let box_in_lidar = Box3d {
                center: Point3::new(center.x as f32, center.y as f32, center.z as f32),
                size_wlh_m: a.size.map(|s| s as f32),
                yaw_rad: yaw_from_rotation(&lidar_from_box.rotation) as f32,
                velocity_mps: [v.x as f32, v.y as f32],
            };
            crate::limits::check_box(&box_in_lidar).map_err(|reason| Error::BadRecord {
                table: "sample_annotation",
                token: a.token.clone(),
                reason,
            })?;
            let visibility = links.visibility.and_then(|vi| {
                let vis = &self.tables.visibility[vi];
                vis.token.parse::<u8>().ok().or_else(|| {
                    VISIBILITY_LEVELS
                        .iter()
                        .position(|l| *l == vis.level)
                        .map(|p| p as u8 + 1)
                })
            });
            out.push(Annotation {
                box_in_lidar,
                label: ClassLabel::Detection(class),
                category: category.clone(),
                attribute: links.attribute.map(|i| self.tables.attribute[i].name.clone()),
                num_lidar_pts: a.num_lidar_pts,
                num_radar_pts: a.num_radar_pts,
                instance_token: a.instance_token.clone(),
                visibility,
            });
        }
        Ok(out)
    }

    /// The six camera keyframes of a sample, decoded in parallel, in [`CameraId::NUSCENES`] order.
    pub fn cameras(&self, sample: usize) -> Result<Vec<CameraFrame>> {
        let lidar_sd = self.keyframe(sample, LIDAR_CHANNEL)?;
        let lidar_from_global = (self.global_from_ego(lidar_sd) * self.ego_from_sensor(lidar_sd)).inverse();
        CameraId::NUSCENES
            .par_iter()
            .map(|&camera| {
                let sd = self.keyframe(sample, camera.channel())?;
                let cs = &self.tables.calibrated_sensor[self.index.sd[sd].calib];
                let intrinsics = intrinsics_of(&cs.camera_intrinsic).ok_or_else(|| Error::BadRecord {
                    table: "calibrated_sensor",
                    token: cs.token.clone(),
                    reason: format!("camera {} has no 3x3 camera_intrinsic", camera.channel()),
                })?;
                let ego_from_camera = self.ego_from_sensor(sd);
                let lidar_from_camera = lidar_from_global * self.global_from_ego(sd) * ego_from_camera;
                let image = decode_image(&self.sd_path(sd)?)?;
                Ok(CameraFrame {
                    camera,
                    image,
                    intrinsics,
                    ego_from_camera,
                    lidar_from_camera,
                })
            })
            .collect()
    }

    /// Path of the map expansion file of a location: `<root>/maps/expansion/<location>.json`.
    pub fn map_expansion_path(&self, location: &str) -> Result<PathBuf> {
        let filename = format!("maps/expansion/{location}.json");
        self.blob_path("log", location, &filename)
    }

    /// The resolved map geometry of a location (read once, then cached).
    pub fn map_geometry(&self, location: &str) -> Result<Arc<MapGeometry>> {
        if let Some(g) = self.maps.lock().ok().and_then(|m| m.get(location).cloned()) {
            return Ok(g);
        }
        let path = self.map_expansion_path(location)?;
        let geometry = Arc::new(MapExpansion::read(&path)?.geometry(&path)?);
        if let Ok(mut m) = self.maps.lock() {
            m.insert(location.to_string(), geometry.clone());
        }
        Ok(geometry)
    }

    /// The BEVFusion map-segmentation target of a keyframe (6 classes on `grid`, in its LiDAR frame).
    pub fn map_target(&self, sample: usize, grid: &BevGrid) -> Result<BevMapTarget> {
        let sd = self.keyframe(sample, LIDAR_CHANNEL)?;
        let geometry = self.map_geometry(self.location_of(sample)?)?;
        geometry.rasterize(&(self.global_from_ego(sd) * self.ego_from_sensor(sd)), grid)
    }

    /// What `cargo xtask info` reports for one keyframe: its LIDAR_TOP point count, the devkit's 10-sweep
    /// `from_file_multisweep(min_distance=1.0)` point count (invalid points included, as the devkit keeps
    /// them), and its annotations per detection class (in [`DetectionClass::ALL`] order).
    pub fn keyframe_summary(&self, sample: usize) -> Result<KeyframeSummary> {
        let ms = self.multisweep(sample, 10, 1.0)?;
        let mut annotations = [0usize; 10];
        for a in self.annotations(sample)? {
            if let ClassLabel::Detection(c) = a.label {
                annotations[c.index()] += 1;
            }
        }
        Ok(KeyframeSummary {
            sample_token: self.tables.sample[sample].token.clone(),
            points: self.keyframe_point_count(sample)?,
            points_10_sweeps: ms.cloud.len() + ms.stats.invalid_dropped,
            annotations,
        })
    }

    /// Loads one keyframe as a typed [`Sample`].
    pub fn load(&self, sample: usize, options: &LoadOptions) -> Result<Sample> {
        let rec = self.tables.sample.get(sample).ok_or(self.out_of_range(sample))?;
        let sd = self.keyframe(sample, LIDAR_CHANNEL)?;
        let (sweep, cameras) = rayon::join(
            || self.multisweep(sample, options.sweeps, options.min_distance_m),
            || {
                if options.load_images {
                    self.cameras(sample)
                } else {
                    Ok(Vec::new())
                }
            },
        );
        let sweep = sweep?;
        Ok(Sample {
            token: rec.token.clone(),
            scene_name: self.scene_of(sample)?.name.clone(),
            timestamp_us: self.tables.sample_data[sd].timestamp,
            lidar: sweep.cloud,
            keyframe_points: sweep.keyframe_points,
            invalid_points_dropped: sweep.stats.invalid_dropped,
            ego_from_lidar: self.ego_from_sensor(sd),
            global_from_ego: self.global_from_ego(sd),
            cameras: cameras?,
            annotations: self.annotations(sample)?,
        })
    }
}

fn intrinsics_of(k: &[Vec<f64>]) -> Option<Matrix3<f64>> {
    if k.len() != 3 || k.iter().any(|r| r.len() != 3) {
        return None;
    }
    Some(Matrix3::from_fn(|r, c| k[r][c]))
}
