//! Ground removal: Ground Plane Fitting (Zermas et al., ICRA 2017) as in the CALICO development code, and a
//! RANSAC plane fit as the alternative.
//!
//! GPF (docs/method.md §3.2): the cloud is cut into slabs along x, `[s, s + width)` for `s = -max_range, …`
//! below `max_range` (11 slabs of 10 m for ±54 m; points outside every slab are never ground). A slab with
//! fewer than `lpr_count` points is skipped. Candidates are the slab points with `z >= -sensor_height - 0.5`;
//! the lowest-point representative (LPR) is the mean z of the `lpr_count` lowest candidates, and the seeds
//! are the candidates below `LPR + seed_threshold`. Then `iterations` times: fit a plane to the seeds (normal
//! = the covariance eigenvector of the smallest eigenvalue, **oriented so that n_z > 0**, `d = -n · mean`)
//! and keep the seeds with `n · p + d < distance_threshold`. Ground = slab points with `n · p + d <
//! distance_threshold` (a signed test: everything below the plane is ground). The development code took the
//! SVD's normal as it came, whose sign is arbitrary; orienting it up is calico's fix
//! (docs/method.md §3.2 step 1, §11 item 1).

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Parameters of Ground Plane Fitting (defaults: the development code's `get_ground_plane_grf`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GpfConfig {
    /// Slabs cover `[-max_range_m, max_range_m)` along x, rounded up to whole slabs (54 m).
    pub max_range_m: f32,
    /// Slab width along x (10 m).
    pub segment_width_m: f32,
    /// Height of the sensor above the ground (1.841 m); candidates lie above `-sensor_height_m - 0.5`.
    pub sensor_height_m: f32,
    /// Plane refits (5).
    pub iterations: usize,
    /// Lowest points averaged into the LPR, and the minimum slab size (50).
    pub lpr_count: usize,
    /// Seeds lie below `LPR + seed_threshold_m` (0.5 m).
    pub seed_threshold_m: f32,
    /// Ground lies below `distance_threshold_m` above the plane (0.2 m).
    pub distance_threshold_m: f32,
}

impl GpfConfig {
    /// The development code's values for nuScenes.
    pub fn nuscenes() -> Self {
        Self {
            max_range_m: 54.0,
            segment_width_m: 10.0,
            sensor_height_m: 1.841,
            iterations: 5,
            lpr_count: 50,
            seed_threshold_m: 0.5,
            distance_threshold_m: 0.2,
        }
    }
}

impl Default for GpfConfig {
    fn default() -> Self {
        Self::nuscenes()
    }
}

/// Parameters of the RANSAC alternative (the development code's unused routine).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RansacConfig {
    /// Inlier distance while searching (0.05 m).
    pub fit_threshold_m: f32,
    /// Number of 3-point samples (1000).
    pub iterations: usize,
    /// Final ground test `|n · p + d| < inlier_threshold_m` with the best plane (0.2 m).
    pub inlier_threshold_m: f32,
    /// Seed of the sampling.
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            fit_threshold_m: 0.05,
            iterations: 1000,
            inlier_threshold_m: 0.2,
            seed: 0,
        }
    }
}

/// Which ground removal runs before clustering.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundRemoval {
    /// Keep every point.
    Off,
    /// Ground Plane Fitting (the pooling default).
    Gpf(GpfConfig),
    /// A single RANSAC plane.
    Ransac(RansacConfig),
}

/// A plane `n · p + d = 0` with a unit normal pointing up (`n_z >= 0`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// Unit normal.
    pub normal: [f64; 3],
    /// Offset.
    pub d: f64,
}

impl Plane {
    /// Signed distance of `p` above the plane.
    #[inline]
    pub fn signed_distance(&self, p: &[f32; 3]) -> f64 {
        self.normal[0] * p[0] as f64 + self.normal[1] * p[1] as f64 + self.normal[2] * p[2] as f64 + self.d
    }

    /// Least-squares plane through `points` (None for fewer than 3 points). The normal is the eigenvector of the
    /// smallest eigenvalue of the population covariance, flipped to point up.
    pub fn fit(points: &[[f32; 3]]) -> Option<Plane> {
        if points.len() < 3 {
            return None;
        }
        let n = points.len() as f64;
        let mut mean = Vector3::zeros();
        for p in points {
            mean += Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        }
        mean /= n;
        let mut cov = Matrix3::zeros();
        for p in points {
            let v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - mean;
            cov += v * v.transpose();
        }
        cov /= n;
        let eig = SymmetricEigen::new(cov);
        let k = eig.eigenvalues.imin();
        let mut normal: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
        if normal.z < 0.0 {
            normal = -normal;
        }
        let norm = normal.norm();
        if norm.is_nan() || norm <= 0.0 || !norm.is_finite() {
            return None;
        }
        normal /= norm;
        Some(Plane {
            normal: [normal.x, normal.y, normal.z],
            d: -normal.dot(&mean),
        })
    }
}

