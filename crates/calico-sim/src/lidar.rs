//! The spinning LiDAR: HDL-32E beam geometry, ray casting of one sweep, and the `.pcd.bin` encoding.
//!
//! Points are in the LIDAR_TOP sensor frame (x right, y forward, z up for the nuScenes mounting): the ray of
//! ring `r` at firing `k` has elevation `e_r` (ring 0 is the lowest beam) and azimuth `2 pi k / N` measured
//! from the sensor's +x axis towards +y. A sweep is cast from the sensor pose at the sweep timestamp (no
//! motion within a sweep). Intensity is `255 * reflectivity * (0.3 + 0.7 |cos incidence|)`, rounded; rays
//! that hit nothing within the range give no point, and with a detection limit
//! ([`LidarConfig::detection_range_10pct_m`]) neither do hits too dark for their range. Column 5 is the ring
//! index.

use parry3d::math::Vec3;
use rayon::prelude::*;

use crate::config::LidarConfig;
use crate::raycast::Scene;
use crate::rng::{mix64, unit_from_hash};

/// One LiDAR return: x, y, z (sensor frame, m), intensity (0..255), ring index.
pub type LidarPoint = [f32; 5];

/// Precomputed unit ray directions of one revolution.
#[derive(Debug, Clone)]
pub struct LidarModel {
    /// `azimuth_steps * beams` unit directions in the sensor frame, firing-major (all rings of firing 0,
    /// then firing 1, ...).
    dirs: Vec<Vec3>,
    beams: usize,
    max_range_m: f32,
    noise_m: f32,
    /// [`LidarConfig::detection_range_10pct_m`].
    range_10pct_m: Option<f32>,
}

/// Returns of one sweep with the owner of each point (`None` for ground and scenery).
#[derive(Debug, Clone, Default)]
pub struct Sweep {
    /// Points in the sensor frame.
    pub points: Vec<LidarPoint>,
    /// Index of the scene actor each point hit.
    pub owners: Vec<Option<u32>>,
}

impl LidarModel {
    /// Beam directions of `cfg`.
    pub fn new(cfg: &LidarConfig) -> Self {
        let [lo, hi] = cfg.elevation_deg;
        let beams = cfg.beams;
        let elev: Vec<f32> = (0..beams)
            .map(|r| (lo + (hi - lo) * r as f32 / (beams - 1).max(1) as f32).to_radians())
            .collect();
        let mut dirs = Vec::with_capacity(beams * cfg.azimuth_steps);
        for k in 0..cfg.azimuth_steps {
            let az = std::f32::consts::TAU * k as f32 / cfg.azimuth_steps as f32;
            for &e in &elev {
                dirs.push(Vec3::new(e.cos() * az.cos(), e.cos() * az.sin(), e.sin()));
            }
        }
        LidarModel {
            dirs,
            beams,
            max_range_m: cfg.max_range_m,
            noise_m: cfg.range_noise_m,
            range_10pct_m: cfg.detection_range_10pct_m,
        }
    }

    /// A model with explicit unit ray directions in the sensor frame, `beams_per_firing` consecutive rays per
    /// firing (a point's ring index is its ray's position within the firing); range and noise as `cfg`.
    /// Used by the Waymo writer, whose rays go through the range-image pixel centres.
    pub fn from_directions(
        dirs: Vec<Vec3>,
        beams_per_firing: usize,
        max_range_m: f32,
        range_noise_m: f32,
    ) -> Self {
        LidarModel {
            dirs,
            beams: beams_per_firing.max(1),
            max_range_m,
            noise_m: range_noise_m,
            range_10pct_m: None,
        }
    }

    /// Rays per sweep.
    pub fn rays(&self) -> usize {
        self.dirs.len()
    }

    /// Elevation of ring `r` in degrees.
    pub fn elevation_deg(&self, ring: usize) -> f32 {
        self.dirs.get(ring).map_or(0.0, |d| d.z.asin().to_degrees())
    }

