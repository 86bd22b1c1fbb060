//! A seeded nuScenes-format world for the evaluation tests: scenes of keyframes with tracked objects, written
//! with calico-data's `Tables::write_dir`, and a perturbed submission exercising the benchmark's edge cases.
#![allow(dead_code)]

use std::f64::consts::PI;
use std::path::Path;

use calico_data::DetectionClass;
use calico_data::nuscenes::CustomSplits;
use calico_data::nuscenes::splits::custom_splits_path;
use calico_data::nuscenes::tables::*;
use calico_eval::{Meta, PredictedBox, Results, Submission};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Version folder and split of the custom-split world (`splits.json`).
pub const VERSION: &str = "v1.0-evaltest";
pub const SPLIT: &str = "eval";
/// Version folder and split of the official-split world (2 scenes named as the devkit's `mini_val`).
pub const MINI_VERSION: &str = "v1.0-mini";
pub const MINI_SPLIT: &str = "mini_val";

/// Size of the generated world.
#[derive(Debug, Clone, Copy)]
pub struct WorldSpec {
    pub scenes: usize,
    pub samples_per_scene: usize,
    /// Random tracked objects per scene.
    pub objects_per_scene: usize,
    /// False positives per sample.
    pub false_positives: usize,
    pub seed: u64,
    /// Write `v1.0-mini` with scenes `scene-0103`, `scene-0916` (split `mini_val`, results-file order) instead
    /// of a `splits.json` split (sample-table order). Needs `scenes == 2`.
    pub mini: bool,
}

impl WorldSpec {
    pub fn small() -> WorldSpec {
        WorldSpec {
            scenes: 3,
            samples_per_scene: 6,
            objects_per_scene: 40,
            false_positives: 4,
            seed: 7,
            mini: false,
        }
    }

    pub fn version(&self) -> &'static str {
        if self.mini { MINI_VERSION } else { VERSION }
    }

    pub fn split(&self) -> &'static str {
        if self.mini { MINI_SPLIT } else { SPLIT }
    }
}

fn quat_yaw(yaw: f64) -> [f64; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

struct Obj {
    category: &'static str,
    size: [f64; 3],
    /// Position relative to the scene's first ego pose, velocity (m/s), yaw.
    pos: [f64; 2],
    vel: [f64; 2],
    yaw: f64,
    first: usize,
    len: usize,
    /// Fixed edge-case attributes: (num_lidar_pts, attribute override).
    pts: Option<u32>,
    attribute: Option<Option<&'static str>>,
}

const CATEGORIES: [(&str, [f64; 3]); 9] = [
    ("vehicle.car", [1.9, 4.6, 1.7]),
    ("vehicle.truck", [2.5, 7.0, 3.0]),
    ("vehicle.bus.bendy", [2.9, 12.0, 3.4]),
    ("human.pedestrian.adult", [0.7, 0.7, 1.8]),
    ("vehicle.motorcycle", [0.8, 2.1, 1.5]),
    ("vehicle.bicycle", [0.6, 1.8, 1.3]),
    ("movable_object.trafficcone", [0.4, 0.4, 1.0]),
    ("movable_object.barrier", [2.5, 0.5, 1.0]),
    ("animal", [0.5, 1.0, 0.6]),
];

fn attribute_for(class: Option<DetectionClass>, rng: &mut ChaCha8Rng) -> Option<&'static str> {
    let names = class.map(|c| c.attributes()).unwrap_or(&[]);
    if names.is_empty() || rng.random_bool(0.15) {
        None
    } else {
        Some(names[rng.random_range(0..names.len())])
    }
}

fn ego_xy(scene: usize, k: usize) -> [f64; 2] {
    // Exactly representable so that boxes placed at the class range are exactly at it.
    [100.0 + 1000.0 * scene as f64 + 4.0 * k as f64, 200.0]
}

