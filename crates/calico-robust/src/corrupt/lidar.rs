//! The LiDAR corruptions: weather (fog, rain, snow), beam dropping, crosstalk, incomplete echo, motion blur.
//!
//! Each point gets the same draws at every severity (uniforms `u`, normals `n`), compared with a threshold or
//! scaled by a magnitude that grows with the severity. Points are edited in place or removed; the keyframe's
//! points stay first and `keyframe_points` counts the ones that survive.

use calico_data::{ClassLabel, DetectionClass, LidarPoint, Sample};
use nalgebra::Point3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::BeamLayout;

/// Fog attenuation β (1/m) per severity; a return at range r survives with probability `exp(−2βr)`.
pub(super) const FOG_BETA: [f64; 6] = [0.0, 0.004, 0.008, 0.015, 0.025, 0.04];
/// Share of the lost fog returns that come back as back-scatter at a random fraction of the range.
const FOG_SCATTER: f32 = 0.3;
/// Rain loss probability per severity.
pub(super) const RAIN_DROP: [f64; 6] = [0.0, 0.04, 0.08, 0.14, 0.2, 0.3];
/// Rain range noise std (m).
const RAIN_NOISE_M: [f32; 6] = [0.0, 0.02, 0.04, 0.06, 0.09, 0.12];
/// Snow loss probability per severity.
pub(super) const SNOW_DROP: [f64; 6] = [0.0, 0.08, 0.15, 0.25, 0.35, 0.5];
/// Snow range noise std (m).
const SNOW_NOISE_M: [f32; 6] = [0.0, 0.02, 0.04, 0.06, 0.08, 0.1];
/// Fraction of the rings dropped.
pub(super) const BEAM_FRACTION: [f64; 6] = [0.0, 0.125, 0.25, 0.375, 0.5, 0.75];
/// Fraction of returns moved to a random range on their ray.
pub(super) const CROSSTALK: [f64; 6] = [0.0, 0.004, 0.008, 0.015, 0.025, 0.04];
/// Loss probability of returns inside vehicle boxes.
pub(super) const ECHO_DROP: [f64; 6] = [0.0, 0.5, 0.65, 0.75, 0.85, 0.95];
/// Jitter std per axis (m).
pub(super) const JITTER_M: [f64; 6] = [0.0, 0.04, 0.08, 0.12, 0.16, 0.2];

/// Keeps the points for which `f` returns `Some`, in order, and recounts the keyframe's points.
fn edit_points(sample: &mut Sample, mut f: impl FnMut(&LidarPoint) -> Option<LidarPoint>) {
    let keyframe = sample.keyframe_points.min(sample.lidar.len());
    let mut kept_keyframe = 0;
    let mut out = Vec::with_capacity(sample.lidar.len());
    for (i, p) in sample.lidar.points.iter().enumerate() {
        if let Some(q) = f(p) {
            out.push(q);
            if i < keyframe {
                kept_keyframe += 1;
            }
        }
    }
    sample.lidar.points = out;
    sample.keyframe_points = kept_keyframe;
}

fn range(p: &LidarPoint) -> f32 {
    (p.x_m * p.x_m + p.y_m * p.y_m + p.z_m * p.z_m).sqrt()
}

/// The point moved along its ray (from the sensor origin) to `new_range` (m).
fn at_range(p: &LidarPoint, new_range: f32) -> LidarPoint {
    let r = range(p);
    if r <= 1e-6 {
        return *p;
    }
    let k = new_range / r;
    LidarPoint {
        x_m: p.x_m * k,
        y_m: p.y_m * k,
        z_m: p.z_m * k,
        ..*p
    }
}

fn normal(rng: &mut ChaCha8Rng) -> f32 {
    StandardNormal.sample(rng)
}

pub(super) fn fog(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    let beta = FOG_BETA[s] as f32;
    edit_points(sample, |p| {
        let (u_loss, u_scatter, u_range) = (rng.random::<f32>(), rng.random::<f32>(), rng.random::<f32>());
        let r = range(p);
        let survive = (-2.0 * beta * r).exp();
        if u_loss < 1.0 - survive {
            if u_scatter < FOG_SCATTER {
                let mut q = at_range(p, (r * u_range).clamp(r.min(1.5), r));
                q.intensity *= 0.1;
                return Some(q);
            }
            return None;
        }
        Some(LidarPoint {
            intensity: p.intensity * survive,
            ..*p
        })
    });
}

