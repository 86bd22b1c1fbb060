//! One scene: spawn actors, cast every LiDAR sweep and render every camera frame at its own timestamp, then
//! annotate the keyframes and fill the scene's table rows.

use std::collections::BTreeMap;

use calico_data::nuscenes::tables::{
    CalibratedSensor, EgoPose, Instance, Log, NuSample, SampleAnnotation, SampleData, Scene as SceneRecord,
};
use nalgebra::{Isometry3, Point3};
use parry3d::math::Vec3;
use rand::Rng;
use rayon::prelude::*;

use crate::annotate::{BoxAt, TruthBox, count_points_in_boxes, visibility};
use crate::config::Location;
use crate::dataset::{Ctx, KeyframeTruth, LIDAR_CHANNEL, ego_pose_numbers, iso, write_bytes};
use crate::error::{Error, Result};
use crate::lidar::{Sweep, encode_pcd_bin};
use crate::raycast::{Layer, Scene};
use crate::rng::{Domain, key_hash, rng_for, token};
use crate::timeline::{BASE_TIMESTAMP_US, Frame, Timeline, local_time_strings, log_name};
use crate::traffic::SceneActors;
use crate::traffic::spawn::spawn_scene;
use crate::world::World;

/// LIDAR_TOP extrinsic: translation (m) and `[w, x, y, z]` (yaw -90 deg: sensor x right, y forward).
pub const LIDAR_TRANSLATION_M: [f64; 3] = [0.985793, 0.0, 1.84019];
/// See [`LIDAR_TRANSLATION_M`].
pub const LIDAR_ROTATION_WXYZ: [f64; 4] = [
    std::f64::consts::FRAC_1_SQRT_2,
    0.0,
    0.0,
    -std::f64::consts::FRAC_1_SQRT_2,
];
/// Eye point for visibility rays, in the ego frame (the middle of the camera rig).
const RIG_EYE_M: [f64; 3] = [1.0, 0.0, 1.55];

/// Table rows and truth of one scene.
pub(crate) struct SceneOut {
    pub location: Location,
    pub log: Log,
    pub scene: SceneRecord,
    pub samples: Vec<NuSample>,
    pub sample_data: Vec<SampleData>,
    pub ego_pose: Vec<EgoPose>,
    pub calibrated_sensor: Vec<CalibratedSensor>,
    pub instances: Vec<Instance>,
    pub annotations: Vec<SampleAnnotation>,
    pub truth: Vec<KeyframeTruth>,
    pub lidar_sweeps: usize,
    pub camera_images: usize,
}

struct SceneCtx<'a> {
    ctx: &'a Ctx<'a>,
    index: usize,
    world: &'a World,
    actors: SceneActors,
    fixed: Layer,
    logfile: String,
}

