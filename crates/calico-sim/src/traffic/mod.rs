//! Road users of a scene: actors with a model, a motion and a behaviour, and the ego vehicle.

pub mod occupancy;
pub mod spawn;

use std::sync::Arc;

use parry3d::math::{Pose, Rot3, Vec3};

use crate::objects::{LIFT_M, Model, ObjectKind, Part};
use crate::path::Path;

/// How an actor moves.
#[derive(Debug, Clone)]
pub enum Motion {
    /// Stationary at `xy` with heading `yaw_rad`.
    Fixed {
        /// Global position of the footprint centre (m).
        xy: [f32; 2],
        /// Heading (rad).
        yaw_rad: f32,
    },
    /// Moving along a path at constant speed; arc length `s0_m + speed_mps * t` at scene time `t`.
    Along {
        /// The path.
        path: Arc<Path>,
        /// Arc length at scene time 0 (m).
        s0_m: f32,
        /// Speed (m/s).
        speed_mps: f32,
    },
}

/// The kinematic state of an actor at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    /// Footprint centre (m, global).
    pub xy: [f32; 2],
    /// Heading (rad).
    pub yaw_rad: f32,
    /// Velocity (m/s, global).
    pub velocity_mps: [f32; 2],
}

impl Motion {
    /// State at scene time `t_s`.
    pub fn state_at(&self, t_s: f32) -> State {
        match self {
            Motion::Fixed { xy, yaw_rad } => State {
                xy: *xy,
                yaw_rad: *yaw_rad,
                velocity_mps: [0.0, 0.0],
            },
            Motion::Along {
                path,
                s0_m,
                speed_mps,
            } => {
                let (xy, yaw_rad) = path.pose_at(s0_m + speed_mps * t_s);
                State {
                    xy,
                    yaw_rad,
                    velocity_mps: [speed_mps * yaw_rad.cos(), speed_mps * yaw_rad.sin()],
                }
            }
        }
    }

    /// Whether it ever moves.
    pub fn is_moving(&self) -> bool {
        matches!(self, Motion::Along { speed_mps, .. } if *speed_mps > 0.0)
    }
}

/// What an actor is doing, which with its kind decides the nuScenes attribute.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Behaviour {
    /// Driving or riding in traffic.
    Driving,
    /// A vehicle waiting in the road (at a stop line).
    Stopped,
    /// Parked.
    Parked,
    /// A pedestrian walking.
    Walking,
    /// A pedestrian standing.
    Standing,
    /// Street furniture (cones, barriers, racks).
    Placed,
}

/// One annotated road user or object.
#[derive(Debug, Clone)]
pub struct Actor {
    /// Kind (category, shape).
    pub kind: ObjectKind,
    /// Shape and box size.
    pub model: Model,
    /// Trajectory.
    pub motion: Motion,
    /// Behaviour.
    pub behaviour: Behaviour,
}

impl Actor {
    /// State at scene time `t_s`.
    pub fn state_at(&self, t_s: f32) -> State {
        self.motion.state_at(t_s)
    }

    /// The nuScenes attribute name, `None` for classes without attributes.
    pub fn attribute(&self) -> Option<&'static str> {
        match self.kind {
            ObjectKind::Motorcycle { rider } | ObjectKind::Bicycle { rider } => Some(if rider {
                "cycle.with_rider"
            } else {
                "cycle.without_rider"
            }),
            ObjectKind::Pedestrian(_) => Some(if self.motion.is_moving() {
                "pedestrian.moving"
            } else {
                "pedestrian.standing"
            }),
            k if k.is_vehicle() => Some(match self.behaviour {
                _ if self.motion.is_moving() => "vehicle.moving",
                Behaviour::Stopped | Behaviour::Driving => "vehicle.stopped",
                _ => "vehicle.parked",
            }),
            _ => None,
        }
    }

    /// The parts at scene time `t_s`, in the global frame.
    pub fn global_parts(&self, t_s: f32) -> Vec<Part> {
        let s = self.state_at(t_s);
        let world_from_object = Pose::from_parts(
            Vec3::new(s.xy[0], s.xy[1], LIFT_M),
            Rot3::from_rotation_z(s.yaw_rad),
        );
        self.model
            .parts
            .iter()
            .map(|p| Part {
                pose: world_from_object * p.pose,
                shape: p.shape.clone(),
                material: p.material,
            })
            .collect()
    }

    /// Annotated box centre (global, m) at scene time `t_s`.
    pub fn box_center_at(&self, t_s: f32) -> [f32; 3] {
        let s = self.state_at(t_s);
        [s.xy[0], s.xy[1], self.model.box_center_z_m()]
    }
}

