//! Keyframe annotations: box in the global frame, `num_lidar_pts` counted from the written keyframe cloud,
//! and a visibility level from rays cast from the camera rig.

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use parry3d::math::Vec3;
use serde::Serialize;

use crate::lidar::LidarPoint;
use crate::objects::LIFT_M;
use crate::raycast::Scene;
use crate::traffic::Actor;

/// The ground truth of one annotation as the simulator knows it (for round-trip tests and summaries).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TruthBox {
    /// `sample_annotation` token.
    pub annotation_token: String,
    /// `instance` token.
    pub instance_token: String,
    /// Category name.
    pub category: &'static str,
    /// Attribute name, if the class has one.
    pub attribute: Option<&'static str>,
    /// Box centre, global frame (m).
    pub center_m: [f64; 3],
    /// `[w, l, h]` (m).
    pub size_wlh_m: [f64; 3],
    /// Yaw about global z (rad).
    pub yaw_rad: f64,
    /// Velocity the simulator moved the object with (m/s, global).
    pub velocity_mps: [f64; 2],
    /// Keyframe points inside the box.
    pub num_lidar_pts: u32,
    /// Visibility token, `1`..`4`.
    pub visibility: u8,
}

/// An annotated box at one keyframe (before tokens are attached).
#[derive(Debug, Clone)]
pub struct BoxAt {
    /// Centre (global, m).
    pub center_m: [f64; 3],
    /// `[w, l, h]` (m).
    pub size_wlh_m: [f64; 3],
    /// Yaw (rad).
    pub yaw_rad: f64,
    /// Velocity (m/s).
    pub velocity_mps: [f64; 2],
}

impl BoxAt {
    /// The box of `actor` at scene time `t_s`.
    pub fn of(actor: &Actor, t_s: f32) -> BoxAt {
        let s = actor.state_at(t_s);
        let c = actor.box_center_at(t_s);
        BoxAt {
            center_m: c.map(f64::from),
            size_wlh_m: actor.model.box_wlh_m().map(f64::from),
            yaw_rad: f64::from(s.yaw_rad),
            velocity_mps: s.velocity_mps.map(f64::from),
        }
    }

    /// nuScenes rotation quaternion `[w, x, y, z]` of the yaw.
    pub fn rotation_wxyz(&self) -> [f64; 4] {
        let h = 0.5 * self.yaw_rad;
        [h.cos(), 0.0, 0.0, h.sin()]
    }
}

/// Counts, per box, the points of a cloud (sensor frame) that fall inside it (inclusive faces), with the
/// cloud moved to the global frame by `global_from_sensor` in f64 exactly as a reader does.
pub fn count_points_in_boxes(
    points: &[LidarPoint],
    global_from_sensor: &Isometry3<f64>,
    boxes: &[BoxAt],
) -> Vec<u32> {
    let frames: Vec<(Isometry3<f64>, [f64; 3])> = boxes
        .iter()
        .map(|b| {
            let iso = Isometry3::from_parts(
                Vector3::from(b.center_m).into(),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), b.yaw_rad),
            );
            let [w, l, h] = b.size_wlh_m;
            (iso.inverse(), [0.5 * l, 0.5 * w, 0.5 * h])
        })
        .collect();
    let mut counts = vec![0u32; boxes.len()];
    for p in points {
        let g = global_from_sensor * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        for (k, (box_from_global, half)) in frames.iter().enumerate() {
            let c = boxes[k].center_m;
            let r = half[0] + half[1];
            if (g.x - c[0]).abs() > r || (g.y - c[1]).abs() > r {
                continue;
            }
            let q = box_from_global * g;
            if q.x.abs() <= half[0] && q.y.abs() <= half[1] && q.z.abs() <= half[2] {
                counts[k] += 1;
            }
        }
    }
    counts
}

