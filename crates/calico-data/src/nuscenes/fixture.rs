//! A small hand-made nuScenes dataset writer for tests, benchmarks and the devkit parity check.
//!
//! This is not the synthetic driving world (that is calico-sim); it writes a geometrically simple but
//! format-complete dataset: the 13 tables, LIDAR_TOP keyframes and sweeps with random points (including points
//! near the sensor, which close-point removal must drop), six camera JPEGs, tracked annotations of all 23
//! categories (some single-annotation, so their velocity is NaN), a semantic-prior PNG, a map expansion with all
//! six BEVFusion layers along the ego path, and a `splits.json`. Everything is deterministic from the seed.

use std::f64::consts::PI;
use std::path::Path;

use calico_geometry::frames::wxyz_from_rotation;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::nuscenes::map::{
    CarparkArea, DrivableArea, LaneDivider, MapExpansion, MapLine, MapNode, MapPolygon, PedCrossing,
    PolygonRecord, RoadDivider, StopLine,
};
use crate::nuscenes::splits::{CustomSplits, custom_splits_path};
use crate::nuscenes::tables::write_atomic;
use crate::nuscenes::tables::*;
use crate::sample::CameraId;

/// What [`write_fixture`] writes.
#[derive(Debug, Clone, PartialEq)]
pub struct FixtureSpec {
    /// Version folder name.
    pub version: String,
    /// Number of scenes.
    pub scenes: usize,
    /// Keyframes per scene.
    pub samples_per_scene: usize,
    /// LiDAR sweeps per 0.5 s keyframe interval (10 = 20 Hz, as nuScenes).
    pub sweeps_per_interval: usize,
    /// Sweeps recorded before the first keyframe of each scene.
    pub lead_sweeps: usize,
    /// Points per LiDAR file.
    pub points_per_sweep: usize,
    /// Camera image `[width, height]`; `None` writes no camera data at all.
    pub image_size: Option<[u32; 2]>,
    /// Tracked objects per scene.
    pub objects_per_scene: usize,
    /// Seed of every random choice.
    pub seed: u64,
}

impl FixtureSpec {
    /// A tiny dataset for unit tests: 2 scenes × 3 keyframes, 4 sweeps per interval, 500 points, 64×36 images.
    pub fn tiny() -> FixtureSpec {
        FixtureSpec {
            version: "v1.0-fixture".into(),
            scenes: 2,
            samples_per_scene: 3,
            sweeps_per_interval: 4,
            lead_sweeps: 2,
            points_per_sweep: 500,
            image_size: Some([64, 36]),
            objects_per_scene: 12,
            seed: 7,
        }
    }

    /// nuScenes-sized blobs: 34,000 points per sweep, 20 Hz, 1600×900 JPEGs.
    pub fn realistic(scenes: usize, samples_per_scene: usize) -> FixtureSpec {
        FixtureSpec {
            scenes,
            samples_per_scene,
            sweeps_per_interval: 10,
            lead_sweeps: 9,
            points_per_sweep: 34_000,
            image_size: Some([1600, 900]),
            objects_per_scene: 40,
            ..FixtureSpec::tiny()
        }
    }
}

/// The fixture's map location.
pub const FIXTURE_LOCATION: &str = "singapore-onenorth";
const LOG_NAME: &str = "n015-2018-07-24-11-22-45+0800";
const KEYFRAME_US: i64 = 500_000;

fn token(kind: u64, i: usize) -> String {
    format!(
        "{kind:08x}{:024x}",
        (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ kind
    )
}

/// Ego pose of scene `s` at time `t` seconds after its start: an arc at 6 m/s with a slight pitch wobble.
fn ego_pose_at(s: usize, t: f64) -> ([f64; 3], UnitQuaternion<f64>) {
    let (v, omega) = (6.0, 0.08 * if s.is_multiple_of(2) { 1.0 } else { -1.0 });
    let yaw0 = 0.3 * s as f64;
    let yaw = yaw0 + omega * t;
    let (x0, y0) = (400.0 * s as f64 + 100.0, 150.0 + 20.0 * s as f64);
    let x = x0 + v / omega * (yaw.sin() - yaw0.sin());
    let y = y0 - v / omega * (yaw.cos() - yaw0.cos());
    let pitch = 0.01 * (3.0 * t).sin();
    let q = UnitQuaternion::from_euler_angles(0.004, pitch, yaw);
    ([x, y, 0.0], q)
}

fn camera_rotation(yaw_deg: f64) -> UnitQuaternion<f64> {
    // Camera axes in the ego frame: x right (-y), y down (-z), z forward (+x).
    let base = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians())
        * Rotation3::from_matrix_unchecked(base);
    UnitQuaternion::from_rotation_matrix(&r)
}

