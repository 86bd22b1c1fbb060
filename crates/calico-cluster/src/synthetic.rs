//! Seeded synthetic driving scenes for tests and benchmarks: a flat ground, cars, pedestrians and trucks,
//! poles and roadside walls, seen by a 32-beam spinning LiDAR (one sweep, or several with the ego moving).
//!
//! The defaults reproduce the clouds of the project's DBSCAN measurements (`docs/candle-notes.md` §5.2):
//! beams from −30.67° to +10.67°, 1491 azimuth steps, sensor 1.8 m above the ground, 70 m range, 2 cm range
//! noise, 20 cars, 6 pedestrians and 4 trucks 4–50 m away (about 34k returns a sweep), plus clutter. Points
//! are in the sensor frame of the first sweep (x, y horizontal, z up); later sweeps move the sensor along +x.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// What an [`Object`] is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectKind {
    /// A passenger car.
    Car,
    /// A pedestrian.
    Pedestrian,
    /// A truck.
    Truck,
    /// A thin vertical pole (clutter).
    Pole,
    /// A long roadside wall (clutter, too large for a region).
    Wall,
}

impl ObjectKind {
    /// Whether the object is a thing a region should capture (car, pedestrian, truck).
    pub fn is_thing(self) -> bool {
        matches!(self, ObjectKind::Car | ObjectKind::Pedestrian | ObjectKind::Truck)
    }
}

/// An oriented box standing on the ground, in the sensor frame.
#[derive(Clone, Copy, Debug)]
pub struct Object {
    /// Kind of object.
    pub kind: ObjectKind,
    /// Box centre (m).
    pub center_m: [f32; 3],
    /// Length (along the box x axis), width, height (m).
    pub size_lwh_m: [f32; 3],
    /// Heading about +z (rad).
    pub yaw_rad: f32,
}

/// Parameters of a synthetic scene.
#[derive(Clone, Debug)]
pub struct SceneConfig {
    /// Seed of every random choice.
    pub seed: u64,
    /// Number of sweeps aggregated into the cloud.
    pub sweeps: usize,
    /// Ego displacement along +x between sweeps (m).
    pub ego_step_m: f32,
    /// Number of beams.
    pub beams: usize,
    /// Lowest and highest beam elevation (degrees).
    pub elevation_deg: [f32; 2],
    /// Azimuth steps per revolution.
    pub azimuth_steps: usize,
    /// Sensor height above the ground (m).
    pub sensor_height_m: f32,
    /// Maximum range (m).
    pub max_range_m: f32,
    /// Standard deviation of the range noise (m).
    pub range_noise_m: f32,
    /// Numbers of cars, pedestrians, trucks, poles and walls.
    pub counts: [usize; 5],
}

impl SceneConfig {
    /// One sweep (about 34k points).
    pub fn sweep(seed: u64) -> Self {
        Self {
            seed,
            sweeps: 1,
            ego_step_m: 0.5,
            beams: 32,
            elevation_deg: [-30.67, 10.67],
            azimuth_steps: 1491,
            sensor_height_m: 1.8,
            max_range_m: 70.0,
            range_noise_m: 0.02,
            counts: [20, 6, 4, 12, 2],
        }
    }

    /// Ten sweeps with the ego 0.5 m further along x each time (about 340k points).
    pub fn ten_sweeps(seed: u64) -> Self {
        Self {
            sweeps: 10,
            ..Self::sweep(seed)
        }
    }
}

/// A synthetic cloud with its ground truth.
#[derive(Clone, Debug)]
pub struct SyntheticCloud {
    /// Points (x, y, z) in metres.
    pub points: Vec<[f32; 3]>,
    /// Intensity per point (0–255).
    pub intensity: Vec<f32>,
    /// Beam index per point.
    pub ring: Vec<u8>,
    /// Index into `objects` of the surface hit, or −1 for the ground.
    pub object: Vec<i32>,
    /// The objects of the scene.
    pub objects: Vec<Object>,
}