    /// Casts one sweep. `rotation` and `origin` place the sensor in the global frame (`p_global =
    /// rotation * p_sensor + origin`); `noise_key` seeds the per-ray range noise.
    pub fn scan(&self, scene: &Scene<'_>, rotation: glamx::Rot3, origin: Vec3, noise_key: u64) -> Sweep {
        let per_firing: Vec<Vec<(LidarPoint, Option<u32>)>> = self
            .dirs
            .par_chunks(self.beams)
            .enumerate()
            .map(|(k, rings)| {
                let mut out = Vec::with_capacity(self.beams);
                for (ring, &d) in rings.iter().enumerate() {
                    let dg = rotation * d;
                    let Some(hit) = scene.cast(origin, dg, self.max_range_m) else {
                        continue;
                    };
                    let (material, _) = scene.shade_info(&hit, origin + dg * hit.t);
                    let cos = hit.normal.dot(dg).abs();
                    let echo = material.reflectivity * (0.3 + 0.7 * cos);
                    let h = noise_key ^ mix64((k * self.beams + ring) as u64);
                    if !self.detects(hit.t, echo, h) {
                        continue;
                    }
                    out.push((self.point(hit.t, echo, d, ring, h), scene.owner(&hit)));
                }
                out
            })
            .collect();
        let n: usize = per_firing.iter().map(Vec::len).sum();
        let mut sweep = Sweep {
            points: Vec::with_capacity(n),
            owners: Vec::with_capacity(n),
        };
        for (p, o) in per_firing.into_iter().flatten() {
            sweep.points.push(p);
            sweep.owners.push(o);
        }
        sweep
    }

    /// Whether a hit at range `t_m` with echo strength `echo` (reflectivity times the angular law) returns: with
    /// probability `min(1, snr)`, `snr = R10² · echo / (0.1 · t²)` the received power over the power of a 10 %
    /// target at `R10` (drawn from the ray's hash `h`, so sweeps stay deterministic).
    fn detects(&self, t_m: f32, echo: f32, h: u64) -> bool {
        self.range_10pct_m.is_none_or(|r10| {
            let snr = r10 * r10 * echo / (0.1 * t_m * t_m).max(1e-6);
            snr >= 1.0 || unit_from_hash(mix64(h ^ 0xD7EC)) < snr
        })
    }

    fn point(&self, t_m: f32, echo: f32, d: Vec3, ring: usize, h: u64) -> LidarPoint {
        let noise = (2.0 * unit_from_hash(mix64(h)) - 1.0) * self.noise_m;
        let t = (t_m + noise).max(0.0);
        let jitter = 0.9 + 0.2 * unit_from_hash(mix64(h ^ 0x1234));
        let intensity = (255.0 * echo * jitter).round().clamp(0.0, 255.0);
        let p = d * t;
        [p.x, p.y, p.z, intensity, ring as f32]
    }
}