impl SceneCtx<'_> {
    fn moving_layer(&self, t_s: f32) -> Layer {
        let parts = self
            .actors
            .actors
            .iter()
            .enumerate()
            .filter(|(_, a)| a.motion.is_moving())
            .flat_map(|(k, a)| a.global_parts(t_s).into_iter().map(move |p| (p, Some(k as u32))))
            .collect();
        Layer::new(parts)
    }

    fn global_from_ego(&self, t_s: f64) -> Isometry3<f64> {
        let s = self.actors.ego.state_at(t_s as f32);
        let (t, q) = ego_pose_numbers(s.xy, s.yaw_rad);
        iso(t, q)
    }

    fn blob_path(&self, channel: &str, frame: &Frame, ext: &str) -> String {
        let folder = if frame.is_key { "samples" } else { "sweeps" };
        format!(
            "{folder}/{channel}/{}__{channel}__{}.{ext}",
            self.logfile, frame.timestamp_us
        )
    }

    fn lidar_sweep(&self, m: usize, frame: &Frame) -> Result<(usize, Option<Sweep>)> {
        let moving = self.moving_layer(frame.t_s as f32);
        let scene = Scene {
            grid: &self.world.grid,
            layers: [&self.world.statics, &self.fixed, &moving],
        };
        let pose = self.global_from_ego(frame.t_s) * iso(LIDAR_TRANSLATION_M, LIDAR_ROTATION_WXYZ);
        let (rot, origin) = glam_pose(&pose);
        let key = key_hash(
            self.ctx.cfg.seed,
            Domain::LidarNoise,
            &[self.index as u64, m as u64],
        );
        let sweep = self.ctx.lidar.scan(&scene, rot, origin, key);
        let rel = self.blob_path(LIDAR_CHANNEL, frame, "pcd.bin");
        write_bytes(&self.ctx.out.join(&rel), &encode_pcd_bin(&sweep.points))?;
        (self.ctx.progress)(1);
        Ok((sweep.points.len(), frame.is_key.then_some(sweep)))
    }

    fn camera_frame(&self, frame: &Frame) -> Result<()> {
        let moving = self.moving_layer(frame.t_s as f32);
        let scene = Scene {
            grid: &self.world.grid,
            layers: [&self.world.statics, &self.fixed, &moving],
        };
        let global_from_ego = self.global_from_ego(frame.t_s);
        for cam in &self.ctx.cameras {
            let rgb = cam.render(&scene, &(global_from_ego * cam.ego_from_camera), 400.0);
            let rel = self.blob_path(cam.spec.channel, frame, "jpg");
            let path = self.ctx.out.join(&rel);
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, self.ctx.cfg.cameras.jpeg_quality)
                .encode(&rgb, cam.width, cam.height, image::ExtendedColorType::Rgb8)
                .map_err(|e| Error::Encode {
                    path: path.clone(),
                    reason: e.to_string(),
                })?;
            write_bytes(&path, &jpeg)?;
        }
        (self.ctx.progress)(1);
        Ok(())
    }
}

fn glam_pose(pose: &Isometry3<f64>) -> (glamx::Rot3, Vec3) {
    let q = pose.rotation;
    let t = pose.translation.vector;
    (
        glamx::Rot3::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize(),
        Vec3::new(t.x as f32, t.y as f32, t.z as f32),
    )
}

/// Generates scene `index` of the run: blobs on disk, rows in memory.
pub(crate) fn generate_scene(ctx: &Ctx<'_>, index: usize) -> Result<SceneOut> {
    let cfg = ctx.cfg;
    let location = cfg.locations[index % cfg.locations.len()];
    let world = ctx.world(location)?;
    let mut rng = rng_for(cfg.seed, Domain::Traffic, &[index as u64]);
    let t0 = BASE_TIMESTAMP_US + index as i64 * 3_600_000_000 + rng.random_range(0..600i64) * 1_000_000;
    let rate = cfg.cameras.enabled.then_some(cfg.cameras.rate);
    let timeline = Timeline::new(t0, cfg.keyframes_per_scene, &cfg.lidar, rate);
    let actors = spawn_scene(&world.grid, &cfg.traffic, timeline.duration_s() as f32, &mut rng).ok_or(
        Error::NoRoute {
            location: location.name(),
        },
    )?;
    let fixed_parts = actors
        .actors
        .iter()
        .enumerate()
        .filter(|(_, a)| !a.motion.is_moving())
        .flat_map(|(k, a)| a.global_parts(0.0).into_iter().map(move |p| (p, Some(k as u32))))
        .collect();
    let sc = SceneCtx {
        ctx,
        index,
        world,
        actors,
        fixed: Layer::new(fixed_parts),
        logfile: log_name(t0, location),
    };
    let lidar: Vec<(usize, Option<Sweep>)> = timeline
        .lidar
        .par_iter()
        .enumerate()
        .map(|(m, f)| sc.lidar_sweep(m, f))
        .collect::<Result<_>>()?;
    timeline.camera.par_iter().try_for_each(|f| sc.camera_frame(f))?;
    let key_sweeps: Vec<Sweep> = lidar.into_iter().filter_map(|(_, s)| s).collect();
    Ok(tables_of(&sc, &timeline, &key_sweeps, location))
}