fn edge_objects() -> Vec<Obj> {
    let o = |category, size, pos: [f64; 2], pts: Option<u32>| Obj {
        category,
        size,
        pos,
        vel: [0.0, 0.0],
        yaw: 0.0,
        first: 0,
        len: 1,
        pts,
        attribute: None,
    };
    vec![
        o("vehicle.car", [1.9, 4.6, 1.7], [50.0, 0.0], Some(5)), // exactly at the range: dropped
        o("vehicle.car", [1.9, 4.6, 1.7], [0.0, -49.75], Some(5)), // just inside
        o("human.pedestrian.adult", [0.7, 0.7, 1.8], [0.0, 40.0], Some(5)), // exactly at 40 m
        o(
            "movable_object.trafficcone",
            [0.4, 0.4, 1.0],
            [-30.0, 0.0],
            Some(5),
        ), // exactly at 30 m
        o("vehicle.car", [1.9, 4.6, 1.7], [8.0, 3.0], Some(0)),  // zero points
        o(
            "static_object.bicycle_rack",
            [3.0, 6.0, 2.0],
            [12.0, 12.0],
            Some(0),
        ),
        o("vehicle.bicycle", [0.6, 1.8, 1.3], [12.5, 12.0], Some(4)), // in the rack
        o("vehicle.motorcycle", [0.8, 2.1, 1.5], [11.0, 13.0], Some(4)), // in the rack
        o("vehicle.bicycle", [0.6, 1.8, 1.3], [12.0, 16.0], Some(4)), // next to it
    ]
}

