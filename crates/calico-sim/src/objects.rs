//! Object models: nuScenes categories with realistic sizes and class-typical shapes built from parry primitives.
//!
//! Every model is built in its own box frame (x forward along the length, y left, z up, origin at the centre
//! of the footprint on the ground) and fits inside `[-l/2, l/2] x [-w/2, w/2] x [0, h]` of its shape size.
//! When placed, the shape is lifted by [`LIFT_M`] and the annotated box is the shape size grown by
//! [`BOX_MARGIN_M`] on every side, so LiDAR returns on an object are at least 3 cm inside its box and the ground
//! (z = 0) is 3 cm below it: `num_lidar_pts` does not depend on rounding.

use parry3d::math::{Pose, Rot3, Vec3};
use parry3d::shape::SharedShape;
use rand::Rng;
use rand::seq::IndexedRandom;

use crate::config::CarPaint;
use crate::material::{Material, Pattern};

/// Height of the shape's lowest point above the ground (m).
pub const LIFT_M: f32 = 0.06;
/// Margin between the shape and its annotated box on every side (m).
pub const BOX_MARGIN_M: f32 = 0.03;

/// One primitive of a model: pose in the object frame, shape and material.
#[derive(Clone)]
pub struct Part {
    /// Object-from-part pose.
    pub pose: Pose,
    /// The primitive.
    pub shape: SharedShape,
    /// Its look.
    pub material: Material,
}

impl std::fmt::Debug for Part {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Part")
            .field("pose", &self.pose)
            .field("material", &self.material)
            .finish()
    }
}

/// Pedestrian sub-categories.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PedestrianKind {
    /// `human.pedestrian.adult`.
    Adult,
    /// `human.pedestrian.child`.
    Child,
    /// `human.pedestrian.construction_worker`.
    ConstructionWorker,
    /// `human.pedestrian.police_officer`.
    PoliceOfficer,
}

/// What an object is; picks the category, the size distribution and the shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectKind {
    /// `vehicle.car`: body + cabin + wheels.
    Car,
    /// `vehicle.truck`: cab + cargo box + chassis.
    Truck,
    /// `vehicle.bus.rigid`: one long body with a window band.
    BusRigid,
    /// `vehicle.bus.bendy`: two bodies and an articulation.
    BusBendy,
    /// `vehicle.trailer`: box on rear axles with a drawbar.
    Trailer,
    /// `vehicle.construction`: tracks, house, cabin, arm and bucket.
    ConstructionVehicle,
    /// `human.pedestrian.*`.
    Pedestrian(PedestrianKind),
    /// `vehicle.motorcycle`, with or without rider.
    Motorcycle {
        /// Whether a rider sits on it.
        rider: bool,
    },
    /// `vehicle.bicycle`, with or without rider.
    Bicycle {
        /// Whether a rider sits on it.
        rider: bool,
    },
    /// `movable_object.trafficcone`.
    TrafficCone,
    /// `movable_object.barrier` (long side along the box width).
    Barrier,
    /// `static_object.bicycle_rack` (not a detection class; used by the eval's bicycle filter).
    BicycleRack,
}

impl ObjectKind {
    /// The nuScenes category name.
    pub fn category(self) -> &'static str {
        match self {
            ObjectKind::Car => "vehicle.car",
            ObjectKind::Truck => "vehicle.truck",
            ObjectKind::BusRigid => "vehicle.bus.rigid",
            ObjectKind::BusBendy => "vehicle.bus.bendy",
            ObjectKind::Trailer => "vehicle.trailer",
            ObjectKind::ConstructionVehicle => "vehicle.construction",
            ObjectKind::Pedestrian(PedestrianKind::Adult) => "human.pedestrian.adult",
            ObjectKind::Pedestrian(PedestrianKind::Child) => "human.pedestrian.child",
            ObjectKind::Pedestrian(PedestrianKind::ConstructionWorker) => {
                "human.pedestrian.construction_worker"
            }
            ObjectKind::Pedestrian(PedestrianKind::PoliceOfficer) => "human.pedestrian.police_officer",
            ObjectKind::Motorcycle { .. } => "vehicle.motorcycle",
            ObjectKind::Bicycle { .. } => "vehicle.bicycle",
            ObjectKind::TrafficCone => "movable_object.trafficcone",
            ObjectKind::Barrier => "movable_object.barrier",
            ObjectKind::BicycleRack => "static_object.bicycle_rack",
        }
    }

    /// Whether the kind is a vehicle (attributes `vehicle.*`).
    pub fn is_vehicle(self) -> bool {
        matches!(
            self,
            ObjectKind::Car
                | ObjectKind::Truck
                | ObjectKind::BusRigid
                | ObjectKind::BusBendy
                | ObjectKind::Trailer
                | ObjectKind::ConstructionVehicle
        )
    }
}