pub(super) fn rain(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    let (drop, sigma) = (RAIN_DROP[s] as f32, RAIN_NOISE_M[s]);
    let dim = 1.0 - 0.06 * s as f32;
    edit_points(sample, |p| {
        let (u_loss, u_splash, u_range, n) = (
            rng.random::<f32>(),
            rng.random::<f32>(),
            rng.random::<f32>(),
            normal(rng),
        );
        let r = range(p);
        if u_loss < drop {
            if u_splash < 0.2 {
                let mut q = at_range(p, (1.0 + 3.0 * u_range).min(r));
                q.intensity *= 0.2;
                return Some(q);
            }
            return None;
        }
        let mut q = at_range(p, (r + sigma * n).max(0.0));
        q.intensity *= dim;
        Some(q)
    });
}

pub(super) fn snow(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    let (drop, sigma) = (SNOW_DROP[s] as f32, SNOW_NOISE_M[s]);
    edit_points(sample, |p| {
        let (u_loss, u_flake, u_range, n) = (
            rng.random::<f32>(),
            rng.random::<f32>(),
            rng.random::<f32>(),
            normal(rng),
        );
        let r = range(p);
        if u_loss < drop {
            if u_flake < 0.5 {
                let mut q = at_range(p, (r * u_range).clamp(r.min(1.5), r));
                q.intensity *= 0.3;
                return Some(q);
            }
            return None;
        }
        Some(at_range(p, (r + sigma * n).max(0.0)))
    });
}

pub(super) fn beam_dropping(sample: &mut Sample, s: usize, beams: &BeamLayout, rng: &mut ChaCha8Rng) {
    let mut order: Vec<usize> = (0..beams.beams).collect();
    for i in 0..order.len() {
        let j = rng.random_range(i..order.len());
        order.swap(i, j);
    }
    let n_drop = (beams.beams as f64 * BEAM_FRACTION[s]).round() as usize;
    let mut dropped = vec![false; beams.beams];
    for &ring in order.iter().take(n_drop) {
        dropped[ring] = true;
    }
    edit_points(sample, |p| {
        (!dropped[beams.ring(p.x_m, p.y_m, p.z_m)]).then_some(*p)
    });
}

pub(super) fn crosstalk(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    let share = CROSSTALK[s] as f32;
    edit_points(sample, |p| {
        let (u_pick, u_range) = (rng.random::<f32>(), rng.random::<f32>());
        Some(if u_pick < share {
            at_range(p, 1.0 + 69.0 * u_range)
        } else {
            *p
        })
    });
}

fn is_vehicle(label: ClassLabel) -> bool {
    use DetectionClass::*;
    matches!(
        label,
        ClassLabel::Detection(Car | Truck | Bus | Trailer | ConstructionVehicle)
            | ClassLabel::Waymo(calico_data::WaymoClass::Vehicle)
    )
}

pub(super) fn incomplete_echo(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    let drop = ECHO_DROP[s] as f32;
    let boxes: Vec<_> = sample
        .annotations
        .iter()
        .filter(|a| is_vehicle(a.label))
        .map(|a| {
            let b = a.box_in_lidar;
            (b, 0.5 * b.length_m().hypot(b.width_m()).hypot(b.height_m()))
        })
        .collect();
    edit_points(sample, |p| {
        let u = rng.random::<f32>();
        let q = Point3::new(p.x_m, p.y_m, p.z_m);
        let on_vehicle = boxes
            .iter()
            .any(|(b, reach)| (q - b.center).norm() <= *reach && b.contains(&q));
        (!(on_vehicle && u < drop)).then_some(*p)
    });
}

pub(super) fn jitter(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    let sigma = JITTER_M[s] as f32;
    edit_points(sample, |p| {
        let (nx, ny, nz) = (normal(rng), normal(rng), normal(rng));
        Some(LidarPoint {
            x_m: p.x_m + sigma * nx,
            y_m: p.y_m + sigma * ny,
            z_m: p.z_m + sigma * nz,
            ..*p
        })
    });
}