fn tables_of(sc: &SceneCtx<'_>, tl: &Timeline, key_sweeps: &[Sweep], location: Location) -> SceneOut {
    let cfg = sc.ctx.cfg;
    let (seed, i) = (cfg.seed, sc.index as u64);
    let scene_token = token(seed, Domain::SceneToken, &[i, 0]);
    let log_token = token(seed, Domain::SceneToken, &[i, 1]);
    let sample_tokens: Vec<String> = (0..tl.keyframes_s.len())
        .map(|k| token(seed, Domain::SceneToken, &[i, 2, k as u64]))
        .collect();
    let samples = tl
        .keyframes_s
        .iter()
        .enumerate()
        .map(|(k, &t)| NuSample {
            token: sample_tokens[k].clone(),
            timestamp: tl.t0_us + (t * 1e6).round() as i64,
            prev: if k > 0 {
                sample_tokens[k - 1].clone()
            } else {
                String::new()
            },
            next: sample_tokens.get(k + 1).cloned().unwrap_or_default(),
            scene_token: scene_token.clone(),
        })
        .collect::<Vec<_>>();
    let (date, _) = local_time_strings(tl.t0_us, location);
    let log = Log {
        token: log_token.clone(),
        logfile: sc.logfile.clone(),
        vehicle: location.vehicle().to_string(),
        date_captured: date,
        location: location.name().to_string(),
    };
    let mut out = SceneOut {
        location,
        log,
        scene: SceneRecord {
            token: scene_token,
            log_token,
            nbr_samples: samples.len() as u32,
            first_sample_token: sample_tokens.first().cloned().unwrap_or_default(),
            last_sample_token: sample_tokens.last().cloned().unwrap_or_default(),
            name: format!("scene-{:04}", sc.index + 1),
            description: format!("calico-sim synthetic drive, {}", location.name()),
        },
        samples,
        sample_data: Vec::new(),
        ego_pose: Vec::new(),
        calibrated_sensor: Vec::new(),
        instances: Vec::new(),
        annotations: Vec::new(),
        truth: Vec::new(),
        lidar_sweeps: tl.lidar.len(),
        camera_images: tl.camera.len() * sc.ctx.cameras.len(),
    };
    sensor_rows(sc, tl, &sample_tokens, &mut out);
    annotation_rows(sc, tl, key_sweeps, &sample_tokens, &mut out);
    out
}

/// What one channel contributes to the tables.
struct ChannelRows<'a> {
    name: &'static str,
    intrinsic: Vec<Vec<f64>>,
    ego_from_sensor: Isometry3<f64>,
    frames: &'a [Frame],
    size: [u32; 2],
    format: &'static str,
}