/// A built model: shape size `[w, l, h]` and parts in the object frame (before [`LIFT_M`]).
#[derive(Debug, Clone)]
pub struct Model {
    /// Shape extent `[w, l, h]` (m); the annotated box adds [`BOX_MARGIN_M`] per side.
    pub shape_wlh_m: [f32; 3],
    /// Primitives.
    pub parts: Vec<Part>,
}

impl Model {
    /// The annotated box size `[w, l, h]`.
    pub fn box_wlh_m(&self) -> [f32; 3] {
        self.shape_wlh_m.map(|s| s + 2.0 * BOX_MARGIN_M)
    }

    /// Height of the annotated box centre above the ground.
    pub fn box_center_z_m(&self) -> f32 {
        LIFT_M + 0.5 * self.shape_wlh_m[2]
    }
}

/// Near-infrared reflectivity of car paint of colour `albedo` ([`CarPaint`]): with `ByColour` black paint
/// returns little (0.05), white a lot (0.36); the palette's mean stays near the uniform 0.18.
fn paint_reflectivity(paint: CarPaint, albedo: [f32; 3]) -> f32 {
    match paint {
        CarPaint::Uniform => 0.18,
        CarPaint::ByColour => 0.02 + 0.4 * (albedo[0] + albedo[1] + albedo[2]) / 3.0,
    }
}

const CAR_PAINT: [[f32; 3]; 8] = [
    [0.85, 0.85, 0.85],
    [0.08, 0.08, 0.09],
    [0.55, 0.56, 0.58],
    [0.6, 0.08, 0.07],
    [0.1, 0.2, 0.5],
    [0.35, 0.35, 0.37],
    [0.75, 0.7, 0.55],
    [0.15, 0.35, 0.2],
];
const CLOTHES: [[f32; 3]; 6] = [
    [0.1, 0.1, 0.12],
    [0.2, 0.25, 0.45],
    [0.5, 0.1, 0.1],
    [0.4, 0.4, 0.38],
    [0.1, 0.3, 0.2],
    [0.6, 0.55, 0.4],
];
const GLASS: Material = Material::plain([0.07, 0.09, 0.12], 0.05);
const TYRE: Material = Material::plain([0.04, 0.04, 0.04], 0.03);
const METAL: Material = Material::plain([0.3, 0.3, 0.32], 0.2);
const SKIN: Material = Material::plain([0.72, 0.55, 0.42], 0.1);

fn cuboid(c: [f32; 3], half: [f32; 3], m: Material) -> Part {
    Part {
        pose: Pose::from_translation(Vec3::from(c)),
        shape: SharedShape::cuboid(half[0], half[1], half[2]),
        material: m,
    }
}

fn cuboid_pitched(c: [f32; 3], half: [f32; 3], pitch_rad: f32, m: Material) -> Part {
    Part {
        pose: Pose::from_parts(Vec3::from(c), Rot3::from_rotation_y(pitch_rad)),
        shape: SharedShape::cuboid(half[0], half[1], half[2]),
        material: m,
    }
}

/// A wheel: a cylinder whose axis is the object's y axis (parry cylinders are y-aligned).
fn wheel(x: f32, y: f32, r: f32, half_w: f32) -> Part {
    Part {
        pose: Pose::from_translation(Vec3::new(x, y, r)),
        shape: SharedShape::cylinder(half_w, r),
        material: TYRE,
    }
}

fn capsule(a: [f32; 3], b: [f32; 3], r: f32, m: Material) -> Part {
    Part {
        pose: Pose::IDENTITY,
        shape: SharedShape::capsule(Vec3::from(a), Vec3::from(b), r),
        material: m,
    }
}

fn ball(c: [f32; 3], r: f32, m: Material) -> Part {
    Part {
        pose: Pose::from_translation(Vec3::from(c)),
        shape: SharedShape::ball(r),
        material: m,
    }
}