impl SyntheticCloud {
    /// The cloud in the nuScenes `.pcd.bin` layout: x, y, z, intensity, ring per point.
    pub fn to_pcd_bin(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.points.len() * 5);
        for (i, p) in self.points.iter().enumerate() {
            out.extend_from_slice(&[p[0], p[1], p[2], self.intensity[i], self.ring[i] as f32]);
        }
        out
    }
}

/// Generates the scene of `cfg`; the same config always gives the same cloud.
pub fn driving_scene(cfg: &SceneConfig) -> SyntheticCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let objects = place_objects(cfg, &mut rng);
    let mut cloud = SyntheticCloud {
        points: Vec::new(),
        intensity: Vec::new(),
        ring: Vec::new(),
        object: Vec::new(),
        objects: objects.clone(),
    };
    for s in 0..cfg.sweeps {
        let origin = [s as f32 * cfg.ego_step_m, 0.0, 0.0];
        let phase: f32 = rng.random::<f32>() * std::f32::consts::TAU / cfg.azimuth_steps as f32;
        for b in 0..cfg.beams {
            let t = if cfg.beams > 1 {
                b as f32 / (cfg.beams - 1) as f32
            } else {
                0.0
            };
            let elev =
                (cfg.elevation_deg[0] + t * (cfg.elevation_deg[1] - cfg.elevation_deg[0])).to_radians();
            for a in 0..cfg.azimuth_steps {
                let az = phase + a as f32 * std::f32::consts::TAU / cfg.azimuth_steps as f32;
                let dir = [elev.cos() * az.cos(), elev.cos() * az.sin(), elev.sin()];
                let Some((range, hit)) = cast(origin, dir, cfg, &objects) else {
                    continue;
                };
                let z: f32 = rng.sample(StandardNormal);
                let r = range + cfg.range_noise_m * z;
                cloud.points.push([
                    origin[0] + r * dir[0],
                    origin[1] + r * dir[1],
                    origin[2] + r * dir[2],
                ]);
                cloud.intensity.push(rng.random_range(0.0..255.0f32).floor());
                cloud.ring.push(b as u8);
                cloud.object.push(hit);
            }
        }
    }
    cloud
}

/// The nearest hit of a ray within range: (range, object index or −1 for the ground).
fn cast(origin: [f32; 3], dir: [f32; 3], cfg: &SceneConfig, objects: &[Object]) -> Option<(f32, i32)> {
    let mut best = (cfg.max_range_m, i32::MIN);
    if dir[2] < 0.0 {
        let t = cfg.sensor_height_m / -dir[2];
        if t < best.0 {
            best = (t, -1);
        }
    }
    for (i, o) in objects.iter().enumerate() {
        if let Some(t) = ray_box(origin, dir, o)
            && t < best.0
        {
            best = (t, i as i32);
        }
    }
    (best.1 != i32::MIN).then_some(best)
}

