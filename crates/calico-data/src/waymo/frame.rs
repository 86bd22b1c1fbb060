//! Typed Waymo frames: calibrations, camera images, laser labels and points, decoded from a [`proto::Frame`].

use calico_geometry::Box3d;
use calico_geometry::frames::isometry_from_matrix4;
use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Rotation3, UnitQuaternion};

use super::points::{PointConverter, PointOptions, WaymoPoint};
use super::proto::{self, CameraName, DifficultyLevel, LabelType, LaserName};
use crate::limits::check_translation;
use crate::sample::WaymoClass;

/// calico's class of a Waymo label type (`None` for `TYPE_UNKNOWN`).
pub fn waymo_class(t: LabelType) -> Option<WaymoClass> {
    match t {
        LabelType::Vehicle => Some(WaymoClass::Vehicle),
        LabelType::Pedestrian => Some(WaymoClass::Pedestrian),
        LabelType::Sign => Some(WaymoClass::Sign),
        LabelType::Cyclist => Some(WaymoClass::Cyclist),
        LabelType::Unknown => None,
    }
}

/// The proto enum name of a label type (`TYPE_VEHICLE`, ...), used as the raw category.
pub fn label_type_name(t: LabelType) -> &'static str {
    match t {
        LabelType::Unknown => "TYPE_UNKNOWN",
        LabelType::Vehicle => "TYPE_VEHICLE",
        LabelType::Pedestrian => "TYPE_PEDESTRIAN",
        LabelType::Sign => "TYPE_SIGN",
        LabelType::Cyclist => "TYPE_CYCLIST",
    }
}

/// A 3D laser label in the frame's vehicle frame.
#[derive(Debug, Clone, PartialEq)]
pub struct WaymoLabel {
    /// Track id (unique within the segment).
    pub id: String,
    /// The raw type.
    pub label_type: LabelType,
    /// The calico class (`None` for `TYPE_UNKNOWN`).
    pub class: Option<WaymoClass>,
    /// The box: centre, `[w, l, h]` (Waymo `width` tag 4 is the extent along y, `length` tag 5 along x),
    /// heading as yaw, and `[speed_x, speed_y]` as velocity, all in the vehicle frame.
    pub box_in_vehicle: Box3d,
    /// `[speed_x, speed_y, speed_z]` (m/s).
    pub speed_mps: [f32; 3],
    /// `[accel_x, accel_y, accel_z]` (m/s^2).
    pub accel_mps2: [f32; 3],
    /// The detection difficulty as stored (may be `Unknown`).
    pub detection_difficulty: DifficultyLevel,
    /// The tracking difficulty as stored.
    pub tracking_difficulty: DifficultyLevel,
    /// Lidar points in the box (all lasers).
    pub num_lidar_points_in_box: i32,
    /// TOP lidar points in the box.
    pub num_top_lidar_points_in_box: i32,
}

impl WaymoLabel {
    /// The detection level the metrics tool uses: a stored level as is; `Unknown` becomes `Level2` with at most
    /// 5 points in the box and `Level1` otherwise (`compute_detection_metrics_main.cc`).
    pub fn effective_detection_level(&self) -> DifficultyLevel {
        match self.detection_difficulty {
            DifficultyLevel::Unknown if self.num_lidar_points_in_box <= 5 => DifficultyLevel::Level2,
            DifficultyLevel::Unknown => DifficultyLevel::Level1,
            level => level,
        }
    }

    /// The typed label; a box with a NaN or infinite centre, size or heading (or a size not > 0), or an
    /// infinite speed, is an error naming the label id.
    fn from_proto(l: &proto::Label) -> Result<Self, String> {
        let b = l.r#box.clone().unwrap_or_default();
        let m = l.metadata.clone().unwrap_or_default();
        let speed = [m.speed_x() as f32, m.speed_y() as f32, m.speed_z() as f32];
        let center = Point3::new(b.center_x() as f32, b.center_y() as f32, b.center_z() as f32);
        let size = [b.width() as f32, b.length() as f32, b.height() as f32];
        let box_in_vehicle = Box3d::new(center, size, b.heading() as f32).with_velocity([speed[0], speed[1]]);
        crate::limits::check_box(&box_in_vehicle).map_err(|e| format!("label {:?}: {e}", l.id()))?;
        Ok(WaymoLabel {
            id: l.id().to_string(),
            label_type: l.r#type(),
            class: waymo_class(l.r#type()),
            box_in_vehicle,
            speed_mps: speed,
            accel_mps2: [m.accel_x() as f32, m.accel_y() as f32, m.accel_z() as f32],
            detection_difficulty: l.detection_difficulty_level(),
            tracking_difficulty: l.tracking_difficulty_level(),
            num_lidar_points_in_box: l.num_lidar_points_in_box(),
            num_top_lidar_points_in_box: l.num_top_lidar_points_in_box(),
        })
    }
}

/// `waymo_camera_from_optical`: the rotation from calico's optical camera frame (x right, y down, z forward) to
/// Waymo's camera frame (x forward along the optical axis, y left, z up). Its columns are the optical axes seen in
/// the Waymo frame: optical x (right) = Waymo -y, optical y (down) = Waymo -z, optical z (forward) = Waymo +x.
pub fn waymo_camera_from_optical() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0))
}