fn jitter(rng: &mut impl Rng, mean: f32, rel: f32) -> f32 {
    mean * rng.random_range(1.0 - rel..=1.0 + rel)
}

fn pick(rng: &mut impl Rng, colors: &[[f32; 3]]) -> [f32; 3] {
    *colors.choose(rng).unwrap_or(&[0.5, 0.5, 0.5])
}

/// Builds a random model of `kind`, cars painted with the reflectivity law `paint`.
pub fn build(kind: ObjectKind, paint: CarPaint, rng: &mut impl Rng) -> Model {
    match kind {
        ObjectKind::Car => car(paint, rng),
        ObjectKind::Truck => truck(rng),
        ObjectKind::BusRigid => bus(rng, false),
        ObjectKind::BusBendy => bus(rng, true),
        ObjectKind::Trailer => trailer(rng),
        ObjectKind::ConstructionVehicle => construction(rng),
        ObjectKind::Pedestrian(p) => pedestrian(p, rng),
        ObjectKind::Motorcycle { rider } => cycle(rng, rider, Cycle::Motor),
        ObjectKind::Bicycle { rider } => cycle(rng, rider, Cycle::Pedal),
        ObjectKind::TrafficCone => cone(rng),
        ObjectKind::Barrier => barrier(rng),
        ObjectKind::BicycleRack => rack(rng),
    }
}

fn car(paint: CarPaint, rng: &mut impl Rng) -> Model {
    let (w, l, h) = (
        jitter(rng, 1.9, 0.06),
        jitter(rng, 4.55, 0.1),
        jitter(rng, 1.6, 0.12),
    );
    let albedo = pick(rng, &CAR_PAINT);
    let paint = Material::plain(albedo, paint_reflectivity(paint, albedo));
    let r = 0.32;
    let mut parts = vec![
        cuboid(
            [0.0, 0.0, 0.27 + 0.5 * (0.6 * h - 0.27)],
            [0.5 * l, 0.5 * w - 0.02, 0.5 * (0.6 * h - 0.27)],
            paint,
        ),
        cuboid([-0.06 * l, 0.0, 0.8 * h], [0.27 * l, 0.44 * w, 0.2 * h], GLASS),
    ];
    for (x, y) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
        parts.push(wheel(x * (0.5 * l - 0.75), y * (0.5 * w - 0.11), r, 0.1));
    }
    Model {
        shape_wlh_m: [w, l, h],
        parts,
    }
}

fn truck(rng: &mut impl Rng) -> Model {
    let (w, l, h) = (
        jitter(rng, 2.5, 0.05),
        rng.random_range(6.0f32..9.5),
        rng.random_range(2.8f32..3.6),
    );
    let cab = Material::plain(
        pick(rng, &[[0.85, 0.85, 0.85], [0.7, 0.1, 0.08], [0.1, 0.25, 0.55]]),
        0.2,
    );
    let cargo = Material::plain(
        pick(rng, &[[0.9, 0.9, 0.88], [0.8, 0.45, 0.1], [0.45, 0.45, 0.45]]),
        0.25,
    );
    let cab_l = 1.9f32.min(0.3 * l);
    let parts = vec![
        cuboid(
            [0.5 * l - 0.5 * cab_l, 0.0, 0.45 + 0.5 * (0.78 * h - 0.45)],
            [0.5 * cab_l, 0.5 * w, 0.5 * (0.78 * h - 0.45)],
            cab,
        ),
        cuboid(
            [0.5 * l - 0.5 * cab_l + 0.05, 0.0, 0.68 * h],
            [0.5 * cab_l - 0.1, 0.5 * w - 0.03, 0.08 * h],
            GLASS,
        ),
        cuboid(
            [-0.5 * cab_l - 0.1, 0.0, 0.6 * h],
            [0.5 * (l - cab_l - 0.2), 0.5 * w, 0.4 * h],
            cargo,
        ),
        cuboid([0.0, 0.0, 0.75], [0.5 * l - 0.2, 0.35 * w, 0.2], METAL),
        wheel(0.5 * l - 0.9, 0.5 * w - 0.16, 0.5, 0.15),
        wheel(0.5 * l - 0.9, -(0.5 * w - 0.16), 0.5, 0.15),
        wheel(-0.5 * l + 1.2, 0.5 * w - 0.16, 0.5, 0.15),
        wheel(-0.5 * l + 1.2, -(0.5 * w - 0.16), 0.5, 0.15),
    ];
    Model {
        shape_wlh_m: [w, l, h],
        parts,
    }
}