/// Ground removal with reusable scratch buffers.
#[derive(Debug)]
pub struct GroundFilter {
    method: GroundRemoval,
    slab_of: Vec<u32>,
    slab_points: Vec<[f32; 3]>,
    slab_index: Vec<u32>,
    seeds: Vec<[f32; 3]>,
    zs: Vec<f32>,
}

impl GroundFilter {
    /// Validates `method`.
    pub fn new(method: GroundRemoval) -> Result<Self> {
        match &method {
            GroundRemoval::Gpf(c) => {
                if !(c.segment_width_m > 0.0 && c.max_range_m > 0.0) {
                    return Err(Error::invalid(
                        "gpf",
                        "segment_width_m and max_range_m must be positive",
                    ));
                }
                if c.lpr_count == 0 {
                    return Err(Error::invalid("gpf.lpr_count", "must be at least 1"));
                }
            }
            GroundRemoval::Ransac(c) if c.iterations == 0 => {
                return Err(Error::invalid("ransac.iterations", "must be at least 1"));
            }
            _ => {}
        }
        Ok(Self {
            method,
            slab_of: Vec::new(),
            slab_points: Vec::new(),
            slab_index: Vec::new(),
            seeds: Vec::new(),
            zs: Vec::new(),
        })
    }

    /// The configured method.
    pub fn method(&self) -> &GroundRemoval {
        &self.method
    }

    /// Marks ground points: `is_ground[i]` for each of `points` (finite coordinates expected).
    pub fn segment(&mut self, points: &[[f32; 3]], is_ground: &mut Vec<bool>) {
        is_ground.clear();
        is_ground.resize(points.len(), false);
        match self.method.clone() {
            GroundRemoval::Off => {}
            GroundRemoval::Gpf(cfg) => self.gpf(&cfg, points, is_ground),
            GroundRemoval::Ransac(cfg) => ransac(&cfg, points, is_ground),
        }
    }

    fn gpf(&mut self, cfg: &GpfConfig, points: &[[f32; 3]], is_ground: &mut [bool]) {
        let nslabs = ((2.0 * cfg.max_range_m) / cfg.segment_width_m).ceil() as usize;
        // Bucket the points by slab (counting sort), keeping input order inside a slab.
        let mut start = vec![0u32; nslabs + 1];
        self.slab_of.clear();
        for p in points {
            let s = ((p[0] + cfg.max_range_m) / cfg.segment_width_m).floor();
            let s = if s >= 0.0 && (s as usize) < nslabs {
                s as u32
            } else {
                u32::MAX
            };
            self.slab_of.push(s);
            if s != u32::MAX {
                start[s as usize + 1] += 1;
            }
        }
        for k in 0..nslabs {
            start[k + 1] += start[k];
        }
        self.slab_index.clear();
        self.slab_index.resize(start[nslabs] as usize, 0);
        let mut fill = start.clone();
        for (i, &s) in self.slab_of.iter().enumerate() {
            if s != u32::MAX {
                self.slab_index[fill[s as usize] as usize] = i as u32;
                fill[s as usize] += 1;
            }
        }
        for k in 0..nslabs {
            let idx = &self.slab_index[start[k] as usize..start[k + 1] as usize];
            if idx.len() < cfg.lpr_count {
                continue;
            }
            self.slab_points.clear();
            self.slab_points.extend(idx.iter().map(|&i| points[i as usize]));
            if let Some(plane) = gpf_slab(cfg, &self.slab_points, &mut self.seeds, &mut self.zs) {
                let thr = cfg.distance_threshold_m as f64;
                for (&i, p) in idx.iter().zip(&self.slab_points) {
                    if plane.signed_distance(p) < thr {
                        is_ground[i as usize] = true;
                    }
                }
            }
        }
    }
}