/// Encodes points as nuScenes `.pcd.bin`: 5 little-endian f32 per point.
pub fn encode_pcd_bin(points: &[LidarPoint]) -> Vec<u8> {
    let mut out = Vec::with_capacity(points.len() * 20);
    for p in points {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::objects::Part;
    use crate::raycast::Layer;
    use crate::world::layout::RoadGrid;
    use parry3d::math::Pose;
    use parry3d::shape::SharedShape;
    use rand::SeedableRng;

    fn grid() -> RoadGrid {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        RoadGrid::new(&SimConfig::tiny().world, &mut rng)
    }

    #[test]
    fn hdl32e_geometry_on_flat_ground() {
        let model = LidarModel::new(&LidarConfig::hdl32e());
        assert_eq!(model.rays(), 32 * 1084);
        assert!(
            (model.elevation_deg(0) + 30.67).abs() < 1e-3 && (model.elevation_deg(31) - 10.67).abs() < 1e-3
        );
        let g = grid();
        let empty = Layer::empty();
        let scene = Scene {
            grid: &g,
            layers: [&empty, &empty, &empty],
        };
        let sweep = model.scan(&scene, glamx::Rot3::IDENTITY, Vec3::new(-500.0, -500.0, 1.84), 1);
        // Beams below the horizon hit the ground within 100 m: ring r has elevation -30.67 + 1.3335 r, so rings
        // 0..=22 (the last at -1.33 deg hits at 79 m) and ring 23 (0 deg) never does.
        assert_eq!(sweep.points.len(), 23 * 1084);
        for p in &sweep.points {
            assert!(
                p[2].abs() > 1.83 && p[2].abs() < 1.86,
                "ground at z = -1.84 (noise 1 cm): {p:?}"
            );
            let ring = p[4] as usize;
            let horiz = p[0].hypot(p[1]);
            let elev = p[2].atan2(horiz).to_degrees();
            assert!(
                (elev - model.elevation_deg(ring)).abs() < 0.05,
                "{elev} vs ring {ring}"
            );
            assert!((0.0..=255.0).contains(&p[3]));
        }
        let bytes = encode_pcd_bin(&sweep.points);
        assert_eq!(bytes.len(), sweep.points.len() * 20);
    }

    #[test]
    fn detection_limit_drops_dark_far_returns_and_keeps_the_rest() {
        let g = grid();
        let empty = Layer::empty();
        let scene = Scene {
            grid: &g,
            layers: [&empty, &empty, &empty],
        };
        let o = Vec3::new(-500.0, -500.0, 1.84);
        let all = LidarModel::new(&LidarConfig::hdl32e()).scan(&scene, glamx::Rot3::IDENTITY, o, 1);
        let mut cfg = LidarConfig::hdl32e();
        cfg.detection_range_10pct_m = Some(60.0);
        let kept = LidarModel::new(&cfg).scan(&scene, glamx::Rot3::IDENTITY, o, 1);
        assert!(
            !kept.points.is_empty() && kept.points.len() < all.points.len(),
            "{} of {}",
            kept.points.len(),
            all.points.len()
        );
        // Flat ground: every ray of a ring has the same range and incidence, so each ring keeps a binomial
        // share min(1, snr) of its returns, snr from the ring's range and mean echo (jitter averages to 1).
        let mut thinned = 0;
        for ring in 0..32 {
            let on_ring = |s: &Sweep| -> Vec<[f32; 5]> {
                s.points
                    .iter()
                    .filter(|p| p[4] as usize == ring)
                    .copied()
                    .collect()
            };
            let (ring_all, ring_kept) = (on_ring(&all), on_ring(&kept));
            if ring_all.len() < 200 {
                continue;
            }
            let n = ring_all.len() as f32;
            let t_m = ring_all
                .iter()
                .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
                .sum::<f32>()
                / n;
            let echo = ring_all.iter().map(|p| p[3] / 255.0).sum::<f32>() / n;
            let p = (60.0 * 60.0 * echo / (0.1 * t_m * t_m)).min(1.0);
            let share = ring_kept.len() as f32 / n;
            let tol = 5.0 * (p * (1.0 - p) / n).sqrt() + 0.05;
            assert!(
                (share - p).abs() <= tol,
                "ring {ring} at {t_m} m: kept {share}, expected {p}"
            );
            if p > 0.05 && p < 0.95 {
                thinned += 1;
            }
            if ring == 0 {
                assert_eq!(
                    ring_kept.len(),
                    ring_all.len(),
                    "the nearest ring is bright enough to return every ray"
                );
            }
        }
        assert!(
            thinned >= 2,
            "the limit must thin some rings partially, not cut them off"
        );
        // Kept points are bit-identical to the same rays without the limit.
        for p in &kept.points {
            assert!(all.points.contains(p));
        }
    }

    #[test]
    fn enclosed_sensor_returns_every_ray_and_points_lie_on_the_box() {
        let model = LidarModel::new(&LidarConfig::hdl32e());
        let g = grid();
        // A 40 x 40 x 40 m hollow room around the sensor: the inside faces return every ray.
        let wall = |c: [f32; 3], h: [f32; 3]| {
            (
                Part {
                    pose: Pose::from_translation(Vec3::from(c)),
                    shape: SharedShape::cuboid(h[0], h[1], h[2]),
                    material: crate::material::Material::plain([0.5; 3], 0.5),
                },
                Some(3),
            )
        };
        let o = [-500.0f32, -500.0, 1.84];
        let parts = vec![
            wall([o[0] + 20.5, o[1], 10.0], [0.5, 21.0, 30.0]),
            wall([o[0] - 20.5, o[1], 10.0], [0.5, 21.0, 30.0]),
            wall([o[0], o[1] + 20.5, 10.0], [21.0, 0.5, 30.0]),
            wall([o[0], o[1] - 20.5, 10.0], [21.0, 0.5, 30.0]),
        ];
        let layer = Layer::new(parts);
        let empty = Layer::empty();
        let scene = Scene {
            grid: &g,
            layers: [&empty, &empty, &layer],
        };
        let sweep = model.scan(&scene, glamx::Rot3::IDENTITY, Vec3::from(o), 2);
        assert_eq!(sweep.points.len(), 32 * 1084);
        let mut on_walls = 0;
        for (p, owner) in sweep.points.iter().zip(&sweep.owners) {
            if owner.is_some() {
                on_walls += 1;
                let m = p[0].abs().max(p[1].abs());
                assert!((m - 20.0).abs() < 0.011, "point {p:?} not on the wall plane");
            } else {
                assert!((p[2] + 1.84).abs() < 0.011, "non-wall point {p:?} must be ground");
            }
        }
        // Rings above about -5.2 deg reach the walls 20 m away before the ground.
        assert!(on_walls > 11 * 1084, "{on_walls}");
    }
}