fn bus(rng: &mut impl Rng, bendy: bool) -> Model {
    let w = jitter(rng, 2.55, 0.03);
    let l = if bendy {
        rng.random_range(16.5f32..18.5)
    } else {
        rng.random_range(10.5f32..12.5)
    };
    let h = rng.random_range(3.0f32..3.5);
    let base = pick(
        rng,
        &[
            [0.75, 0.1, 0.1],
            [0.1, 0.3, 0.6],
            [0.9, 0.9, 0.85],
            [0.2, 0.5, 0.25],
        ],
    );
    let zc = 0.32 + 0.5 * (h - 0.32);
    let hz = 0.5 * (h - 0.32);
    let body = Material::plain(base, 0.2).with(Pattern::Band {
        z0: 0.0,
        z1: 0.75 * hz,
        color: [0.06, 0.08, 0.1],
    });
    let mut parts = Vec::new();
    if bendy {
        let seg = 0.5 * (l - 0.8);
        parts.push(cuboid([0.4 + 0.5 * seg, 0.0, zc], [0.5 * seg, 0.5 * w, hz], body));
        parts.push(cuboid(
            [-0.4 - 0.5 * seg, 0.0, zc],
            [0.5 * seg, 0.5 * w, hz],
            body,
        ));
        parts.push(cuboid(
            [0.0, 0.0, zc],
            [0.4, 0.45 * w, 0.95 * hz],
            Material::plain([0.1, 0.1, 0.1], 0.05),
        ));
    } else {
        parts.push(cuboid([0.0, 0.0, zc], [0.5 * l, 0.5 * w, hz], body));
    }
    for x in [0.5 * l - 2.5, -0.5 * l + 3.0] {
        parts.push(wheel(x, 0.5 * w - 0.15, 0.5, 0.14));
        parts.push(wheel(x, -(0.5 * w - 0.15), 0.5, 0.14));
    }
    Model {
        shape_wlh_m: [w, l, h],
        parts,
    }
}

fn trailer(rng: &mut impl Rng) -> Model {
    let (w, l, h) = (
        jitter(rng, 2.5, 0.04),
        rng.random_range(8.0f32..13.0),
        rng.random_range(3.2f32..3.9),
    );
    let body = Material::plain(
        pick(rng, &[[0.8, 0.8, 0.8], [0.55, 0.6, 0.65], [0.6, 0.3, 0.15]]),
        0.25,
    )
    .with(Pattern::Stripes {
        period_m: 1e3,
        color: [0.0; 3],
    });
    let bar = 1.3;
    let box_l = l - bar;
    let parts = vec![
        cuboid(
            [-0.5 * bar, 0.0, 1.15 + 0.5 * (h - 1.15)],
            [0.5 * box_l, 0.5 * w, 0.5 * (h - 1.15)],
            body,
        ),
        cuboid(
            [0.5 * l - 0.5 * bar - 0.05, 0.0, 1.0],
            [0.5 * bar + 0.05, 0.1, 0.08],
            METAL,
        ),
        cuboid([0.5 * l - bar - 1.5, 0.0, 0.6], [0.1, 0.4 * w, 0.55], METAL),
        wheel(-0.5 * l + 1.4, 0.5 * w - 0.16, 0.5, 0.15),
        wheel(-0.5 * l + 1.4, -(0.5 * w - 0.16), 0.5, 0.15),
        wheel(-0.5 * l + 2.5, 0.5 * w - 0.16, 0.5, 0.15),
        wheel(-0.5 * l + 2.5, -(0.5 * w - 0.16), 0.5, 0.15),
    ];
    Model {
        shape_wlh_m: [w, l, h],
        parts,
    }
}