/// Visibility token (1: 0-40 %, 2: 40-60 %, 3: 60-80 %, 4: 80-100 %) of actor `index` seen from `eye`:
/// the fraction of 27 points spread through its shape that a ray from `eye` reaches without first hitting
/// something else.
pub fn visibility(scene: &Scene<'_>, eye: Vec3, actor: &Actor, index: u32, t_s: f32) -> u8 {
    let s = actor.state_at(t_s);
    let [w, l, h] = actor.model.shape_wlh_m;
    let (c, sn) = (s.yaw_rad.cos(), s.yaw_rad.sin());
    let mut visible = 0;
    let mut total = 0;
    for fx in [-0.35f32, 0.0, 0.35] {
        for fy in [-0.35f32, 0.0, 0.35] {
            for fz in [0.2f32, 0.5, 0.8] {
                let (lx, ly) = (fx * l, fy * w);
                let p = Vec3::new(
                    s.xy[0] + c * lx - sn * ly,
                    s.xy[1] + sn * lx + c * ly,
                    LIFT_M + fz * h,
                );
                let d = p - eye;
                let dist = d.length();
                total += 1;
                if dist < 1e-3 {
                    visible += 1;
                    continue;
                }
                match scene.cast(eye, d / dist, dist + 0.05) {
                    None => visible += 1,
                    Some(hit) if scene.owner(&hit) == Some(index) || hit.t >= dist - 0.05 => visible += 1,
                    Some(_) => {}
                }
            }
        }
    }
    let frac = visible as f32 / total as f32;
    if frac < 0.4 {
        1
    } else if frac < 0.6 {
        2
    } else if frac < 0.8 {
        3
    } else {
        4
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counting_is_inclusive_and_rotation_aware() {
        let b = BoxAt {
            center_m: [10.0, 0.0, 1.0],
            size_wlh_m: [2.0, 4.0, 2.0],
            yaw_rad: std::f64::consts::FRAC_PI_2,
            velocity_mps: [0.0; 2],
        };
        // Sensor at the origin with no rotation. With yaw 90 deg the box's length runs along global y.
        let pts: Vec<LidarPoint> = vec![
            [10.0, 1.9, 1.0, 0.0, 0.0],
            [10.9, 0.0, 1.0, 0.0, 0.0],
            [11.1, 0.0, 1.0, 0.0, 0.0],
            [10.0, 0.0, 2.0, 0.0, 0.0],
            [10.0, 2.1, 1.0, 0.0, 0.0],
        ];
        let counts = count_points_in_boxes(&pts, &Isometry3::identity(), &[b]);
        assert_eq!(counts, vec![3]);
    }

    #[test]
    fn every_object_return_lies_at_least_a_centimetre_inside_its_own_box() {
        use crate::config::SimConfig;
        use crate::lidar::LidarModel;
        use crate::raycast::Layer;
        use crate::traffic::spawn::spawn_scene;
        use crate::world::World;
        use rand::SeedableRng;

        let cfg = SimConfig::tiny();
        let world = World::generate(&cfg.world, cfg.locations[0], 3);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let actors = spawn_scene(&world.grid, &cfg.traffic, 1.0, &mut rng).unwrap();
        let t = 0.5;
        let parts = actors
            .actors
            .iter()
            .enumerate()
            .flat_map(|(k, a)| a.global_parts(t).into_iter().map(move |p| (p, Some(k as u32))))
            .collect();
        let objects = Layer::new(parts);
        let empty = Layer::empty();
        let scene = Scene {
            grid: &world.grid,
            layers: [&world.statics, &empty, &objects],
        };
        let ego = actors.ego.state_at(t);
        let origin = Vec3::new(ego.xy[0], ego.xy[1], 1.84);
        let sweep = LidarModel::new(&cfg.lidar).scan(&scene, glamx::Rot3::IDENTITY, origin, 9);
        let sensor = Isometry3::translation(f64::from(origin.x), f64::from(origin.y), f64::from(origin.z));
        let mut on_objects = 0;
        for (p, owner) in sweep.points.iter().zip(&sweep.owners) {
            let Some(a) = owner else { continue };
            on_objects += 1;
            let actor = &actors.actors[*a as usize];
            let b = BoxAt::of(actor, t);
            let g = sensor * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let (c, s) = (b.yaw_rad.cos(), b.yaw_rad.sin());
            let d = [g.x - b.center_m[0], g.y - b.center_m[1], g.z - b.center_m[2]];
            let local = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
            let half = [
                0.5 * b.size_wlh_m[1],
                0.5 * b.size_wlh_m[0],
                0.5 * b.size_wlh_m[2],
            ];
            for k in 0..3 {
                assert!(
                    local[k].abs() <= half[k] - 0.01,
                    "{:?} return {local:?} vs half {half:?}",
                    actor.kind
                );
            }
        }
        assert!(on_objects > 500, "{on_objects}");
    }
}