/// Calibration of one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct WaymoCameraCalibration {
    /// Which camera.
    pub camera: CameraName,
    /// `[f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3]` as stored (missing values are 0).
    pub intrinsic: [f64; 9],
    /// `vehicle_from_camera` with Waymo's camera axes (x forward, y left, z up), as stored.
    pub vehicle_from_waymo_camera: Isometry3<f64>,
    /// Image width (px).
    pub width_px: u32,
    /// Image height (px).
    pub height_px: u32,
    /// Rolling shutter read-out direction (raw enum value).
    pub rolling_shutter_direction: i32,
}

impl WaymoCameraCalibration {
    /// The pinhole matrix `[[f_u, 0, c_u], [0, f_v, c_v], [0, 0, 1]]` for the optical frame (distortion ignored).
    pub fn intrinsic_matrix(&self) -> Matrix3<f64> {
        let [fu, fv, cu, cv, ..] = self.intrinsic;
        Matrix3::new(fu, 0.0, cu, 0.0, fv, cv, 0.0, 0.0, 1.0)
    }

    /// `vehicle_from_camera` for calico's optical camera frame: `vehicle_from_waymo_camera * waymo_from_optical`.
    pub fn vehicle_from_optical_camera(&self) -> Isometry3<f64> {
        let r = UnitQuaternion::from_rotation_matrix(&waymo_camera_from_optical());
        self.vehicle_from_waymo_camera * Isometry3::from_parts(Default::default(), r)
    }
}

/// Calibration of one laser.
#[derive(Debug, Clone, PartialEq)]
pub struct WaymoLaserCalibration {
    /// Which laser.
    pub laser: LaserName,
    /// Explicit inclinations (rad, bottom beam first) or empty.
    pub beam_inclinations: Vec<f64>,
    /// Lowest inclination (rad) for the uniform case.
    pub beam_inclination_min: f64,
    /// Highest inclination (rad) for the uniform case.
    pub beam_inclination_max: f64,
    /// Laser to vehicle transform.
    pub vehicle_from_laser: Isometry3<f64>,
}

/// One camera image (JPEG bytes, decoded on demand).
#[derive(Debug, Clone, PartialEq)]
pub struct WaymoCameraImage {
    /// Which camera.
    pub camera: CameraName,
    /// The JPEG bytes.
    pub jpeg: Vec<u8>,
    /// `global_from_vehicle` at the image's pose time, if stored.
    pub global_from_vehicle: Option<Isometry3<f64>>,
    /// Pose timestamp (s).
    pub pose_timestamp_s: f64,
}

/// A decoded Waymo frame, everything in the frame's vehicle frame (x forward, y left, z up).
#[derive(Debug, Clone)]
pub struct WaymoFrame {
    /// Segment id.
    pub context_name: String,
    /// Timestamp (µs).
    pub timestamp_micros: i64,
    /// `global_from_vehicle` (`Frame.pose`).
    pub global_from_vehicle: Isometry3<f64>,
    /// Laser calibrations, sorted by laser name.
    pub laser_calibrations: Vec<WaymoLaserCalibration>,
    /// Camera calibrations, sorted by camera name.
    pub camera_calibrations: Vec<WaymoCameraCalibration>,
    /// Camera images, sorted by camera name.
    pub images: Vec<WaymoCameraImage>,
    /// Laser labels in file order.
    pub labels: Vec<WaymoLabel>,
    /// Points (first returns of all lasers, then second returns if selected).
    pub points: Vec<WaymoPoint>,
    /// Range image pixels with a return whose point was dropped because it was not a
    /// [`crate::limits::plausible_point`] (a NaN or infinite range, intensity or pixel pose).
    pub invalid_points_dropped: usize,
}

fn rigid(t: Option<&proto::Transform>, what: &str) -> Result<Isometry3<f64>, String> {
    let t = t.ok_or_else(|| format!("{what} is missing"))?;
    if t.transform.len() != 16 {
        return Err(format!("{what} has {} values, expected 16", t.transform.len()));
    }
    let iso =
        isometry_from_matrix4(&Matrix4::from_row_slice(&t.transform)).map_err(|e| format!("{what}: {e}"))?;
    check_translation(iso.translation.vector.as_slice()).map_err(|e| format!("{what}: {e}"))?;
    Ok(iso)
}