const CAMERA_YAWS_DEG: [f64; 6] = [0.0, -55.0, 55.0, 180.0, 110.0, -110.0];

struct Writer<'a> {
    root: &'a Path,
    spec: &'a FixtureSpec,
    t: Tables,
    rng: ChaCha8Rng,
}

/// Writes the fixture under `root` (tables in `root/<spec.version>/`) and returns its tables.
pub fn write_fixture(root: &Path, spec: &FixtureSpec) -> Result<Tables> {
    if spec.scenes == 0 || spec.samples_per_scene == 0 || spec.sweeps_per_interval == 0 {
        return Err(Error::InvalidArgument(
            "a fixture needs scenes, samples and sweeps".into(),
        ));
    }
    let mut w = Writer {
        root,
        spec,
        t: Tables::default(),
        rng: ChaCha8Rng::seed_from_u64(spec.seed),
    };
    w.static_tables()?;
    for s in 0..spec.scenes {
        w.scene(s)?;
    }
    let map = w.map_expansion();
    map.write(&create_parent(
        &root.join(format!("maps/expansion/{FIXTURE_LOCATION}.json")),
    )?)?;
    w.t.write_dir(&root.join(&spec.version))?;
    let names: Vec<String> = w.t.scene.iter().map(|s| s.name.clone()).collect();
    let split = names.len().div_ceil(2).max(1).min(names.len());
    let mut splits = CustomSplits::default();
    splits.0.insert("fixture_train".into(), names[..split].to_vec());
    splits.0.insert("fixture_val".into(), names[split..].to_vec());
    splits.write(&custom_splits_path(root, &spec.version))?;
    Ok(w.t)
}

fn create_parent(path: &Path) -> Result<std::path::PathBuf> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    Ok(path.to_path_buf())
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    write_atomic(&create_parent(path)?, |w| w.write_all(bytes))
}

