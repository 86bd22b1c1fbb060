//! The synthetic world written as a Waymo Open Dataset v1 folder: one TFRecord of `Frame` protos per segment.
//!
//! [`generate_waymo`] drives the same worlds and traffic as the nuScenes writer and writes, per segment
//! (`scenes` of them), `segment-<context>_with_camera_labels.tfrecord` with `keyframes_per_scene` frames at
//! 10 Hz, every frame labelled. Each frame holds:
//!
//! - the five lasers of [`rig::laser_rig`] as range images (`[H, W, 4]`: range, intensity / 255, elongation 0,
//!   no-label-zone -1): TOP is the simulator's 32-beam LiDAR with explicit inclinations and the nuScenes
//!   mounting (so the azimuth correction is not zero), plus its per-pixel pose; the four short-range lasers use
//!   uniform inclinations. Rays are cast through the pixel centres of the official conversion, so the reader's
//!   points are the simulator's points. The simulator casts a sweep from one pose, so the per-pixel pose is the
//!   frame pose at every pixel. Its rays have one return: the second-return images are written, valid and
//!   empty (range 0). No camera projections, flow or segmentation are written.
//! - the five cameras of [`rig::WAYMO_CAMERAS`] as JPEGs with their Waymo calibrations (Waymo camera axes,
//!   global shutter) and the image pose;
//! - laser labels ([`labels::waymo_type`]) of the objects within `traffic.annotation_range_m`, in the vehicle
//!   frame, with speed, point counts over the written points and the LEVEL_1 / LEVEL_2 difficulty they imply;
//! - the context (name, calibrations), the pose (`global_from_vehicle`, the ego pose) and the timestamp.
//!
//! Files are written atomically through calico-data's `write_frames`; the bytes depend only on the seed and the
//! config (not on the thread count).

pub mod labels;
pub mod rig;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_data::waymo::proto::{self, CameraName, LaserName};
use calico_data::waymo::{compress_matrix_float, transform_from_matrix, write_frames};
use nalgebra::{Isometry3, Point3};
use parry3d::math::Vec3;
use rand::Rng;
use rayon::prelude::*;

use crate::annotate::BoxAt;
use crate::camera::CameraModel;
use crate::config::{Location, SimConfig};
use crate::dataset::{ego_pose_numbers, iso};
use crate::error::{Error, Result};
use crate::lidar::LidarModel;
use crate::raycast::{Layer, Scene};
use crate::rng::{Domain, key_hash, rng_for, token};
use crate::timeline::BASE_TIMESTAMP_US;
use crate::traffic::SceneActors;
use crate::traffic::spawn::spawn_scene;
use crate::world::World;
use labels::{TruthLabel, count_in_box, difficulty, label_proto, vehicle_box, waymo_type};
use rig::{LaserSpec, camera_calibration, camera_model, laser_rig};

/// Seconds between Waymo frames (10 Hz).
pub const FRAME_INTERVAL_S: f64 = 0.1;

/// What [`generate_waymo`] keeps in memory for the caller besides the files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WaymoOptions {
    /// Keep every written point in [`WaymoFrameTruth::points`] (for round-trip tests; memory grows with it).
    pub keep_points: bool,
}

/// One written laser return.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthPoint {
    /// Which laser.
    pub laser: LaserName,
    /// Range image row (0 = highest beam).
    pub row: u16,
    /// Range image column.
    pub col: u16,
    /// The point the ray hit, in the frame's vehicle frame (m).
    pub xyz_m: [f32; 3],
    /// Range from the laser (m).
    pub range_m: f32,
    /// Intensity as written (0..1).
    pub intensity: f32,
}

/// A written camera and its calibration.
#[derive(Debug, Clone)]
pub struct TruthCamera {
    /// Which camera.
    pub name: CameraName,
    /// The camera model (optical frame, `ego_from_camera` = vehicle from optical camera, intrinsics).
    pub model: CameraModel,
}