fn construction(rng: &mut impl Rng) -> Model {
    let (w, l, h) = (
        jitter(rng, 2.7, 0.08),
        rng.random_range(5.5f32..7.5),
        rng.random_range(2.9f32..3.6),
    );
    let yellow = Material::plain(pick(rng, &[[0.9, 0.7, 0.05], [0.95, 0.5, 0.05]]), 0.3);
    let track = Material::plain([0.1, 0.1, 0.1], 0.05);
    let house_z1 = 0.55 * h;
    let parts = vec![
        cuboid([-0.15 * l, 0.5 * w - 0.3, 0.45], [0.32 * l, 0.3, 0.45], track),
        cuboid([-0.15 * l, -(0.5 * w - 0.3), 0.45], [0.32 * l, 0.3, 0.45], track),
        cuboid(
            [-0.2 * l, 0.0, 0.5 * (0.9 + house_z1)],
            [0.3 * l, 0.5 * w - 0.05, 0.5 * (house_z1 - 0.9)],
            yellow,
        ),
        cuboid(
            [0.0, 0.25 * w, 0.5 * (house_z1 + h)],
            [0.12 * l, 0.22 * w, 0.5 * (h - house_z1)],
            GLASS,
        ),
        cuboid_pitched(
            [0.22 * l, -0.1 * w, 0.62 * h],
            [0.24 * l, 0.15, 0.14],
            -0.35,
            yellow,
        ),
        cuboid([0.5 * l - 0.45, 0.0, 0.55], [0.45, 0.5 * w - 0.1, 0.5], METAL),
    ];
    Model {
        shape_wlh_m: [w, l, h],
        parts,
    }
}

fn pedestrian(kind: PedestrianKind, rng: &mut impl Rng) -> Model {
    let h = match kind {
        PedestrianKind::Child => rng.random_range(1.0f32..1.35),
        _ => rng.random_range(1.55f32..1.92),
    };
    let w = (jitter(rng, 0.66, 0.1) * h / 1.75).max(0.42);
    let l = (jitter(rng, 0.72, 0.15) * h / 1.75).max(0.42);
    let clothes = match kind {
        PedestrianKind::ConstructionWorker => Material::plain([0.95, 0.55, 0.05], 0.6),
        PedestrianKind::PoliceOfficer => Material::plain([0.08, 0.1, 0.25], 0.3),
        _ => Material::plain(pick(rng, &CLOTHES), 0.15),
    };
    let trousers = Material::plain(pick(rng, &CLOTHES[..3]), 0.12);
    let stride = rng
        .random_range(-0.12f32..0.12)
        .clamp(-0.5 * l + 0.09, 0.5 * l - 0.09);
    let torso_r = (0.5 * w - 0.1).clamp(0.08, 0.18);
    let arm_y = 0.5 * w - 0.05;
    let head_r = 0.11 * h / 1.75;
    let parts = vec![
        capsule([stride, 0.3 * w, 0.08], [0.0, 0.3 * w, 0.48 * h], 0.075, trousers),
        capsule(
            [-stride, -0.3 * w, 0.08],
            [0.0, -0.3 * w, 0.48 * h],
            0.075,
            trousers,
        ),
        capsule([0.0, 0.0, 0.55 * h], [0.0, 0.0, 0.8 * h], torso_r, clothes),
        capsule([0.0, arm_y, 0.45 * h], [0.0, arm_y, 0.8 * h], 0.045, clothes),
        capsule([0.0, -arm_y, 0.45 * h], [0.0, -arm_y, 0.8 * h], 0.045, clothes),
        ball([0.0, 0.0, h - head_r], head_r, SKIN),
    ];
    Model {
        shape_wlh_m: [w, l, h],
        parts,
    }
}

/// Which two-wheeler [`cycle`] builds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cycle {
    /// A motorcycle.
    Motor,
    /// A bicycle.
    Pedal,
}