/// calibrated_sensor, sample_data and ego_pose rows of every channel.
fn sensor_rows(sc: &SceneCtx<'_>, tl: &Timeline, sample_tokens: &[String], out: &mut SceneOut) {
    let (seed, i) = (sc.ctx.cfg.seed, sc.index as u64);
    let mut channels = vec![ChannelRows {
        name: LIDAR_CHANNEL,
        intrinsic: Vec::new(),
        ego_from_sensor: iso(LIDAR_TRANSLATION_M, LIDAR_ROTATION_WXYZ),
        frames: &tl.lidar,
        size: [0, 0],
        format: "pcd",
    }];
    for cam in &sc.ctx.cameras {
        channels.push(ChannelRows {
            name: cam.spec.channel,
            intrinsic: cam.intrinsic_rows(),
            ego_from_sensor: cam.ego_from_camera,
            frames: &tl.camera,
            size: [cam.width, cam.height],
            format: "jpg",
        });
    }
    for (ch, c) in channels.into_iter().enumerate() {
        let ChannelRows {
            name,
            intrinsic: k,
            ego_from_sensor,
            frames,
            size: [w, h],
            format,
        } = c;
        let cs_token = token(seed, Domain::MetaToken, &[1, i, ch as u64]);
        let q = ego_from_sensor.rotation;
        let t = ego_from_sensor.translation.vector;
        out.calibrated_sensor.push(CalibratedSensor {
            token: cs_token.clone(),
            sensor_token: sc.ctx.sensor_tokens[ch].clone(),
            translation: if ch == 0 {
                LIDAR_TRANSLATION_M
            } else {
                [t.x, t.y, t.z]
            },
            rotation: if ch == 0 {
                LIDAR_ROTATION_WXYZ
            } else {
                [q.w, q.i, q.j, q.k]
            },
            camera_intrinsic: k,
        });
        let sd: Vec<String> = (0..frames.len())
            .map(|f| token(seed, Domain::DataToken, &[i, ch as u64, f as u64, 0]))
            .collect();
        for (f, frame) in frames.iter().enumerate() {
            let ep = token(seed, Domain::DataToken, &[i, ch as u64, f as u64, 1]);
            let s = sc.actors.ego.state_at(frame.t_s as f32);
            let (translation, rotation) = ego_pose_numbers(s.xy, s.yaw_rad);
            out.ego_pose.push(EgoPose {
                token: ep.clone(),
                timestamp: frame.timestamp_us,
                rotation,
                translation,
            });
            let ext = if format == "pcd" { "pcd.bin" } else { "jpg" };
            out.sample_data.push(SampleData {
                token: sd[f].clone(),
                sample_token: sample_tokens[frame.sample.min(sample_tokens.len() - 1)].clone(),
                ego_pose_token: ep,
                calibrated_sensor_token: cs_token.clone(),
                timestamp: frame.timestamp_us,
                fileformat: format.to_string(),
                is_key_frame: frame.is_key,
                height: h,
                width: w,
                filename: sc.blob_path(name, frame, ext),
                prev: if f > 0 { sd[f - 1].clone() } else { String::new() },
                next: sd.get(f + 1).cloned().unwrap_or_default(),
            });
        }
    }
}