impl Writer<'_> {
    fn static_tables(&mut self) -> Result<()> {
        let t = &mut self.t;
        for (i, name) in ATTRIBUTE_NAMES.iter().enumerate() {
            t.attribute.push(Attribute {
                token: token(1, i),
                name: (*name).into(),
                description: String::new(),
            });
        }
        for (i, name) in CATEGORY_NAMES.iter().enumerate() {
            let index = Some(i as u32);
            t.category.push(Category {
                token: token(2, i),
                name: (*name).into(),
                description: String::new(),
                index,
            });
        }
        for (i, level) in VISIBILITY_LEVELS.iter().enumerate() {
            t.visibility.push(Visibility {
                token: format!("{}", i + 1),
                level: (*level).into(),
                description: String::new(),
            });
        }
        t.log.push(Log {
            token: token(3, 0),
            logfile: LOG_NAME.into(),
            vehicle: "n015".into(),
            date_captured: "2018-07-24".into(),
            location: FIXTURE_LOCATION.into(),
        });
        let map_token = token(4, 0);
        let filename = format!("maps/{map_token}.png");
        t.map.push(MapRecord {
            token: map_token,
            log_tokens: vec![token(3, 0)],
            category: "semantic_prior".into(),
            filename: filename.clone(),
        });
        let png = image::GrayImage::new(4, 4);
        png.save(create_parent(&self.root.join(&filename))?)
            .map_err(|e| Error::BadFile {
                path: self.root.join(&filename),
                reason: e.to_string(),
            })?;
        let mut channels: Vec<(&str, &str)> = vec![("LIDAR_TOP", "lidar")];
        if self.spec.image_size.is_some() {
            channels.extend(CameraId::NUSCENES.iter().map(|c| (c.channel(), "camera")));
        }
        for (i, (channel, modality)) in channels.into_iter().enumerate() {
            t.sensor.push(Sensor {
                token: token(5, i),
                channel: channel.into(),
                modality: modality.into(),
            });
            let (translation, rotation, k) = if i == 0 {
                (
                    [0.943713, 0.0, 1.84023],
                    [
                        0.7077955119163518,
                        -0.006492242056004365,
                        0.010646214713995808,
                        -0.7063073142877817,
                    ],
                    vec![],
                )
            } else {
                let [w, h] = self.spec.image_size.unwrap_or([1600, 900]);
                let f = 1266.0 * f64::from(w) / 1600.0;
                let k = vec![
                    vec![f, 0.0, f64::from(w) / 2.0],
                    vec![0.0, f, f64::from(h) / 2.0],
                    vec![0.0, 0.0, 1.0],
                ];
                let q = camera_rotation(CAMERA_YAWS_DEG[i - 1]);
                let yaw = CAMERA_YAWS_DEG[i - 1].to_radians();
                (
                    [1.0 * yaw.cos() + 0.5, 0.5 * yaw.sin(), 1.5],
                    wxyz_from_rotation(&q),
                    k,
                )
            };
            t.calibrated_sensor.push(CalibratedSensor {
                token: token(6, i),
                sensor_token: token(5, i),
                translation,
                rotation,
                camera_intrinsic: k,
            });
        }
        Ok(())
    }

    fn ego_pose(&mut self, scene: usize, t0: i64, ts: i64) -> String {
        let (translation, q) = ego_pose_at(scene, (ts - t0) as f64 * 1e-6);
        let tok = token(7, self.t.ego_pose.len());
        self.t.ego_pose.push(EgoPose {
            token: tok.clone(),
            timestamp: ts,
            rotation: wxyz_from_rotation(&q),
            translation,
        });
        tok
    }

    fn scene(&mut self, s: usize) -> Result<()> {
        let spec = self.spec;
        let t0 = 1_532_402_927_000_000 + s as i64 * 60_000_000;
        let first_sample = self.t.sample.len();
        let n = spec.samples_per_scene;
        for k in 0..n {
            let token_k = token(8, first_sample + k);
            let prev = if k > 0 {
                token(8, first_sample + k - 1)
            } else {
                String::new()
            };
            let next = if k + 1 < n {
                token(8, first_sample + k + 1)
            } else {
                String::new()
            };
            self.t.sample.push(NuSample {
                token: token_k,
                timestamp: t0 + k as i64 * KEYFRAME_US,
                prev,
                next,
                scene_token: token(9, s),
            });
        }
        self.t.scene.push(Scene {
            token: token(9, s),
            log_token: token(3, 0),
            nbr_samples: n as u32,
            first_sample_token: token(8, first_sample),
            last_sample_token: token(8, first_sample + n - 1),
            name: format!("scene-{:04}", s + 1),
            description: "calico fixture".into(),
        });
        self.lidar_chain(s, t0, first_sample)?;
        if let Some(size) = spec.image_size {
            for c in 0..6 {
                self.camera_chain(s, t0, first_sample, c, size)?;
            }
        }
        self.objects(s, first_sample);
        Ok(())
    }

    fn push_sd(&mut self, sd: SampleData) {
        if let Some(prev) = self.t.sample_data.iter_mut().rev().find(|r| r.token == sd.prev) {
            prev.next = sd.token.clone();
        }
        self.t.sample_data.push(sd);
    }

    fn lidar_chain(&mut self, s: usize, t0: i64, first_sample: usize) -> Result<()> {
        let spi = self.spec.sweeps_per_interval as i64;
        let period = KEYFRAME_US / spi;
        let last = (self.spec.samples_per_scene as i64 - 1) * spi;
        let mut prev = String::new();
        for j in -(self.spec.lead_sweeps as i64)..=last {
            let ts = t0 + j * period;
            let key = j >= 0 && j % spi == 0;
            let sample = first_sample + (j.max(0) as usize).div_ceil(spi as usize);
            let folder = if key { "samples" } else { "sweeps" };
            let filename = format!("{folder}/LIDAR_TOP/{LOG_NAME}__LIDAR_TOP__{ts}.pcd.bin");
            write_bytes(&self.root.join(&filename), &self.points())?;
            let tok = token(10, self.t.sample_data.len());
            let ego_pose_token = self.ego_pose(s, t0, ts);
            self.push_sd(SampleData {
                token: tok.clone(),
                sample_token: token(8, sample),
                ego_pose_token,
                calibrated_sensor_token: token(6, 0),
                timestamp: ts,
                fileformat: "pcd".into(),
                is_key_frame: key,
                height: 0,
                width: 0,
                filename,
                prev: prev.clone(),
                next: String::new(),
            });
            prev = tok;
        }
        Ok(())
    }

    /// Random returns of a 32-beam spinning LiDAR in its own frame, plus a few self-returns within 1 m.
    fn points(&mut self) -> Vec<u8> {
        let n = self.spec.points_per_sweep;
        let mut out = Vec::with_capacity(n * 20);
        for i in 0..n {
            let ring = (i % 32) as f64;
            let (x, y, z) = if i % 97 == 0 {
                (
                    self.rng.random_range(-0.9..0.9),
                    self.rng.random_range(-0.9..0.9),
                    self.rng.random_range(-1.0..0.0),
                )
            } else {
                let az = self.rng.random_range(-PI..PI);
                let elev = (-30.67 + ring * 1.333f64).to_radians();
                let range: f64 = if elev < -0.02 {
                    (1.84 / -elev.tan()).min(70.0)
                } else {
                    self.rng.random_range(5.0..70.0)
                };
                let range = range * self.rng.random_range(0.6..1.0);
                (
                    range * elev.cos() * az.cos(),
                    range * elev.cos() * az.sin(),
                    range * elev.sin(),
                )
            };
            let intensity = f64::from(self.rng.random_range(0u8..=255));
            for v in [x, y, z, intensity, ring] {
                out.extend_from_slice(&(v as f32).to_le_bytes());
            }
        }
        out
    }

    fn camera_chain(
        &mut self,
        s: usize,
        t0: i64,
        first_sample: usize,
        c: usize,
        size: [u32; 2],
    ) -> Result<()> {
        let channel = CameraId::NUSCENES[c].channel();
        let mut prev = String::new();
        for k in 0..self.spec.samples_per_scene {
            let ts = t0 + k as i64 * KEYFRAME_US + 8_000 * c as i64 + 1_000;
            let filename = format!("samples/{channel}/{LOG_NAME}__{channel}__{ts}.jpg");
            let jpeg = self.jpeg(size, c, k)?;
            write_bytes(&self.root.join(&filename), &jpeg)?;
            let tok = token(10, self.t.sample_data.len());
            let ego_pose_token = self.ego_pose(s, t0, ts);
            self.push_sd(SampleData {
                token: tok.clone(),
                sample_token: token(8, first_sample + k),
                ego_pose_token,
                calibrated_sensor_token: token(6, c + 1),
                timestamp: ts,
                fileformat: "jpg".into(),
                is_key_frame: true,
                height: size[1],
                width: size[0],
                filename,
                prev: prev.clone(),
                next: String::new(),
            });
            prev = tok;
        }
        Ok(())
    }

    fn jpeg(&mut self, [w, h]: [u32; 2], c: usize, k: usize) -> Result<Vec<u8>> {
        let seed = self.rng.random::<u32>();
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            let n = (x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663) ^ seed) % 32;
            let block = ((x / 40 + y / 30 + k as u32) % 5) as u8 * 30;
            image::Rgb([
                ((x * 127 / w.max(1)) as u8).saturating_add(block),
                ((y * 127 / h.max(1)) as u8).saturating_add(n as u8),
                (c as u8 * 40).saturating_add(block / 2),
            ])
        });
        let mut bytes = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
            .encode_image(&img)
            .map_err(|e| Error::InvalidArgument(format!("jpeg encoding failed: {e}")))?;
        Ok(bytes)
    }

    fn objects(&mut self, s: usize, first_sample: usize) {
        let n = self.spec.samples_per_scene;
        let t0 = self.t.sample[first_sample].timestamp;
        for o in 0..self.spec.objects_per_scene {
            let cat = (o + s * 5) % CATEGORY_NAMES.len();
            let inst = self.t.instance.len();
            let (a, b) = if o % 5 == 4 { (o % n, o % n) } else { (0, n - 1) };
            let (p0, _) = ego_pose_at(s, self.rng.random_range(0.0..(n as f64 * 0.5)));
            let start = [
                p0[0] + self.rng.random_range(-35.0..35.0),
                p0[1] + self.rng.random_range(-35.0..35.0),
            ];
            let speed = if o % 3 == 0 {
                0.0
            } else {
                self.rng.random_range(0.5..8.0)
            };
            let heading: f64 = self.rng.random_range(-PI..PI);
            let size = [
                self.rng.random_range(0.5..2.5),
                self.rng.random_range(0.5..6.0),
                self.rng.random_range(0.8..3.0),
            ];
            let first_ann = self.t.sample_annotation.len();
            for k in a..=b {
                let t = (self.t.sample[first_sample + k].timestamp - t0) as f64 * 1e-6;
                let idx = self.t.sample_annotation.len();
                let attr = DetectionClass::from_category(CATEGORY_NAMES[cat])
                    .and_then(|c| c.attributes().first())
                    .and_then(|name| ATTRIBUTE_NAMES.iter().position(|n| n == name));
                let q = UnitQuaternion::from_euler_angles(0.0, 0.02 * (o % 3) as f64, heading + 0.05 * t);
                self.t.sample_annotation.push(SampleAnnotation {
                    token: token(11, idx),
                    sample_token: token(8, first_sample + k),
                    instance_token: token(12, inst),
                    visibility_token: if o % 7 == 6 {
                        String::new()
                    } else {
                        format!("{}", 1 + o % 4)
                    },
                    attribute_tokens: attr.map(|i| vec![token(1, i)]).unwrap_or_default(),
                    translation: [
                        start[0] + speed * t * heading.cos(),
                        start[1] + speed * t * heading.sin(),
                        0.2 + size[2] / 2.0,
                    ],
                    size,
                    rotation: wxyz_from_rotation(&q),
                    prev: if k > a { token(11, idx - 1) } else { String::new() },
                    next: if k < b { token(11, idx + 1) } else { String::new() },
                    num_lidar_pts: if o % 11 == 10 {
                        0
                    } else {
                        self.rng.random_range(1..300)
                    },
                    num_radar_pts: self.rng.random_range(0..5),
                });
            }
            self.t.instance.push(Instance {
                token: token(12, inst),
                category_token: token(2, cat),
                nbr_annotations: (b - a + 1) as u32,
                first_annotation_token: token(11, first_ann),
                last_annotation_token: token(11, self.t.sample_annotation.len() - 1),
            });
        }
    }
}