/// Writes the world under `root` and returns the ground-truth tables and a submission for split [`SPLIT`].
pub fn write_world(root: &Path, spec: &WorldSpec) -> (Tables, Submission) {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let mut t = Tables::default();
    let tok = |kind: &str, i: usize| format!("{kind}{i:08}");
    for (i, name) in ATTRIBUTE_NAMES.iter().enumerate() {
        t.attribute.push(Attribute {
            token: tok("attr", i),
            name: (*name).into(),
            description: String::new(),
        });
    }
    for (i, name) in CATEGORY_NAMES.iter().enumerate() {
        t.category.push(Category {
            token: tok("cat", i),
            name: (*name).into(),
            description: String::new(),
            index: None,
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
        token: tok("log", 0),
        logfile: "n015-2018-07-24-11-22-45+0800".into(),
        vehicle: "n015".into(),
        date_captured: "2018-07-24".into(),
        location: "singapore-onenorth".into(),
    });
    let map_file = "maps/evaltest.png".to_string();
    std::fs::create_dir_all(root.join("maps")).unwrap();
    std::fs::write(root.join(&map_file), b"").unwrap();
    t.map.push(MapRecord {
        token: tok("map", 0),
        log_tokens: vec![tok("log", 0)],
        category: "semantic_prior".into(),
        filename: map_file,
    });
    t.sensor.push(Sensor {
        token: tok("sensor", 0),
        channel: "LIDAR_TOP".into(),
        modality: "lidar".into(),
    });
    let h = std::f64::consts::FRAC_1_SQRT_2;
    t.calibrated_sensor.push(CalibratedSensor {
        token: tok("calib", 0),
        sensor_token: tok("sensor", 0),
        translation: [0.94, 0.0, 1.84],
        rotation: [h, 0.0, 0.0, -h],
        camera_intrinsic: vec![],
    });
    let mut results = Vec::new();
    let mut n_sample = 0;
    let mut n_ann = 0;
    let mut n_inst = 0;
    for s in 0..spec.scenes {
        let scene_samples: Vec<String> = (0..spec.samples_per_scene)
            .map(|k| tok("sample", n_sample + k))
            .collect();
        for (k, st) in scene_samples.iter().enumerate() {
            let ts = 1_532_402_927_000_000 + (s as i64) * 100_000_000 + (k as i64) * 500_000;
            let [ex, ey] = ego_xy(s, k);
            let sd = tok("sd", n_sample + k);
            t.ego_pose.push(EgoPose {
                token: sd.clone(),
                timestamp: ts,
                rotation: quat_yaw(0.05),
                translation: [ex, ey, 0.0],
            });
            t.sample_data.push(SampleData {
                token: sd.clone(),
                sample_token: st.clone(),
                ego_pose_token: sd.clone(),
                calibrated_sensor_token: tok("calib", 0),
                timestamp: ts,
                fileformat: "pcd".into(),
                is_key_frame: true,
                height: 0,
                width: 0,
                filename: format!("samples/LIDAR_TOP/n015__LIDAR_TOP__{ts}.pcd.bin"),
                prev: String::new(),
                next: String::new(),
            });
            t.sample.push(NuSample {
                token: st.clone(),
                timestamp: ts,
                prev: if k > 0 {
                    scene_samples[k - 1].clone()
                } else {
                    String::new()
                },
                next: scene_samples.get(k + 1).cloned().unwrap_or_default(),
                scene_token: tok("scene", s),
            });
        }
        t.scene.push(Scene {
            token: tok("scene", s),
            log_token: tok("log", 0),
            nbr_samples: spec.samples_per_scene as u32,
            first_sample_token: scene_samples[0].clone(),
            last_sample_token: scene_samples[spec.samples_per_scene - 1].clone(),
            name: if spec.mini {
                ["scene-0103", "scene-0916"][s].to_string()
            } else {
                format!("scene-{:04}", 900 + s)
            },
            description: String::new(),
        });
        let mut objs = if s == 0 { edge_objects() } else { Vec::new() };
        for _ in 0..spec.objects_per_scene {
            let (category, size) = CATEGORIES[rng.random_range(0..CATEGORIES.len())];
            let first = rng.random_range(0..spec.samples_per_scene);
            let len = if rng.random_bool(0.2) {
                1
            } else {
                rng.random_range(1..=spec.samples_per_scene - first)
            };
            let r = rng.random_range(2.0..60.0);
            let a = rng.random_range(-PI..PI);
            let speed = if rng.random_bool(0.5) {
                0.0
            } else {
                rng.random_range(0.0..8.0)
            };
            let yaw = rng.random_range(-PI..PI);
            objs.push(Obj {
                category,
                size,
                pos: [r * a.cos(), r * a.sin()],
                vel: [speed * yaw.cos(), speed * yaw.sin()],
                yaw,
                first,
                len,
                pts: None,
                attribute: None,
            });
        }
        let mut per_sample: Vec<Vec<PredictedBox>> = vec![Vec::new(); spec.samples_per_scene];
        for o in &objs {
            let class = DetectionClass::from_category(o.category);
            let cat = CATEGORY_NAMES.iter().position(|c| *c == o.category).unwrap();
            let inst = tok("inst", n_inst);
            n_inst += 1;
            let anns: Vec<String> = (0..o.len).map(|i| tok("ann", n_ann + i)).collect();
            n_ann += o.len;
            let attr = o.attribute.unwrap_or_else(|| attribute_for(class, &mut rng));
            for (i, at) in anns.iter().enumerate() {
                let k = o.first + i;
                let tsec = 0.5 * k as f64;
                let base = ego_xy(s, 0);
                let xy = [
                    base[0] + o.pos[0] + o.vel[0] * tsec,
                    base[1] + o.pos[1] + o.vel[1] * tsec,
                ];
                let xy = if o.pts.is_some() {
                    [ego_xy(s, k)[0] + o.pos[0], ego_xy(s, k)[1] + o.pos[1]]
                } else {
                    xy
                };
                let pts = o.pts.unwrap_or_else(|| {
                    if rng.random_bool(0.05) {
                        0
                    } else {
                        rng.random_range(1..60)
                    }
                });
                t.sample_annotation.push(SampleAnnotation {
                    token: at.clone(),
                    sample_token: tok("sample", n_sample + k),
                    instance_token: inst.clone(),
                    visibility_token: format!("{}", rng.random_range(1..=4)),
                    attribute_tokens: attr
                        .map(|a| vec![tok("attr", ATTRIBUTE_NAMES.iter().position(|n| *n == a).unwrap())])
                        .unwrap_or_default(),
                    translation: [xy[0], xy[1], 1.0],
                    size: o.size,
                    rotation: quat_yaw(o.yaw),
                    prev: if i > 0 { anns[i - 1].clone() } else { String::new() },
                    next: anns.get(i + 1).cloned().unwrap_or_default(),
                    num_lidar_pts: pts,
                    num_radar_pts: if pts > 0 && rng.random_bool(0.3) { 1 } else { 0 },
                });
                if let Some(class) = class
                    && (o.pts.is_some() || rng.random_bool(0.8))
                {
                    let b = perturbed(
                        &mut rng,
                        class,
                        tok("sample", n_sample + k),
                        [xy[0], xy[1]],
                        o,
                        attr,
                    );
                    per_sample[k].push(b);
                }
            }
            t.instance.push(Instance {
                token: inst,
                category_token: tok("cat", cat),
                nbr_annotations: o.len as u32,
                first_annotation_token: anns[0].clone(),
                last_annotation_token: anns[o.len - 1].clone(),
            });
        }
        for (k, boxes) in per_sample.iter_mut().enumerate() {
            let st = tok("sample", n_sample + k);
            for _ in 0..spec.false_positives {
                let class = DetectionClass::ALL[rng.random_range(0..10)];
                let [ex, ey] = ego_xy(s, k);
                let xy = [
                    ex + rng.random_range(-45.0..45.0),
                    ey + rng.random_range(-45.0..45.0),
                ];
                let score = (rng.random_range(0.0..1.0f64) * 10.0).round() / 10.0;
                boxes.push(PredictedBox {
                    sample_token: st.clone(),
                    translation: [xy[0], xy[1], 1.0],
                    size: [1.0, 2.0, 1.5],
                    rotation: quat_yaw(rng.random_range(-PI..PI)),
                    velocity: [0.0, 0.0],
                    detection_name: class,
                    detection_score: score,
                    attribute_name: class
                        .attributes()
                        .first()
                        .map(|a| a.to_string())
                        .unwrap_or_default(),
                    num_pts: None,
                    ego_translation: None,
                });
            }
            // One sample without predictions at all.
            if s == 1 && k == 2 {
                boxes.clear();
            }
            boxes.truncate(500);
            results.push((st, std::mem::take(boxes)));
        }
        n_sample += spec.samples_per_scene;
    }
    t.write_dir(&root.join(spec.version())).unwrap();
    if !spec.mini {
        let mut splits = CustomSplits::default();
        splits
            .0
            .insert(SPLIT.into(), t.scene.iter().map(|s| s.name.clone()).collect());
        splits.write(&custom_splits_path(root, VERSION)).unwrap();
    }
    // Results keys in a different order from the sample table (reversed), to exercise the order rules.
    results.reverse();
    (
        t,
        Submission {
            meta: Meta::lidar(),
            results: Results(results),
        },
    )
}

fn perturbed(
    rng: &mut ChaCha8Rng,
    class: DetectionClass,
    sample_token: String,
    xy: [f64; 2],
    o: &Obj,
    attr: Option<&'static str>,
) -> PredictedBox {
    // Edge-case boxes are predicted exactly where they are (a prediction exactly at the range is dropped too).
    let jitter = |rng: &mut ChaCha8Rng| {
        if o.pts.is_some() {
            0.0
        } else {
            rng.random_range(-0.8..0.8)
        }
    };
    let flip = if rng.random_bool(0.1) { PI } else { 0.0 };
    let names = class.attributes();
    let attribute_name = match attr {
        Some(a) if rng.random_bool(0.7) => a.to_string(),
        _ if !names.is_empty() => names[rng.random_range(0..names.len())].to_string(),
        _ => String::new(),
    };
    PredictedBox {
        sample_token,
        translation: [xy[0] + jitter(rng), xy[1] + jitter(rng), 1.2],
        size: o.size.map(|v| v * rng.random_range(0.8..1.2)),
        rotation: quat_yaw(o.yaw + flip + rng.random_range(-0.3..0.3)),
        velocity: [
            o.vel[0] + rng.random_range(-1.0..1.0),
            o.vel[1] + rng.random_range(-1.0..1.0),
        ],
        detection_name: class,
        // Scores on a 0.05 grid: many exact ties.
        detection_score: (rng.random_range(0.0..1.0f64) * 20.0).round() / 20.0,
        attribute_name,
        num_pts: None,
        ego_translation: None,
    }
}