/// Entry distance of a ray into an oriented box (None when it misses or starts inside).
fn ray_box(origin: [f32; 3], dir: [f32; 3], o: &Object) -> Option<f32> {
    let (s, c) = o.yaw_rad.sin_cos();
    let (dx, dy) = (origin[0] - o.center_m[0], origin[1] - o.center_m[1]);
    let local_o = [c * dx + s * dy, -s * dx + c * dy, origin[2] - o.center_m[2]];
    let local_d = [c * dir[0] + s * dir[1], -s * dir[0] + c * dir[1], dir[2]];
    let half = [
        o.size_lwh_m[0] / 2.0,
        o.size_lwh_m[1] / 2.0,
        o.size_lwh_m[2] / 2.0,
    ];
    let (mut t0, mut t1) = (0.0f32, f32::INFINITY);
    for k in 0..3 {
        if local_d[k].abs() < 1e-12 {
            if local_o[k].abs() > half[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / local_d[k];
        let (mut a, mut b) = ((-half[k] - local_o[k]) * inv, (half[k] - local_o[k]) * inv);
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        t0 = t0.max(a);
        t1 = t1.min(b);
        if t0 > t1 {
            return None;
        }
    }
    (t0 > 0.0).then_some(t0)
}

fn place_objects(cfg: &SceneConfig, rng: &mut ChaCha8Rng) -> Vec<Object> {
    let kinds = [
        ObjectKind::Car,
        ObjectKind::Pedestrian,
        ObjectKind::Truck,
        ObjectKind::Pole,
        ObjectKind::Wall,
    ];
    let mut out: Vec<Object> = Vec::new();
    let ground = -cfg.sensor_height_m;
    for (kind, &count) in kinds.iter().zip(&cfg.counts) {
        let mut placed = 0;
        let mut tries = 0;
        while placed < count && tries < 10_000 {
            tries += 1;
            let size = match kind {
                ObjectKind::Car => [
                    rng.random_range(3.9..4.9),
                    rng.random_range(1.7..2.0),
                    rng.random_range(1.4..1.8),
                ],
                ObjectKind::Pedestrian => [rng.random_range(0.5..0.8), rng.random_range(0.5..0.8), 1.75],
                ObjectKind::Truck => [
                    rng.random_range(6.5..10.0),
                    rng.random_range(2.4..2.8),
                    rng.random_range(2.8..3.6),
                ],
                ObjectKind::Pole => [0.25, 0.25, rng.random_range(3.0..6.0)],
                ObjectKind::Wall => [rng.random_range(25.0..45.0), 0.4, rng.random_range(3.5..6.0)],
            };
            let (dist, ang) = match kind {
                ObjectKind::Wall => (
                    rng.random_range(14.0..22.0f32),
                    if placed % 2 == 0 {
                        std::f32::consts::FRAC_PI_2
                    } else {
                        -std::f32::consts::FRAC_PI_2
                    },
                ),
                _ => (
                    rng.random_range(4.0..50.0f32),
                    rng.random_range(-std::f32::consts::PI..std::f32::consts::PI),
                ),
            };
            let yaw = match kind {
                ObjectKind::Wall => 0.0,
                _ => rng.random_range(-std::f32::consts::PI..std::f32::consts::PI),
            };
            let center = [dist * ang.cos(), dist * ang.sin(), ground + size[2] / 2.0];
            let radius = 0.5 * (size[0] * size[0] + size[1] * size[1]).sqrt();
            let clear = out.iter().all(|o| {
                let r = 0.5 * (o.size_lwh_m[0].powi(2) + o.size_lwh_m[1].powi(2)).sqrt();
                let (dx, dy) = (o.center_m[0] - center[0], o.center_m[1] - center[1]);
                (dx * dx + dy * dy).sqrt() > r + radius + 0.5
            });
            let ego_clear = center[0].abs() > radius + 3.0 || center[1].abs() > radius + 2.0;
            if clear && ego_clear {
                out.push(Object {
                    kind: *kind,
                    center_m: center,
                    size_lwh_m: size,
                    yaw_rad: yaw,
                });
                placed += 1;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_sweep_has_realistic_size_and_is_seeded() {
        let a = driving_scene(&SceneConfig::sweep(0));
        let b = driving_scene(&SceneConfig::sweep(0));
        assert_eq!(a.points, b.points);
        assert!(
            (25_000..45_000).contains(&a.points.len()),
            "{} points",
            a.points.len()
        );
        let on_objects = a.object.iter().filter(|&&o| o >= 0).count();
        assert!(on_objects > 2_000, "{on_objects} object points");
        let c = driving_scene(&SceneConfig::sweep(1));
        assert_ne!(a.points.len(), c.points.len());
    }

    #[test]
    fn ray_hits_a_box_in_front() {
        let o = Object {
            kind: ObjectKind::Car,
            center_m: [10.0, 0.0, 0.0],
            size_lwh_m: [4.0, 2.0, 2.0],
            yaw_rad: 0.0,
        };
        let t = ray_box([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], &o).unwrap();
        assert!((t - 8.0).abs() < 1e-5);
        assert!(ray_box([0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], &o).is_none());
    }
}