/// Builds map layers along each scene's ego path.
#[derive(Default)]
struct MapBuilder {
    map: Option<MapExpansion>,
}

impl MapBuilder {
    fn map(&mut self) -> &mut MapExpansion {
        self.map.get_or_insert_with(|| MapExpansion {
            version: "1.3".into(),
            canvas_edge: [3000.0, 3000.0],
            node: vec![],
            line: vec![],
            polygon: vec![],
            drivable_area: vec![],
            ped_crossing: vec![],
            walkway: vec![],
            stop_line: vec![],
            carpark_area: vec![],
            road_divider: vec![],
            lane_divider: vec![],
            road_segment: vec![],
            road_block: vec![],
            lane: vec![],
            traffic_light: vec![],
            lane_connector: vec![],
            arcline_path_3: Default::default(),
            connectivity: Default::default(),
        })
    }

    fn nodes(&mut self, pts: &[[f64; 2]]) -> Vec<String> {
        let map = self.map();
        pts.iter()
            .map(|p| {
                let tok = token(20, map.node.len());
                map.node.push(MapNode {
                    token: tok.clone(),
                    x: p[0],
                    y: p[1],
                });
                tok
            })
            .collect()
    }

    fn polygon(&mut self, exterior: &[[f64; 2]], holes: &[Vec<[f64; 2]>]) -> String {
        let exterior_node_tokens = self.nodes(exterior);
        let holes = holes
            .iter()
            .map(|h| crate::nuscenes::map::MapHole {
                node_tokens: self.nodes(h),
            })
            .collect();
        let map = self.map();
        let tok = token(21, map.polygon.len());
        map.polygon.push(MapPolygon {
            token: tok.clone(),
            exterior_node_tokens,
            holes,
        });
        tok
    }