fn cycle(rng: &mut impl Rng, rider: bool, kind: Cycle) -> Model {
    let motor = kind == Cycle::Motor;
    let (w, l, r, tyre_hw) = if motor {
        (jitter(rng, 0.8, 0.1), jitter(rng, 2.1, 0.08), 0.31, 0.06)
    } else {
        (jitter(rng, 0.6, 0.1), jitter(rng, 1.75, 0.06), 0.34, 0.02)
    };
    let bike_h = if motor { 1.1 } else { 1.0 };
    let h = if rider {
        bike_h + rng.random_range(0.35f32..0.5)
    } else {
        bike_h
    };
    let frame = Material::plain(
        pick(
            rng,
            &[
                [0.7, 0.05, 0.05],
                [0.1, 0.1, 0.1],
                [0.2, 0.3, 0.7],
                [0.8, 0.8, 0.8],
            ],
        ),
        0.3,
    );
    let wx = 0.5 * l - r;
    let mut parts = vec![
        Part {
            pose: Pose::from_translation(Vec3::new(wx, 0.0, r)),
            shape: SharedShape::cylinder(tyre_hw, r),
            material: TYRE,
        },
        Part {
            pose: Pose::from_translation(Vec3::new(-wx, 0.0, r)),
            shape: SharedShape::cylinder(tyre_hw, r),
            material: TYRE,
        },
        cuboid_pitched(
            [0.0, 0.0, r + 0.25],
            [
                0.45 * wx + 0.1,
                if motor { 0.18 } else { 0.025 },
                if motor { 0.22 } else { 0.03 },
            ],
            0.2,
            frame,
        ),
        cuboid(
            [wx - 0.1, 0.0, bike_h - 0.03],
            [0.03, 0.5 * w - 0.01, 0.025],
            METAL,
        ),
        cuboid_pitched(
            [wx - 0.05, 0.0, 0.5 * (r + bike_h)],
            [0.03, 0.03, 0.5 * (bike_h - r)],
            -0.25,
            METAL,
        ),
    ];
    if rider {
        let clothes = Material::plain(pick(rng, &CLOTHES), 0.15);
        let seat_z = bike_h - 0.15;
        parts.push(capsule(
            [-0.15, 0.0, seat_z],
            [0.05, 0.0, h - 0.32],
            0.16,
            clothes,
        ));
        parts.push(ball(
            [0.1, 0.0, h - 0.13],
            0.12,
            if motor {
                Material::plain([0.1, 0.1, 0.1], 0.2)
            } else {
                SKIN
            },
        ));
        parts.push(capsule(
            [-0.1, 0.14, seat_z],
            [0.05, 0.14, r + 0.1],
            0.06,
            clothes,
        ));
        parts.push(capsule(
            [-0.1, -0.14, seat_z],
            [0.05, -0.14, r + 0.1],
            0.06,
            clothes,
        ));
    }
    Model {
        shape_wlh_m: [w, l, h],
        parts,
    }
}

fn cone(rng: &mut impl Rng) -> Model {
    let h = rng.random_range(0.7f32..1.0);
    let wl = 0.4;
    let orange = Material::plain([0.95, 0.35, 0.05], 0.55);
    let hh = 0.5 * (h - 0.04);
    let parts = vec![
        cuboid(
            [0.0, 0.0, 0.02],
            [0.5 * wl, 0.5 * wl, 0.02],
            Material::plain([0.1, 0.1, 0.1], 0.05),
        ),
        Part {
            // parry cones point along +y; rotate +y onto +z.
            pose: Pose::from_parts(
                Vec3::new(0.0, 0.0, 0.04 + hh),
                Rot3::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ),
            shape: SharedShape::cone(hh, 0.16),
            material: orange.with(Pattern::Band {
                z0: 0.1 * hh,
                z1: 0.45 * hh,
                color: [0.95, 0.95, 0.95],
            }),
        },
    ];
    Model {
        shape_wlh_m: [wl, wl, h],
        parts,
    }
}

fn barrier(rng: &mut impl Rng) -> Model {
    let (w, h) = (rng.random_range(1.8f32..2.8), rng.random_range(0.85f32..1.1));
    if rng.random::<bool>() {
        // Concrete jersey barrier.
        let l = 0.6;
        let concrete = Material::plain([0.62, 0.6, 0.56], 0.15);
        let parts = vec![
            cuboid([0.0, 0.0, 0.2], [0.5 * l, 0.5 * w, 0.2], concrete),
            cuboid(
                [0.0, 0.0, 0.4 + 0.5 * (h - 0.4)],
                [0.16, 0.5 * w, 0.5 * (h - 0.4)],
                concrete,
            ),
        ];
        Model {
            shape_wlh_m: [w, l, h],
            parts,
        }
    } else {
        // Plastic or steel fence barrier with red/white stripes on two feet.
        let l = 0.45;
        let stripes = Material::plain([0.9, 0.9, 0.9], 0.5).with(Pattern::Stripes {
            period_m: 0.35,
            color: [0.8, 0.1, 0.1],
        });
        let parts = vec![
            cuboid(
                [0.0, 0.0, 0.5 * h + 0.15],
                [0.04, 0.5 * w, 0.5 * h - 0.15],
                stripes,
            ),
            cuboid([0.0, 0.5 * w - 0.1, 0.05], [0.5 * l, 0.08, 0.05], METAL),
            cuboid([0.0, -(0.5 * w - 0.1), 0.05], [0.5 * l, 0.08, 0.05], METAL),
        ];
        Model {
            shape_wlh_m: [w, l, h],
            parts,
        }
    }
}