/// The ground truth of one written frame.
#[derive(Debug, Clone)]
pub struct WaymoFrameTruth {
    /// The segment's context name.
    pub context_name: String,
    /// Frame timestamp (µs).
    pub timestamp_micros: i64,
    /// `Frame.pose`.
    pub global_from_vehicle: Isometry3<f64>,
    /// First-return points per laser, in [`rig::laser_rig`] order.
    pub points_per_laser: [usize; 5],
    /// Every written point, sorted as the reader returns them (laser name, then row-major); empty unless
    /// [`WaymoOptions::keep_points`].
    pub points: Vec<TruthPoint>,
    /// The laser labels in file order.
    pub labels: Vec<TruthLabel>,
}

/// What [`generate_waymo`] wrote.
#[derive(Debug, Clone)]
pub struct WaymoSummary {
    /// Output folder.
    pub root: PathBuf,
    /// The segment files, in segment order.
    pub files: Vec<PathBuf>,
    /// Frames written.
    pub frames: usize,
    /// Labels per `TYPE_*` name.
    pub labels_per_type: BTreeMap<&'static str, usize>,
    /// Mean points (all lasers, first return) per frame.
    pub mean_points_per_frame: f64,
    /// The lasers of every frame.
    pub lasers: Vec<LaserSpec>,
    /// The cameras of every frame (empty when cameras are disabled).
    pub cameras: Vec<TruthCamera>,
    /// Wall time (s).
    pub wall_s: f64,
    /// Truth per frame, segments in order, frames in time order.
    pub frame_truth: Vec<WaymoFrameTruth>,
}

/// Progress units [`generate_waymo`] reports: one per frame.
pub fn waymo_work_units(cfg: &SimConfig) -> u64 {
    (cfg.scenes * cfg.keyframes_per_scene) as u64
}

/// The context name of segment `index`: Waymo's `<id>_<start s>_<ms>_<end s>_<ms>` pattern, with a 19-digit id
/// from the seed and the segment's start and end in seconds since the first segment's base time.
pub fn context_name(seed: u64, index: usize, start_us: i64, frames: usize) -> String {
    let id = key_hash(seed, Domain::SceneToken, &[index as u64, 0x3a70]) % 10_000_000_000_000_000_000;
    let start_ms = (start_us - BASE_TIMESTAMP_US).max(0) / 1000;
    let end_ms = start_ms + (frames as f64 * FRAME_INTERVAL_S * 1000.0).round() as i64;
    format!(
        "{id:019}_{}_{:03}_{}_{:03}",
        start_ms / 1000,
        start_ms % 1000,
        end_ms / 1000,
        end_ms % 1000
    )
}

struct Ctx<'a> {
    cfg: &'a SimConfig,
    worlds: Vec<Option<World>>,
    lasers: Vec<LaserSpec>,
    models: Vec<LidarModel>,
    cameras: Vec<TruthCamera>,
    calibrations: proto::Context,
    options: WaymoOptions,
    progress: &'a (dyn Fn(u64) + Sync),
}