    fn line(&mut self, pts: &[[f64; 2]]) -> String {
        let node_tokens = self.nodes(pts);
        let map = self.map();
        let tok = token(22, map.line.len());
        map.line.push(MapLine {
            token: tok.clone(),
            node_tokens,
        });
        tok
    }
}

/// A point `along` metres ahead of and `lateral` metres left of the ego position of scene `s` at time `t`.
fn path_point(s: usize, t: f64, along: f64, lateral: f64) -> [f64; 2] {
    let (p, q) = ego_pose_at(s, t);
    let yaw = calico_geometry::frames::yaw_from_rotation(&q);
    [
        p[0] + along * yaw.cos() - lateral * yaw.sin(),
        p[1] + along * yaw.sin() + lateral * yaw.cos(),
    ]
}

fn strip(s: usize, t_range: [f64; 2], lateral: [f64; 2]) -> Vec<[f64; 2]> {
    let steps = ((t_range[1] - t_range[0]) / 0.7).ceil().max(1.0) as usize;
    let ts: Vec<f64> = (0..=steps)
        .map(|i| t_range[0] + (t_range[1] - t_range[0]) * i as f64 / steps as f64)
        .collect();
    let mut ring: Vec<[f64; 2]> = ts.iter().map(|&t| path_point(s, t, 0.0, lateral[1])).collect();
    ring.extend(ts.iter().rev().map(|&t| path_point(s, t, 0.0, lateral[0])));
    ring
}