/// The plane of one slab (None when it has no usable seeds).
fn gpf_slab(
    cfg: &GpfConfig,
    slab: &[[f32; 3]],
    seeds: &mut Vec<[f32; 3]>,
    zs: &mut Vec<f32>,
) -> Option<Plane> {
    let floor_z = -cfg.sensor_height_m - 0.5;
    zs.clear();
    zs.extend(slab.iter().map(|p| p[2]).filter(|&z| z >= floor_z));
    if zs.is_empty() {
        return None;
    }
    let k = cfg.lpr_count.min(zs.len());
    if k < zs.len() {
        zs.select_nth_unstable_by(k - 1, f32::total_cmp);
    }
    let lpr = zs[..k].iter().map(|&z| z as f64).sum::<f64>() / k as f64;
    let seed_top = lpr + cfg.seed_threshold_m as f64;
    seeds.clear();
    seeds.extend(
        slab.iter()
            .copied()
            .filter(|p| p[2] >= floor_z && (p[2] as f64) < seed_top),
    );
    let thr = cfg.distance_threshold_m as f64;
    let mut model = None;
    for _ in 0..cfg.iterations {
        let Some(plane) = Plane::fit(seeds) else { break };
        model = Some(plane);
        seeds.retain(|p| plane.signed_distance(p) < thr);
    }
    model
}

/// RANSAC: the 3-point plane with the most `|distance| < fit_threshold` inliers, then `|distance| < inlier`.
fn ransac(cfg: &RansacConfig, points: &[[f32; 3]], is_ground: &mut [bool]) {
    if points.len() < 3 {
        return;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut best: Option<(usize, Plane)> = None;
    for _ in 0..cfg.iterations {
        let i = rng.random_range(0..points.len());
        let j = rng.random_range(0..points.len());
        let k = rng.random_range(0..points.len());
        let Some(plane) = plane_through(&points[i], &points[j], &points[k]) else {
            continue;
        };
        let thr = cfg.fit_threshold_m as f64;
        let count = points
            .iter()
            .filter(|p| plane.signed_distance(p).abs() < thr)
            .count();
        if best.is_none_or(|(c, _)| count > c) {
            best = Some((count, plane));
        }
    }
    if let Some((_, plane)) = best {
        let thr = cfg.inlier_threshold_m as f64;
        for (g, p) in is_ground.iter_mut().zip(points) {
            *g = plane.signed_distance(p).abs() < thr;
        }
    }
}

/// The plane through three points, normal up (None when they are collinear).
fn plane_through(a: &[f32; 3], b: &[f32; 3], c: &[f32; 3]) -> Option<Plane> {
    let v = |p: &[f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let (a, b, c) = (v(a), v(b), v(c));
    let mut n = (b - a).cross(&(c - a));
    let norm = n.norm();
    if norm.is_nan() || norm <= 1e-9 {
        return None;
    }
    n /= norm;
    if n.z < 0.0 {
        n = -n;
    }
    Some(Plane {
        normal: [n.x, n.y, n.z],
        d: -n.dot(&a),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{SceneConfig, driving_scene};

    #[test]
    fn plane_fit_recovers_a_tilted_plane_with_up_normal() {
        let pts: Vec<[f32; 3]> = (0..100)
            .map(|i| {
                let (x, y) = ((i % 10) as f32, (i / 10) as f32);
                [x, y, -1.8 + 0.1 * x]
            })
            .collect();
        let p = Plane::fit(&pts).unwrap();
        assert!(p.normal[2] > 0.0);
        assert!(pts.iter().all(|q| p.signed_distance(q).abs() < 1e-4));
        assert!(Plane::fit(&pts[..2]).is_none());
    }

    fn ground_quality(method: GroundRemoval) -> (f64, f64) {
        let cloud = driving_scene(&SceneConfig::sweep(0));
        let mut gf = GroundFilter::new(method).unwrap();
        let mut is_ground = Vec::new();
        gf.segment(&cloud.points, &mut is_ground);
        let in_range = |p: &[f32; 3]| p[0].abs() < 54.0 && p[1].abs() < 54.0;
        let (mut tp, mut truth, mut fp, mut objects) = (0, 0, 0, 0);
        for ((p, &g), &o) in cloud.points.iter().zip(&is_ground).zip(&cloud.object) {
            if !in_range(p) {
                continue;
            }
            if o < 0 {
                truth += 1;
                tp += g as usize;
            } else if p[2] > -1.8 + 0.3 {
                objects += 1;
                fp += g as usize;
            }
        }
        (tp as f64 / truth as f64, fp as f64 / objects as f64)
    }

    #[test]
    fn gpf_finds_the_ground_and_spares_objects() {
        let (recall, false_rate) = ground_quality(GroundRemoval::Gpf(GpfConfig::nuscenes()));
        assert!(recall > 0.99, "ground recall {recall}");
        assert!(false_rate < 0.01, "object points taken as ground {false_rate}");
    }

    #[test]
    fn ransac_finds_the_flat_ground() {
        let (recall, false_rate) = ground_quality(GroundRemoval::Ransac(RansacConfig::default()));
        assert!(recall > 0.99, "ground recall {recall}");
        assert!(false_rate < 0.01, "object points taken as ground {false_rate}");
    }
}