/// Writes the Waymo version of the world of `cfg` into `out`, which must be empty or not exist yet.
pub fn generate_waymo(
    cfg: &SimConfig,
    out: &Path,
    options: &WaymoOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<WaymoSummary> {
    cfg.validate()?;
    let start = Instant::now();
    if out.exists() {
        let mut entries = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?;
        if entries.next().is_some() {
            return Err(Error::InvalidArgument(format!(
                "output folder {} is not empty; choose an empty or new folder",
                out.display()
            )));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let used: Vec<Location> = Location::ALL
        .into_iter()
        .filter(|l| (0..cfg.scenes).any(|i| cfg.locations[i % cfg.locations.len()] == *l))
        .collect();
    let mut worlds: Vec<Option<World>> = (0..4).map(|_| None).collect();
    let built: Vec<World> = used
        .par_iter()
        .map(|&l| World::generate(&cfg.world, l, cfg.seed))
        .collect();
    for w in built {
        let idx = w.location.index();
        worlds[idx] = Some(w);
    }
    let lasers = laser_rig(&cfg.lidar);
    let models = lasers.iter().map(|l| l.model(cfg.lidar.range_noise_m)).collect();
    let cameras: Vec<TruthCamera> = if cfg.cameras.enabled {
        rig::WAYMO_CAMERAS
            .iter()
            .map(|s| TruthCamera {
                name: s.name,
                model: camera_model(s, cfg.cameras.image_scale),
            })
            .collect()
    } else {
        Vec::new()
    };
    let calibrations = proto::Context {
        name: None,
        camera_calibrations: cameras
            .iter()
            .map(|c| camera_calibration(c.name, &c.model))
            .collect(),
        laser_calibrations: lasers.iter().map(LaserSpec::calibration).collect(),
    };
    let ctx = Ctx {
        cfg,
        worlds,
        lasers,
        models,
        cameras,
        calibrations,
        options: *options,
        progress,
    };
    let segments: Vec<(PathBuf, Vec<WaymoFrameTruth>)> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| segment(&ctx, out, i))
        .collect::<Result<_>>()?;
    let mut summary = WaymoSummary {
        root: out.to_path_buf(),
        files: Vec::new(),
        frames: 0,
        labels_per_type: BTreeMap::new(),
        mean_points_per_frame: 0.0,
        lasers: ctx.lasers.clone(),
        cameras: ctx.cameras.clone(),
        wall_s: 0.0,
        frame_truth: Vec::new(),
    };
    for (file, frames) in segments {
        summary.files.push(file);
        summary.frame_truth.extend(frames);
    }
    summary.frames = summary.frame_truth.len();
    let mut points = 0usize;
    for f in &summary.frame_truth {
        points += f.points_per_laser.iter().sum::<usize>();
        for l in &f.labels {
            *summary
                .labels_per_type
                .entry(calico_data::waymo::label_type_name(l.label_type))
                .or_default() += 1;
        }
    }
    summary.mean_points_per_frame = points as f64 / summary.frames.max(1) as f64;
    summary.wall_s = start.elapsed().as_secs_f64();
    Ok(summary)
}

/// Scene layers: stationary objects (built once) and moving ones at a time.
fn actor_layer(actors: &SceneActors, moving: bool, t_s: f32) -> Layer {
    let parts = actors
        .actors
        .iter()
        .enumerate()
        .filter(|(_, a)| a.motion.is_moving() == moving)
        .flat_map(|(k, a)| a.global_parts(t_s).into_iter().map(move |p| (p, Some(k as u32))))
        .collect();
    Layer::new(parts)
}

struct Segment<'a> {
    ctx: &'a Ctx<'a>,
    index: usize,
    name: String,
    t0_us: i64,
    world: &'a World,
    actors: SceneActors,
    fixed: Layer,
}

fn segment(ctx: &Ctx<'_>, out: &Path, index: usize) -> Result<(PathBuf, Vec<WaymoFrameTruth>)> {
    let cfg = ctx.cfg;
    let location = cfg.locations[index % cfg.locations.len()];
    let world = ctx.worlds[location.index()].as_ref().ok_or(Error::NoRoute {
        location: location.name(),
    })?;
    let mut rng = rng_for(cfg.seed, Domain::Traffic, &[index as u64]);
    let t0_us = BASE_TIMESTAMP_US + index as i64 * 3_600_000_000 + rng.random_range(0..600i64) * 1_000_000;
    let n = cfg.keyframes_per_scene;
    let duration_s = (n as f64 * FRAME_INTERVAL_S) as f32;
    let actors = spawn_scene(&world.grid, &cfg.traffic, duration_s, &mut rng).ok_or(Error::NoRoute {
        location: location.name(),
    })?;
    let seg = Segment {
        ctx,
        index,
        name: context_name(cfg.seed, index, t0_us, n),
        t0_us,
        world,
        fixed: actor_layer(&actors, false, 0.0),
        actors,
    };
    let frames: Vec<(proto::Frame, WaymoFrameTruth)> = (0..n)
        .into_par_iter()
        .map(|k| seg.frame(k))
        .collect::<Result<_>>()?;
    let path = out.join(format!("segment-{}_with_camera_labels.tfrecord", seg.name));
    let (protos, truth): (Vec<proto::Frame>, Vec<WaymoFrameTruth>) = frames.into_iter().unzip();
    write_frames(&path, &protos)?;
    Ok((path, truth))
}

fn glam_pose(pose: &Isometry3<f64>) -> (glamx::Rot3, Vec3) {
    let q = pose.rotation;
    let t = pose.translation.vector;
    (
        glamx::Rot3::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize(),
        Vec3::new(t.x as f32, t.y as f32, t.z as f32),
    )
}

/// One laser's first-return range image and the points written into it.
struct LaserImage {
    image: Vec<f32>,
    points: Vec<TruthPoint>,
}

impl Segment<'_> {
    fn frame(&self, k: usize) -> Result<(proto::Frame, WaymoFrameTruth)> {
        let ctx = self.ctx;
        let t_s = k as f64 * FRAME_INTERVAL_S;
        let timestamp_micros = self.t0_us + (t_s * 1e6).round() as i64;
        let moving = actor_layer(&self.actors, true, t_s as f32);
        let scene = Scene {
            grid: &self.world.grid,
            layers: [&self.world.statics, &self.fixed, &moving],
        };
        let ego = self.actors.ego.state_at(t_s as f32);
        let (t, q) = ego_pose_numbers(ego.xy, ego.yaw_rad);
        let global_from_vehicle = iso(t, q);
        let mut images = Vec::with_capacity(ctx.lasers.len());
        for (l, (spec, model)) in ctx.lasers.iter().zip(&ctx.models).enumerate() {
            let (rot, origin) = glam_pose(&(global_from_vehicle * spec.vehicle_from_laser));
            let key = key_hash(
                ctx.cfg.seed,
                Domain::LidarNoise,
                &[self.index as u64, k as u64, 0x3a70 + l as u64],
            );
            let sweep = model.scan(&scene, rot, origin, key);
            images.push(rasterize(spec, &sweep.points)?);
        }
        let pose_row = [0.0, 0.0, ego.yaw_rad, ego.xy[0], ego.xy[1], 0.0f32];
        let top = &ctx.lasers[0];
        let pixel_pose: Vec<f32> = (0..top.rows * top.cols).flat_map(|_| pose_row).collect();
        let labels = self.labels(t_s, &global_from_vehicle, &images);
        let frame_pose = transform_from_matrix(&global_from_vehicle.to_homogeneous());
        let pose_timestamp = timestamp_micros as f64 * 1e-6;
        let mut camera_images = Vec::with_capacity(ctx.cameras.len());
        for cam in &ctx.cameras {
            let m = &cam.model;
            let rgb = m.render(&scene, &(global_from_vehicle * m.ego_from_camera), 400.0);
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, ctx.cfg.cameras.jpeg_quality)
                .encode(&rgb, m.width, m.height, image::ExtendedColorType::Rgb8)
                .map_err(|e| Error::Encode {
                    path: PathBuf::from(format!("{}@{timestamp_micros}/{:?}", self.name, cam.name)),
                    reason: e.to_string(),
                })?;
            camera_images.push(proto::CameraImage {
                name: Some(cam.name as i32),
                image: Some(jpeg),
                pose: Some(frame_pose.clone()),
                pose_timestamp: Some(pose_timestamp),
                shutter: Some(0.0),
                camera_trigger_time: Some(pose_timestamp),
                camera_readout_done_time: Some(pose_timestamp),
            });
        }
        let lasers = ctx
            .lasers
            .iter()
            .zip(&images)
            .map(|(spec, img)| {
                let dims = [spec.rows as i32, spec.cols as i32, 4];
                let empty = vec![0.0f32; spec.rows * spec.cols * 4];
                proto::Laser {
                    name: Some(spec.name as i32),
                    ri_return1: Some(proto::RangeImage {
                        range_image_compressed: Some(compress_matrix_float(&img.image, &dims)),
                        range_image_pose_compressed: (spec.name == LaserName::Top).then(|| {
                            compress_matrix_float(&pixel_pose, &[spec.rows as i32, spec.cols as i32, 6])
                        }),
                        ..Default::default()
                    }),
                    ri_return2: Some(proto::RangeImage {
                        range_image_compressed: Some(compress_matrix_float(&empty, &dims)),
                        ..Default::default()
                    }),
                }
            })
            .collect();
        let frame = proto::Frame {
            context: Some(proto::Context {
                name: Some(self.name.clone()),
                ..ctx.calibrations.clone()
            }),
            timestamp_micros: Some(timestamp_micros),
            pose: Some(frame_pose),
            images: camera_images,
            lasers,
            laser_labels: labels.iter().map(label_proto).collect(),
        };
        let mut points_per_laser = [0usize; 5];
        for (n, img) in points_per_laser.iter_mut().zip(&images) {
            *n = img.points.len();
        }
        let mut points = Vec::new();
        if ctx.options.keep_points {
            points = images.into_iter().flat_map(|i| i.points).collect();
            points.sort_by_key(|p| (p.laser, p.row, p.col));
        }
        (ctx.progress)(1);
        Ok((
            frame,
            WaymoFrameTruth {
                context_name: self.name.clone(),
                timestamp_micros,
                global_from_vehicle,
                points_per_laser,
                points,
                labels,
            },
        ))
    }

    fn labels(
        &self,
        t_s: f64,
        global_from_vehicle: &Isometry3<f64>,
        images: &[LaserImage],
    ) -> Vec<TruthLabel> {
        let cfg = self.ctx.cfg;
        let vehicle_from_global = global_from_vehicle.inverse();
        let range = f64::from(cfg.traffic.annotation_range_m);
        let ego = global_from_vehicle.translation.vector;
        let mut out = Vec::new();
        for (a, actor) in self.actors.actors.iter().enumerate() {
            let Some(label_type) = waymo_type(actor.kind) else {
                continue;
            };
            let b = BoxAt::of(actor, t_s as f32);
            if (b.center_m[0] - ego.x).hypot(b.center_m[1] - ego.y) > range {
                continue;
            }
            let box_in_vehicle = vehicle_box(&b, &vehicle_from_global);
            let top = count_in_box(&box_in_vehicle, images[0].points.iter().map(|p| p.xyz_m));
            let all = count_in_box(
                &box_in_vehicle,
                images.iter().flat_map(|i| i.points.iter().map(|p| p.xyz_m)),
            );
            out.push(TruthLabel {
                id: token(
                    cfg.seed,
                    Domain::AnnotationToken,
                    &[self.index as u64, a as u64, 0x3a70],
                ),
                label_type,
                box_in_vehicle,
                num_lidar_points_in_box: all,
                num_top_lidar_points_in_box: top,
                difficulty: difficulty(all),
            });
        }
        out
    }
}