/// The ego vehicle: a route driven at constant speed.
#[derive(Debug, Clone)]
pub struct Ego {
    /// Route.
    pub path: Arc<Path>,
    /// Arc length at scene time 0.
    pub s0_m: f32,
    /// Speed (m/s).
    pub speed_mps: f32,
}

/// Ego body used for collision checks: length, width, and its centre ahead of the ego origin (rear axle).
pub const EGO_LWH_M: [f32; 3] = [4.1, 1.8, 1.6];
/// Distance from the ego origin (rear axle) forward to the centre of its body.
pub const EGO_CENTER_AHEAD_M: f32 = 1.3;

impl Ego {
    /// Ego origin pose at scene time `t_s`: position of the rear axle on the ground and heading.
    pub fn state_at(&self, t_s: f32) -> State {
        Motion::Along {
            path: self.path.clone(),
            s0_m: self.s0_m,
            speed_mps: self.speed_mps,
        }
        .state_at(t_s)
    }
}

/// Everything that moves or stands in one scene.
#[derive(Debug, Clone)]
pub struct SceneActors {
    /// The ego vehicle.
    pub ego: Ego,
    /// Annotated objects.
    pub actors: Vec<Actor>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::build;
    use rand::SeedableRng;

    #[test]
    fn attributes_follow_kind_and_motion() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let path = Arc::new(Path::straight([0.0, 0.0], [1.0, 0.0], 100.0).unwrap());
        let moving = Motion::Along {
            path,
            s0_m: 100.0,
            speed_mps: 5.0,
        };
        let fixed = Motion::Fixed {
            xy: [0.0, 0.0],
            yaw_rad: 0.0,
        };
        let mk = |kind, motion: &Motion, behaviour, rng: &mut rand_chacha::ChaCha8Rng| Actor {
            kind,
            model: build(kind, crate::config::CarPaint::Uniform, rng),
            motion: motion.clone(),
            behaviour,
        };
        assert_eq!(
            mk(ObjectKind::Car, &moving, Behaviour::Driving, &mut rng).attribute(),
            Some("vehicle.moving")
        );
        assert_eq!(
            mk(ObjectKind::Car, &fixed, Behaviour::Parked, &mut rng).attribute(),
            Some("vehicle.parked")
        );
        assert_eq!(
            mk(ObjectKind::BusRigid, &fixed, Behaviour::Stopped, &mut rng).attribute(),
            Some("vehicle.stopped")
        );
        let ped = ObjectKind::Pedestrian(crate::objects::PedestrianKind::Adult);
        assert_eq!(
            mk(ped, &fixed, Behaviour::Standing, &mut rng).attribute(),
            Some("pedestrian.standing")
        );
        assert_eq!(
            mk(ped, &moving, Behaviour::Walking, &mut rng).attribute(),
            Some("pedestrian.moving")
        );
        let bike = ObjectKind::Bicycle { rider: false };
        assert_eq!(
            mk(bike, &fixed, Behaviour::Parked, &mut rng).attribute(),
            Some("cycle.without_rider")
        );
        assert_eq!(
            mk(ObjectKind::TrafficCone, &fixed, Behaviour::Placed, &mut rng).attribute(),
            None
        );
        let a = mk(ObjectKind::Car, &moving, Behaviour::Driving, &mut rng);
        let s = a.state_at(2.0);
        assert!((s.xy[0] - 10.0).abs() < 1e-4 && (s.velocity_mps[0] - 5.0).abs() < 1e-5);
    }
}