fn camera_calibration(c: &proto::CameraCalibration) -> Result<WaymoCameraCalibration, String> {
    let name = c.name();
    if c.intrinsic.len() < 4 || c.intrinsic.len() > 9 {
        return Err(format!(
            "{name:?} camera has {} intrinsic values, expected 4..=9",
            c.intrinsic.len()
        ));
    }
    if c.intrinsic.iter().any(|v| !v.is_finite()) {
        return Err(format!(
            "{name:?} camera intrinsic {:?} is not finite",
            c.intrinsic
        ));
    }
    let mut intrinsic = [0.0; 9];
    intrinsic[..c.intrinsic.len()].copy_from_slice(&c.intrinsic);
    let size =
        |v: i32, what: &str| u32::try_from(v).map_err(|_| format!("{name:?} camera {what} {v} is negative"));
    Ok(WaymoCameraCalibration {
        camera: name,
        intrinsic,
        vehicle_from_waymo_camera: rigid(c.extrinsic.as_ref(), &format!("{name:?} camera extrinsic"))?,
        width_px: size(c.width(), "width")?,
        height_px: size(c.height(), "height")?,
        rolling_shutter_direction: c.rolling_shutter_direction(),
    })
}

impl WaymoFrame {
    /// Decodes the typed frame and converts its range images with `converter` (whose buffers are reused).
    pub fn from_proto(
        frame: &proto::Frame,
        options: &PointOptions,
        converter: &mut PointConverter,
    ) -> Result<Self, String> {
        let context = frame.context.as_ref().ok_or("frame has no context")?;
        let mut laser_calibrations = context
            .laser_calibrations
            .iter()
            .map(|c| {
                Ok(WaymoLaserCalibration {
                    laser: c.name(),
                    beam_inclinations: c.beam_inclinations.clone(),
                    beam_inclination_min: c.beam_inclination_min(),
                    beam_inclination_max: c.beam_inclination_max(),
                    vehicle_from_laser: rigid(
                        c.extrinsic.as_ref(),
                        &format!("{:?} laser extrinsic", c.name()),
                    )?,
                })
            })
            .collect::<Result<Vec<_>, String>>()?;
        laser_calibrations.sort_by_key(|c| c.laser);
        let mut camera_calibrations = context
            .camera_calibrations
            .iter()
            .map(camera_calibration)
            .collect::<Result<Vec<_>, _>>()?;
        camera_calibrations.sort_by_key(|c| c.camera);
        let mut images = frame
            .images
            .iter()
            .map(|im| {
                let pose = match im.pose.as_ref() {
                    Some(p) => Some(rigid(Some(p), &format!("{:?} image pose", im.name()))?),
                    None => None,
                };
                Ok(WaymoCameraImage {
                    camera: im.name(),
                    jpeg: im.image.clone().unwrap_or_default(),
                    global_from_vehicle: pose,
                    pose_timestamp_s: im.pose_timestamp(),
                })
            })
            .collect::<Result<Vec<_>, String>>()?;
        images.sort_by_key(|im| im.camera);
        let mut points = Vec::new();
        converter.convert(frame, options, &mut points)?;
        Ok(WaymoFrame {
            context_name: context.name().to_string(),
            timestamp_micros: frame.timestamp_micros(),
            global_from_vehicle: rigid(frame.pose.as_ref(), "frame pose")?,
            laser_calibrations,
            camera_calibrations,
            images,
            labels: frame
                .laser_labels
                .iter()
                .map(WaymoLabel::from_proto)
                .collect::<Result<_, String>>()?,
            points,
            invalid_points_dropped: converter.invalid_dropped(),
        })
    }

    /// Number of labels per class (`TYPE_UNKNOWN` not counted): vehicle, pedestrian, sign, cyclist.
    pub fn label_counts(&self) -> [usize; 4] {
        let mut n = [0; 4];
        for l in &self.labels {
            if let Some(c) = l.class {
                n[c as usize] += 1;
            }
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn optical_axes_map_to_waymo_axes() {
        let r = waymo_camera_from_optical();
        assert_eq!(r * Vector3::z(), Vector3::x()); // forward
        assert_eq!(r * Vector3::x(), -Vector3::y()); // right = -left
        assert_eq!(r * Vector3::y(), -Vector3::z()); // down = -up
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn unknown_difficulty_follows_the_metrics_tool() {
        let mut l = WaymoLabel::from_proto(&proto::Label {
            num_lidar_points_in_box: Some(5),
            r#box: Some(proto::LabelBox {
                width: Some(1.0),
                length: Some(2.0),
                height: Some(1.5),
                ..Default::default()
            }),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(l.effective_detection_level(), DifficultyLevel::Level2);
        l.num_lidar_points_in_box = 6;
        assert_eq!(l.effective_detection_level(), DifficultyLevel::Level1);
        l.detection_difficulty = DifficultyLevel::Level2;
        assert_eq!(l.effective_detection_level(), DifficultyLevel::Level2);
    }
}
