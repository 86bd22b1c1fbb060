//! Laser labels of the synthetic world in Waymo's classes, with point counts and difficulty levels.

use calico_data::waymo::proto::{self, DifficultyLevel, LabelType};
use calico_geometry::Box3d;
use nalgebra::{Isometry3, Point3};

use crate::annotate::BoxAt;
use crate::objects::ObjectKind;

/// Waymo's type of a simulated object: every vehicle class and motorcycles are `TYPE_VEHICLE`, pedestrians
/// `TYPE_PEDESTRIAN`, ridden bicycles `TYPE_CYCLIST`; riderless bicycles, cones, barriers and bicycle racks are
/// not labelled (Waymo labels no such objects). The simulator has no traffic signs, so `TYPE_SIGN` never occurs.
pub fn waymo_type(kind: ObjectKind) -> Option<LabelType> {
    match kind {
        k if k.is_vehicle() => Some(LabelType::Vehicle),
        ObjectKind::Motorcycle { .. } => Some(LabelType::Vehicle),
        ObjectKind::Pedestrian(_) => Some(LabelType::Pedestrian),
        ObjectKind::Bicycle { rider: true } => Some(LabelType::Cyclist),
        _ => None,
    }
}

/// One written laser label, as the simulator knows it.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthLabel {
    /// Track id (stable over the frames of a segment).
    pub id: String,
    /// The type.
    pub label_type: LabelType,
    /// The box in the frame's vehicle frame (`[w, l, h]`, heading, velocity in the vehicle axes).
    pub box_in_vehicle: Box3d,
    /// Written points (all lasers, both returns) inside the box.
    pub num_lidar_points_in_box: i32,
    /// Written TOP points inside the box.
    pub num_top_lidar_points_in_box: i32,
    /// `LEVEL_2` with at most 5 points, `LEVEL_1` otherwise (the automatic part of Waymo's rule).
    pub difficulty: DifficultyLevel,
}

/// The box of a label in the vehicle frame, computed in f64 from the global box.
pub fn vehicle_box(b: &BoxAt, vehicle_from_global: &Isometry3<f64>) -> Box3d {
    let c = vehicle_from_global * Point3::from(b.center_m);
    let yaw_ego = vehicle_from_global.rotation.euler_angles().2;
    let yaw =
        (b.yaw_rad + yaw_ego + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    let v = vehicle_from_global.rotation * nalgebra::Vector3::new(b.velocity_mps[0], b.velocity_mps[1], 0.0);
    Box3d::new(
        Point3::new(c.x as f32, c.y as f32, c.z as f32),
        b.size_wlh_m.map(|s| s as f32),
        yaw as f32,
    )
    .with_velocity([v.x as f32, v.y as f32])
}

/// Counts the points in a box (inclusive faces, calico-geometry's test).
pub fn count_in_box(b: &Box3d, points: impl Iterator<Item = [f32; 3]>) -> i32 {
    points
        .filter(|p| b.contains(&Point3::new(p[0], p[1], p[2])))
        .count() as i32
}

/// The difficulty level from the point count.
pub fn difficulty(points: i32) -> DifficultyLevel {
    if points <= 5 {
        DifficultyLevel::Level2
    } else {
        DifficultyLevel::Level1
    }
}

/// The `Label` proto.
pub fn label_proto(l: &TruthLabel) -> proto::Label {
    let b = &l.box_in_vehicle;
    proto::Label {
        r#box: Some(proto::LabelBox {
            center_x: Some(f64::from(b.center.x)),
            center_y: Some(f64::from(b.center.y)),
            center_z: Some(f64::from(b.center.z)),
            width: Some(f64::from(b.size_wlh_m[0])),
            length: Some(f64::from(b.size_wlh_m[1])),
            height: Some(f64::from(b.size_wlh_m[2])),
            heading: Some(f64::from(b.yaw_rad)),
        }),
        metadata: Some(proto::LabelMetadata {
            speed_x: Some(f64::from(b.velocity_mps[0])),
            speed_y: Some(f64::from(b.velocity_mps[1])),
            speed_z: Some(0.0),
            accel_x: Some(0.0),
            accel_y: Some(0.0),
            accel_z: Some(0.0),
        }),
        r#type: Some(l.label_type as i32),
        id: Some(l.id.clone()),
        detection_difficulty_level: Some(l.difficulty as i32),
        tracking_difficulty_level: Some(l.difficulty as i32),
        num_lidar_points_in_box: Some(l.num_lidar_points_in_box),
        num_top_lidar_points_in_box: Some(l.num_top_lidar_points_in_box),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::PedestrianKind;

    #[test]
    fn classes_and_levels() {
        assert_eq!(waymo_type(ObjectKind::BusBendy), Some(LabelType::Vehicle));
        assert_eq!(
            waymo_type(ObjectKind::Motorcycle { rider: false }),
            Some(LabelType::Vehicle)
        );
        assert_eq!(
            waymo_type(ObjectKind::Bicycle { rider: true }),
            Some(LabelType::Cyclist)
        );
        assert_eq!(waymo_type(ObjectKind::Bicycle { rider: false }), None);
        assert_eq!(waymo_type(ObjectKind::TrafficCone), None);
        assert_eq!(
            waymo_type(ObjectKind::Pedestrian(PedestrianKind::Adult)),
            Some(LabelType::Pedestrian)
        );
        assert_eq!(difficulty(5), DifficultyLevel::Level2);
        assert_eq!(difficulty(6), DifficultyLevel::Level1);
    }

    #[test]
    fn vehicle_box_rotates_centre_heading_and_velocity() {
        let b = BoxAt {
            center_m: [110.0, 50.0, 1.0],
            size_wlh_m: [2.0, 4.0, 1.5],
            yaw_rad: 0.5,
            velocity_mps: [3.0, 0.0],
        };
        // Ego at (100, 50) heading +90 deg (facing global +y): the box 10 m along global +x is on its right.
        let global_from_vehicle = Isometry3::new(
            nalgebra::Vector3::new(100.0, 50.0, 0.0),
            nalgebra::Vector3::z() * std::f64::consts::FRAC_PI_2,
        );
        let v = vehicle_box(&b, &global_from_vehicle.inverse());
        assert!((v.center.x - 0.0).abs() < 1e-5 && (v.center.y + 10.0).abs() < 1e-5);
        assert!((f64::from(v.yaw_rad) - (0.5 - std::f64::consts::FRAC_PI_2)).abs() < 1e-6);
        assert!(v.velocity_mps[0].abs() < 1e-6 && (v.velocity_mps[1] + 3.0).abs() < 1e-6);
    }
}