/// Puts the returns of one laser's sweep (laser frame; ring index = row) into its `[H, W, 4]` range image, and
/// lists them with their vehicle-frame position.
fn rasterize(spec: &LaserSpec, points: &[crate::lidar::LidarPoint]) -> Result<LaserImage> {
    let (h, w) = (spec.rows, spec.cols);
    let mut image = vec![0.0f32; h * w * 4];
    for px in image.chunks_exact_mut(4) {
        px[3] = -1.0;
    }
    let mut out = Vec::with_capacity(points.len());
    for p in points {
        let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let range = (x * x + y * y + z * z).sqrt();
        if range <= 0.0 {
            continue;
        }
        let row = p[4] as usize;
        let col = spec.column_of(y.atan2(x));
        let at = (row * w + col) * 4;
        if row >= h || image[at] > 0.0 {
            return Err(Error::InvalidArgument(format!(
                "{:?} laser: two returns for pixel ({row}, {col})",
                spec.name
            )));
        }
        let intensity = p[3] / 255.0;
        image[at] = range as f32;
        image[at + 1] = intensity;
        let v = spec.vehicle_from_laser * Point3::new(x, y, z);
        out.push(TruthPoint {
            laser: spec.name,
            row: row as u16,
            col: col as u16,
            xyz_m: [v.x as f32, v.y as f32, v.z as f32],
            range_m: range as f32,
            intensity,
        });
    }
    Ok(LaserImage { image, points: out })
}