fn rect(s: usize, t: f64, along: [f64; 2], lateral: [f64; 2]) -> Vec<[f64; 2]> {
    vec![
        path_point(s, t, along[0], lateral[0]),
        path_point(s, t, along[1], lateral[0]),
        path_point(s, t, along[1], lateral[1]),
        path_point(s, t, along[0], lateral[1]),
    ]
}

fn polyline(s: usize, t_range: [f64; 2], lateral: f64) -> Vec<[f64; 2]> {
    let steps = ((t_range[1] - t_range[0]) / 0.9).ceil().max(1.0) as usize;
    (0..=steps)
        .map(|i| {
            path_point(
                s,
                t_range[0] + (t_range[1] - t_range[0]) * i as f64 / steps as f64,
                0.0,
                lateral,
            )
        })
        .collect()
}

impl Writer<'_> {
    fn map_expansion(&mut self) -> MapExpansion {
        let mut b = MapBuilder::default();
        b.map();
        for s in 0..self.spec.scenes {
            let dur = self.spec.samples_per_scene as f64 * 0.5;
            let tr = [-9.0, dur + 9.0];
            let tm = dur / 2.0;
            let hole = rect(s, tm, [-5.0, 5.0], [-1.0, 1.0]);
            let road = b.polygon(&strip(s, tr, [-7.0, 7.0]), &[hole]);
            let junction = b.polygon(&rect(s, tm + 2.0, [-8.0, 8.0], [-20.0, 20.0]), &[]);
            b.map().drivable_area.push(DrivableArea {
                token: token(23, s),
                polygon_tokens: vec![road, junction],
            });
            let extra = serde_json::Map::new;
            for (k, lat) in [[7.0, 10.0], [-10.0, -7.0]].into_iter().enumerate() {
                let p = b.polygon(&strip(s, tr, lat), &[]);
                b.map().walkway.push(PolygonRecord {
                    token: token(24, 2 * s + k),
                    polygon_token: p,
                    extra: extra(),
                });
            }
            let p = b.polygon(&rect(s, 1.0, [-2.0, 2.0], [-7.0, 7.0]), &[]);
            b.map().ped_crossing.push(PedCrossing {
                token: token(25, s),
                polygon_token: p,
                road_segment_token: None,
                extra: extra(),
            });
            let p = b.polygon(&rect(s, 1.0, [-3.6, -2.4], [-7.0, 0.0]), &[]);
            b.map().stop_line.push(StopLine {
                token: token(26, s),
                polygon_token: p,
                stop_line_type: Some("STOP_SIGN".into()),
                ped_crossing_tokens: Vec::new(),
                traffic_light_tokens: Vec::new(),
                road_block_token: None,
                extra: extra(),
            });
            let p = b.polygon(&rect(s, tm, [-10.0, 10.0], [12.0, 25.0]), &[]);
            b.map().carpark_area.push(CarparkArea {
                token: token(27, s),
                polygon_token: p,
                orientation: None,
                road_block_token: None,
                extra: extra(),
            });
            let l = b.line(&polyline(s, tr, 0.0));
            b.map().road_divider.push(RoadDivider {
                token: token(28, s),
                line_token: l,
                road_segment_token: None,
                extra: extra(),
            });
            for (k, lat) in [3.5, -3.5].into_iter().enumerate() {
                let l = b.line(&polyline(s, tr, lat));
                b.map().lane_divider.push(LaneDivider {
                    token: token(29, 2 * s + k),
                    line_token: l,
                    lane_divider_segments: Vec::new(),
                    extra: extra(),
                });
            }
        }
        b.map().clone()
    }
}