/// Instances and sample_annotation rows, with the truth of every keyframe.
fn annotation_rows(
    sc: &SceneCtx<'_>,
    tl: &Timeline,
    key_sweeps: &[Sweep],
    sample_tokens: &[String],
    out: &mut SceneOut,
) {
    let cfg = sc.ctx.cfg;
    let (seed, i) = (cfg.seed, sc.index as u64);
    let range = f64::from(cfg.traffic.annotation_range_m);
    let lidar_key: Vec<&Frame> = tl.lidar.iter().filter(|f| f.is_key).collect();
    // Per keyframe: (actor index, box, points, visibility), computed in parallel.
    let per_key: Vec<Vec<(usize, BoxAt, u32, u8)>> = tl
        .keyframes_s
        .par_iter()
        .enumerate()
        .map(|(k, &t)| {
            let ts = t as f32;
            let global_from_ego = sc.global_from_ego(t);
            let ego_xy = global_from_ego.translation.vector;
            let chosen: Vec<(usize, BoxAt)> = sc
                .actors
                .actors
                .iter()
                .enumerate()
                .map(|(a, actor)| (a, BoxAt::of(actor, ts)))
                .filter(|(_, b)| (b.center_m[0] - ego_xy.x).hypot(b.center_m[1] - ego_xy.y) <= range)
                .collect();
            let boxes: Vec<BoxAt> = chosen.iter().map(|(_, b)| b.clone()).collect();
            let global_from_lidar = global_from_ego * iso(LIDAR_TRANSLATION_M, LIDAR_ROTATION_WXYZ);
            let counts = key_sweeps.get(k).map_or_else(
                || vec![0; boxes.len()],
                |s| count_points_in_boxes(&s.points, &global_from_lidar, &boxes),
            );
            let moving = sc.moving_layer(ts);
            let scene = Scene {
                grid: &sc.world.grid,
                layers: [&sc.world.statics, &sc.fixed, &moving],
            };
            let eye = global_from_ego * Point3::from(RIG_EYE_M);
            let eye = Vec3::new(eye.x as f32, eye.y as f32, eye.z as f32);
            chosen
                .into_iter()
                .zip(counts)
                .map(|((a, b), n)| {
                    (
                        a,
                        b,
                        n,
                        visibility(&scene, eye, &sc.actors.actors[a], a as u32, ts),
                    )
                })
                .collect()
        })
        .collect();
    // Chains per actor, in keyframe order.
    let mut chains: BTreeMap<usize, Vec<(usize, usize)>> = BTreeMap::new();
    for (k, anns) in per_key.iter().enumerate() {
        for (j, (a, ..)) in anns.iter().enumerate() {
            chains.entry(*a).or_default().push((k, j));
        }
    }
    let ann_token = |a: usize, k: usize| token(seed, Domain::AnnotationToken, &[i, a as u64, 1, k as u64]);
    let mut truth: Vec<Vec<TruthBox>> = per_key.iter().map(|v| Vec::with_capacity(v.len())).collect();
    let mut rows: Vec<Vec<Option<SampleAnnotation>>> = per_key.iter().map(|v| vec![None; v.len()]).collect();
    for (&a, chain) in &chains {
        let actor = &sc.actors.actors[a];
        let category = actor.kind.category();
        let inst = token(seed, Domain::AnnotationToken, &[i, a as u64, 0]);
        let attr_tokens: Vec<String> = actor
            .attribute()
            .and_then(|n| sc.ctx.attribute_tokens.get(n).cloned())
            .into_iter()
            .collect();
        for (c, &(k, j)) in chain.iter().enumerate() {
            let (_, b, n, vis) = &per_key[k][j];
            let tok = ann_token(a, k);
            rows[k][j] = Some(SampleAnnotation {
                token: tok.clone(),
                sample_token: sample_tokens[k].clone(),
                instance_token: inst.clone(),
                visibility_token: vis.to_string(),
                attribute_tokens: attr_tokens.clone(),
                translation: b.center_m,
                size: b.size_wlh_m,
                rotation: b.rotation_wxyz(),
                prev: if c > 0 {
                    ann_token(a, chain[c - 1].0)
                } else {
                    String::new()
                },
                next: chain
                    .get(c + 1)
                    .map(|&(k2, _)| ann_token(a, k2))
                    .unwrap_or_default(),
                num_lidar_pts: *n,
                num_radar_pts: 0,
            });
        }
        out.instances.push(Instance {
            token: inst,
            category_token: sc.ctx.category_tokens.get(category).cloned().unwrap_or_default(),
            nbr_annotations: chain.len() as u32,
            first_annotation_token: chain.first().map(|&(k, _)| ann_token(a, k)).unwrap_or_default(),
            last_annotation_token: chain.last().map(|&(k, _)| ann_token(a, k)).unwrap_or_default(),
        });
    }
    for (k, anns) in per_key.iter().enumerate() {
        for (j, (a, b, n, vis)) in anns.iter().enumerate() {
            let actor = &sc.actors.actors[*a];
            let Some(row) = rows[k][j].take() else { continue };
            truth[k].push(TruthBox {
                annotation_token: row.token.clone(),
                instance_token: row.instance_token.clone(),
                category: actor.kind.category(),
                attribute: actor.attribute(),
                center_m: b.center_m,
                size_wlh_m: b.size_wlh_m,
                yaw_rad: b.yaw_rad,
                velocity_mps: b.velocity_mps,
                num_lidar_pts: *n,
                visibility: *vis,
            });
            out.annotations.push(row);
        }
    }
    for (k, boxes) in truth.into_iter().enumerate() {
        let frame = lidar_key[k.min(lidar_key.len() - 1)];
        out.truth.push(KeyframeTruth {
            sample_token: sample_tokens[k].clone(),
            scene_name: out.scene.name.clone(),
            timestamp_us: frame.timestamp_us,
            lidar_filename: sc.blob_path(LIDAR_CHANNEL, frame, "pcd.bin"),
            lidar_points: key_sweeps.get(k).map_or(0, |s| s.points.len()),
            global_from_lidar: sc.global_from_ego(tl.keyframes_s[k])
                * iso(LIDAR_TRANSLATION_M, LIDAR_ROTATION_WXYZ),
            boxes,
        });
    }
}