/// Rack length along its box x; bicycles park across it, so its width covers a bicycle's length.
fn rack(rng: &mut impl Rng) -> Model {
    let (w, l, h) = (1.9, rng.random_range(3.0f32..5.0), 0.9);
    let steel = Material::plain([0.6, 0.62, 0.65], 0.4);
    let n = (l / 0.9).floor().max(2.0) as usize;
    let mut parts = vec![cuboid([0.0, 0.0, 0.45], [0.5 * l, 0.025, 0.025], steel)];
    for k in 0..n {
        let x = -0.5 * l + 0.05 + (k as f32) * (l - 0.1) / (n as f32 - 1.0);
        parts.push(cuboid([x, 0.0, 0.5 * h], [0.025, 0.35, 0.5 * h], steel));
    }
    Model {
        shape_wlh_m: [w, l, h],
        parts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn dark_paint_reflects_less_and_the_palette_mean_stays_near_uniform_paint() {
        let black = paint_reflectivity(CarPaint::ByColour, [0.08, 0.08, 0.09]);
        let white = paint_reflectivity(CarPaint::ByColour, [0.85, 0.85, 0.85]);
        assert!(black < 0.06 && white > 0.3, "{black} {white}");
        let mean = CAR_PAINT
            .iter()
            .map(|&a| paint_reflectivity(CarPaint::ByColour, a))
            .sum::<f32>()
            / CAR_PAINT.len() as f32;
        assert!((mean - 0.18).abs() < 0.02, "{mean}");
        for a in CAR_PAINT {
            assert_eq!(paint_reflectivity(CarPaint::Uniform, a), 0.18);
        }
    }

    const ALL: [ObjectKind; 17] = [
        ObjectKind::Car,
        ObjectKind::Truck,
        ObjectKind::BusRigid,
        ObjectKind::BusBendy,
        ObjectKind::Trailer,
        ObjectKind::ConstructionVehicle,
        ObjectKind::Pedestrian(PedestrianKind::Adult),
        ObjectKind::Pedestrian(PedestrianKind::Child),
        ObjectKind::Pedestrian(PedestrianKind::ConstructionWorker),
        ObjectKind::Pedestrian(PedestrianKind::PoliceOfficer),
        ObjectKind::Motorcycle { rider: true },
        ObjectKind::Motorcycle { rider: false },
        ObjectKind::Bicycle { rider: true },
        ObjectKind::Bicycle { rider: false },
        ObjectKind::TrafficCone,
        ObjectKind::Barrier,
        ObjectKind::BicycleRack,
    ];

    #[test]
    fn every_part_fits_inside_the_shape_extent() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..20 {
            for kind in ALL {
                let m = build(kind, CarPaint::Uniform, &mut rng);
                let [w, l, h] = m.shape_wlh_m;
                for p in &m.parts {
                    let aabb = p.shape.compute_aabb(&p.pose);
                    let e = 1e-4;
                    let ok = aabb.mins.x >= -0.5 * l - e
                        && aabb.maxs.x <= 0.5 * l + e
                        && aabb.mins.y >= -0.5 * w - e
                        && aabb.maxs.y <= 0.5 * w + e
                        && aabb.mins.z >= -e
                        && aabb.maxs.z <= h + e;
                    assert!(ok, "{kind:?} part {p:?} aabb {aabb:?} outside w,l,h {w},{l},{h}");
                }
            }
        }
    }

    #[test]
    fn sizes_are_class_typical() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let car = build(ObjectKind::Car, CarPaint::Uniform, &mut rng).box_wlh_m();
        let bus = build(ObjectKind::BusRigid, CarPaint::Uniform, &mut rng).box_wlh_m();
        let ped = build(
            ObjectKind::Pedestrian(PedestrianKind::Adult),
            CarPaint::Uniform,
            &mut rng,
        )
        .box_wlh_m();
        let barrier = build(ObjectKind::Barrier, CarPaint::Uniform, &mut rng).box_wlh_m();
        assert!((4.0..5.2).contains(&car[1]) && (1.7..2.1).contains(&car[0]));
        assert!(bus[1] > 10.0 && ped[2] > 1.5 && ped[0] < 0.9);
        assert!(barrier[0] > barrier[1], "a barrier's long side is its width");
        assert_eq!(ObjectKind::BusBendy.category(), "vehicle.bus.bendy");
    }
}
