//! LiDAR–camera misalignment: spatial (the extrinsics the model is given are off) and temporal (the LiDAR
//! frame is late), and the ego motion the temporal one needs.

use calico_data::Sample;
use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Rotation error of every camera's extrinsics (deg); the translation error is 0.04 m per degree.
pub(super) const ROTATION_DEG: [f64; 6] = [0.0, 0.5, 1.0, 2.0, 3.0, 5.0];
/// Translation error per degree of rotation error (m).
const SHIFT_M_PER_DEG: f64 = 0.04;
/// LiDAR delay (s).
pub(super) const DELAY_S: [f64; 6] = [0.0, 0.05, 0.1, 0.2, 0.3, 0.5];

/// The ego vehicle's planar motion at a keyframe, in its own frame (x forward, y left).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoMotion {
    /// Velocity in the ego frame (m/s).
    pub velocity_mps: [f64; 2],
    /// Yaw rate (rad/s, counter-clockwise).
    pub yaw_rate_rad_s: f64,
}

impl EgoMotion {
    /// Standing still.
    pub fn stationary() -> Self {
        Self::default()
    }

    /// The constant motion that takes the ego pose of `from` to that of `to` (in `from`'s ego frame); standing
    /// still when the timestamps are not increasing.
    pub fn between(from: &Sample, to: &Sample) -> Self {
        let dt = (to.timestamp_us - from.timestamp_us) as f64 * 1e-6;
        if dt <= 0.0 {
            return Self::stationary();
        }
        let rel = from.global_from_ego.inverse() * to.global_from_ego;
        let (_, _, yaw) = rel.rotation.euler_angles();
        EgoMotion {
            velocity_mps: [rel.translation.x / dt, rel.translation.y / dt],
            yaw_rate_rad_s: yaw / dt,
        }
    }

    /// The motion at every sample of an ordered sequence: towards the next keyframe of the same scene, else
    /// from the previous one, else standing still.
    pub fn for_sequence(samples: &[Sample]) -> Vec<EgoMotion> {
        (0..samples.len())
            .map(|i| {
                let same = |j: usize| samples[j].scene_name == samples[i].scene_name;
                if i + 1 < samples.len() && same(i + 1) {
                    Self::between(&samples[i], &samples[i + 1])
                } else if i > 0 && same(i - 1) {
                    Self::between(&samples[i - 1], &samples[i])
                } else {
                    Self::stationary()
                }
            })
            .collect()
    }

    /// Pose of the ego `dt_s` later, in the ego frame now.
    pub fn ego_from_ego_later(&self, dt_s: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.velocity_mps[0] * dt_s, self.velocity_mps[1] * dt_s, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, self.yaw_rate_rad_s * dt_s),
        )
    }
}

fn random_unit(rng: &mut ChaCha8Rng) -> Unit<Vector3<f64>> {
    loop {
        let v = Vector3::new(
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
        );
        if let Some(u) = Unit::try_new(v, 1e-6) {
            return u;
        }
    }
}

/// The extrinsics error of severity `s` with fixed random directions: rotation by `ROTATION_DEG[s]` about
/// `axis`, shift by `SHIFT_M_PER_DEG · ROTATION_DEG[s]` along `dir`.
pub(super) fn extrinsics_error(
    s: usize,
    axis: &Unit<Vector3<f64>>,
    dir: &Unit<Vector3<f64>>,
) -> Isometry3<f64> {
    let deg = ROTATION_DEG[s];
    Isometry3::from_parts(
        Translation3::from(dir.into_inner() * (SHIFT_M_PER_DEG * deg)),
        UnitQuaternion::from_axis_angle(axis, deg.to_radians()),
    )
}

pub(super) fn spatial(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    for cam in &mut sample.cameras {
        let (axis, dir) = (random_unit(rng), random_unit(rng));
        let err = extrinsics_error(s, &axis, &dir);
        cam.lidar_from_camera *= err;
        cam.ego_from_camera *= err;
    }
}

pub(super) fn temporal(sample: &mut Sample, s: usize, motion: &EgoMotion) {
    // The sensor saw the scene DELAY_S earlier, from where the ego was then; its points are given as if now.
    let ego_then_from_ego_now = motion.ego_from_ego_later(DELAY_S[s]);
    let lidar_then_from_lidar_now =
        sample.ego_from_lidar.inverse() * ego_then_from_ego_now * sample.ego_from_lidar;
    for p in &mut sample.lidar.points {
        let q = lidar_then_from_lidar_now * Point3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
        (p.x_m, p.y_m, p.z_m) = (q.x as f32, q.y as f32, q.z as f32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fixture;

    #[test]
    fn motion_between_recovers_a_constant_drive() {
        let mut a = fixture::sample(0, false);
        let mut b = a.clone();
        a.timestamp_us = 1_000_000;
        b.timestamp_us = 1_500_000;
        b.global_from_ego = a.global_from_ego
            * EgoMotion {
                velocity_mps: [8.0, 0.5],
                yaw_rate_rad_s: 0.2,
            }
            .ego_from_ego_later(0.5);
        let m = EgoMotion::between(&a, &b);
        assert!((m.velocity_mps[0] - 8.0).abs() < 1e-9 && (m.velocity_mps[1] - 0.5).abs() < 1e-9);
        assert!((m.yaw_rate_rad_s - 0.2).abs() < 1e-9);
        let seq = EgoMotion::for_sequence(&[a, b]);
        assert_eq!(seq[0], seq[1]);
    }

    #[test]
    fn a_delayed_frame_puts_static_points_farther_ahead() {
        let s = fixture::sample(0, false);
        let motion = EgoMotion {
            velocity_mps: [10.0, 0.0],
            yaw_rate_rad_s: 0.0,
        };
        let mut late = s.clone();
        temporal(&mut late, 2, &motion);
        // 0.1 s at 10 m/s: everything 1 m farther along ego +x.
        for (p, q) in s.lidar.points.iter().zip(&late.lidar.points).take(100) {
            let d = s.ego_from_lidar.rotation
                * Vector3::new(
                    f64::from(q.x_m - p.x_m),
                    f64::from(q.y_m - p.y_m),
                    f64::from(q.z_m - p.z_m),
                );
            assert!(
                (d.x - 1.0).abs() < 1e-4 && d.y.abs() < 1e-4 && d.z.abs() < 1e-4,
                "{d}"
            );
        }
    }
}
