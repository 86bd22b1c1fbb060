//! The Waymo sensor rig of the synthetic world: five lasers whose rays go through the range-image pixel centres
//! of the official conversion, and five cameras with Waymo calibrations.
//!
//! A laser pixel `(row, col)` has the inclination of its row (explicit list, or uniform between min and max as
//! `compute_inclination`, reversed so row 0 is the highest beam) and the azimuth
//! `((W - col - 0.5) / W * 2 - 1) * pi - atan2(E[1,0], E[0,0])` in the laser frame. Casting exactly those rays
//! makes the points the reader computes from the range image the points the simulator hit.

use calico_data::waymo::proto::{self, CameraName, LaserName};
use calico_data::waymo::{transform_from_matrix, waymo_camera_from_optical};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::Vec3;

use crate::camera::{CameraModel, CameraSpec};
use crate::config::LidarConfig;
use crate::lidar::LidarModel;
use crate::scene_gen::{LIDAR_ROTATION_WXYZ, LIDAR_TRANSLATION_M};

/// Rows of each short-range laser's range image (the real ones have 200).
pub const SHORT_RANGE_ROWS: usize = 16;
/// Columns of each short-range laser's range image (the real ones have 600).
pub const SHORT_RANGE_COLS: usize = 96;
/// Maximum range of the short-range lasers (m).
pub const SHORT_RANGE_MAX_M: f32 = 20.0;

/// How the rows of a laser are inclined.
#[derive(Debug, Clone, PartialEq)]
pub enum Inclinations {
    /// Explicit `beam_inclinations` (rad), bottom beam first (the TOP laser).
    Explicit(Vec<f64>),
    /// Uniform between `min` and `max` (rad), `beam_inclinations` left empty (the short-range lasers).
    Uniform {
        /// Lowest inclination.
        min_rad: f64,
        /// Highest inclination.
        max_rad: f64,
    },
}

/// One laser of the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct LaserSpec {
    /// Which laser.
    pub name: LaserName,
    /// Laser to vehicle (ego) transform.
    pub vehicle_from_laser: Isometry3<f64>,
    /// Range image rows.
    pub rows: usize,
    /// Range image columns.
    pub cols: usize,
    /// Row inclinations.
    pub inclinations: Inclinations,
    /// Maximum range (m).
    pub max_range_m: f32,
    /// Only columns whose laser-frame azimuth is within this of the laser's +x axis fire (rad; pi: all).
    pub half_fov_rad: f64,
}

fn mount(t: [f64; 3], yaw_deg: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians()),
    )
}

/// The five lasers: TOP is the simulator's HDL-32E-like LiDAR on the nuScenes mounting (explicit
/// inclinations, `azimuth_steps` columns), FRONT / SIDE_LEFT / SIDE_RIGHT / REAR are short-range lasers at
/// roughly the real mounting positions with uniform inclinations from -90 deg to +30 deg and a 180 deg
/// azimuth field of view.
pub fn laser_rig(lidar: &LidarConfig) -> Vec<LaserSpec> {
    let [lo, hi] = lidar.elevation_deg;
    let beams = lidar.beams;
    // The same f32 elevations the nuScenes LiDAR model uses.
    let elevations: Vec<f64> = (0..beams)
        .map(|r| f64::from((lo + (hi - lo) * r as f32 / (beams - 1).max(1) as f32).to_radians()))
        .collect();
    let q = LIDAR_ROTATION_WXYZ;
    let top = Isometry3::from_parts(
        Translation3::from(Vector3::from(LIDAR_TRANSLATION_M)),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3])),
    );
    let short = |name, t, yaw_deg| LaserSpec {
        name,
        vehicle_from_laser: mount(t, yaw_deg),
        rows: SHORT_RANGE_ROWS,
        cols: SHORT_RANGE_COLS,
        inclinations: Inclinations::Uniform {
            min_rad: -std::f64::consts::FRAC_PI_2,
            max_rad: std::f64::consts::FRAC_PI_6,
        },
        max_range_m: SHORT_RANGE_MAX_M,
        half_fov_rad: std::f64::consts::FRAC_PI_2,
    };
    vec![
        LaserSpec {
            name: LaserName::Top,
            vehicle_from_laser: top,
            rows: beams,
            cols: lidar.azimuth_steps,
            inclinations: Inclinations::Explicit(elevations),
            max_range_m: lidar.max_range_m,
            half_fov_rad: std::f64::consts::PI,
        },
        short(LaserName::Front, [4.07, 0.0, 0.69], 0.0),
        short(LaserName::SideLeft, [3.25, 1.03, 0.98], 90.0),
        short(LaserName::SideRight, [3.25, -1.03, 0.98], -90.0),
        short(LaserName::Rear, [-1.15, 0.0, 0.47], 180.0),
    ]
}

impl LaserSpec {
    /// Row inclinations (rad), row 0 the highest, as the reader computes them.
    pub fn row_inclinations(&self) -> Vec<f64> {
        let mut inc: Vec<f64> = match &self.inclinations {
            Inclinations::Explicit(v) => v.clone(),
            Inclinations::Uniform { min_rad, max_rad } => (0..self.rows)
                .map(|i| min_rad + (i as f64 + 0.5) / self.rows as f64 * (max_rad - min_rad))
                .collect(),
        };
        inc.reverse();
        inc
    }

    /// `atan2(E[1,0], E[0,0])` of the extrinsic.
    pub fn azimuth_correction(&self) -> f64 {
        let m = self.vehicle_from_laser.to_homogeneous();
        m[(1, 0)].atan2(m[(0, 0)])
    }

    /// Laser-frame azimuth of column `col` (rad).
    pub fn column_azimuth(&self, col: usize) -> f64 {
        let w = self.cols as f64;
        ((w - col as f64 - 0.5) / w * 2.0 - 1.0) * std::f64::consts::PI - self.azimuth_correction()
    }

    /// The column whose azimuth is nearest to `azimuth_rad` (laser frame).
    pub fn column_of(&self, azimuth_rad: f64) -> usize {
        let w = self.cols as f64;
        let j = w - 0.5 - w * ((azimuth_rad + self.azimuth_correction()) / std::f64::consts::PI + 1.0) / 2.0;
        (j.round() as i64).rem_euclid(self.cols as i64) as usize
    }

    /// The ray caster of this laser: one firing per column in the field of view, one ray per row (so a point's
    /// ring index is its row), in the laser frame.
    pub fn model(&self, range_noise_m: f32) -> LidarModel {
        let inc = self.row_inclinations();
        let mut dirs = Vec::with_capacity(self.rows * self.cols);
        for col in 0..self.cols {
            let az = self.column_azimuth(col);
            let wrapped =
                (az + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            if wrapped.abs() > self.half_fov_rad {
                continue;
            }
            for &i in &inc {
                dirs.push(Vec3::new(
                    (az.cos() * i.cos()) as f32,
                    (az.sin() * i.cos()) as f32,
                    i.sin() as f32,
                ));
            }
        }
        LidarModel::from_directions(dirs, self.rows, self.max_range_m, range_noise_m)
    }

    /// The `LaserCalibration` proto.
    pub fn calibration(&self) -> proto::LaserCalibration {
        let (explicit, min, max) = match &self.inclinations {
            Inclinations::Explicit(v) => (
                v.clone(),
                v.first().copied().unwrap_or(0.0),
                v.last().copied().unwrap_or(0.0),
            ),
            Inclinations::Uniform { min_rad, max_rad } => (Vec::new(), *min_rad, *max_rad),
        };
        proto::LaserCalibration {
            name: Some(self.name as i32),
            beam_inclinations: explicit,
            beam_inclination_min: Some(min),
            beam_inclination_max: Some(max),
            extrinsic: Some(transform_from_matrix(&self.vehicle_from_laser.to_homogeneous())),
        }
    }
}

/// One Waymo camera at full resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WaymoCameraSpec {
    /// Which camera.
    pub name: CameraName,
    /// Channel name (`FRONT`, ...).
    pub channel: &'static str,
    /// Position in the vehicle frame (m).
    pub translation_m: [f64; 3],
    /// Viewing direction about the vehicle z axis (deg, + = left).
    pub yaw_deg: f64,
    /// Focal length at full resolution (px).
    pub focal_px: f64,
    /// Full-resolution width and height (px).
    pub size_px: [u32; 2],
}

/// The five v1 cameras, with roughly the real positions, focal lengths and sizes (1920 x 1280 front,
/// 1920 x 886 sides), pitch and roll zero, principal point at the image centre, no distortion.
pub const WAYMO_CAMERAS: [WaymoCameraSpec; 5] = [
    WaymoCameraSpec {
        name: CameraName::Front,
        channel: "FRONT",
        translation_m: [1.54, -0.02, 2.12],
        yaw_deg: 0.0,
        focal_px: 2055.0,
        size_px: [1920, 1280],
    },
    WaymoCameraSpec {
        name: CameraName::FrontLeft,
        channel: "FRONT_LEFT",
        translation_m: [1.50, 0.09, 2.12],
        yaw_deg: 45.0,
        focal_px: 2055.0,
        size_px: [1920, 1280],
    },
    WaymoCameraSpec {
        name: CameraName::FrontRight,
        channel: "FRONT_RIGHT",
        translation_m: [1.50, -0.10, 2.11],
        yaw_deg: -45.0,
        focal_px: 2055.0,
        size_px: [1920, 1280],
    },
    WaymoCameraSpec {
        name: CameraName::SideLeft,
        channel: "SIDE_LEFT",
        translation_m: [1.43, 0.10, 2.11],
        yaw_deg: 90.0,
        focal_px: 2045.0,
        size_px: [1920, 886],
    },
    WaymoCameraSpec {
        name: CameraName::SideRight,
        channel: "SIDE_RIGHT",
        translation_m: [1.43, -0.12, 2.11],
        yaw_deg: -90.0,
        focal_px: 2045.0,
        size_px: [1920, 886],
    },
];

/// A renderable camera (calico's optical frame: x right, y down, z forward) at `image_scale` of the full size.
pub fn camera_model(spec: &WaymoCameraSpec, image_scale: f32) -> CameraModel {
    let s = f64::from(image_scale);
    let width = ((f64::from(spec.size_px[0]) * s).round() as u32).max(1);
    let height = ((f64::from(spec.size_px[1]) * s).round() as u32).max(1);
    let sx = f64::from(width) / f64::from(spec.size_px[0]);
    let sy = f64::from(height) / f64::from(spec.size_px[1]);
    let principal = [0.5 * f64::from(spec.size_px[0]), 0.5 * f64::from(spec.size_px[1])];
    let intrinsic = Matrix3::new(
        spec.focal_px * sx,
        0.0,
        principal[0] * sx,
        0.0,
        spec.focal_px * sy,
        principal[1] * sy,
        0.0,
        0.0,
        1.0,
    );
    // Columns: the optical x (right), y (down) and z (forward) axes in the vehicle frame of a forward camera.
    let base = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), spec.yaw_deg.to_radians());
    let rot = UnitQuaternion::from_rotation_matrix(&(yaw * Rotation3::from_matrix_unchecked(base)));
    let t = spec.translation_m;
    CameraModel {
        spec: CameraSpec {
            channel: spec.channel,
            translation_m: t,
            yaw_deg: spec.yaw_deg,
            focal_px: spec.focal_px,
            principal_px: principal,
        },
        width,
        height,
        intrinsic,
        ego_from_camera: Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), rot),
    }
}

/// The `CameraCalibration` proto of a camera: intrinsics `[f_u, f_v, c_u, c_v, 0, 0, 0, 0, 0]` and the
/// extrinsic in Waymo's camera axes (`vehicle_from_optical * optical_from_waymo_camera`), global shutter.
pub fn camera_calibration(name: CameraName, cam: &CameraModel) -> proto::CameraCalibration {
    let k = cam.intrinsic;
    let optical_from_waymo = UnitQuaternion::from_rotation_matrix(&waymo_camera_from_optical().inverse());
    let vehicle_from_waymo =
        cam.ego_from_camera * Isometry3::from_parts(Default::default(), optical_from_waymo);
    proto::CameraCalibration {
        name: Some(name as i32),
        intrinsic: vec![
            k[(0, 0)],
            k[(1, 1)],
            k[(0, 2)],
            k[(1, 2)],
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        extrinsic: Some(transform_from_matrix(&vehicle_from_waymo.to_homogeneous())),
        width: Some(cam.width as i32),
        height: Some(cam.height as i32),
        // `CameraCalibration.RollingShutterReadOutDirection.GLOBAL_SHUTTER`: the renderer has no shutter.
        rolling_shutter_direction: Some(5),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_round_trip_and_cover_the_circle() {
        for spec in laser_rig(&LidarConfig::hdl32e()) {
            for col in 0..spec.cols {
                assert_eq!(spec.column_of(spec.column_azimuth(col)), col, "{:?}", spec.name);
                assert_eq!(
                    spec.column_of(
                        spec.column_azimuth(col)
                            + 0.3 * std::f64::consts::TAU / spec.cols as f64
                            + std::f64::consts::TAU
                    ),
                    col
                );
            }
            assert_eq!(spec.row_inclinations().len(), spec.rows);
            let inc = spec.row_inclinations();
            assert!(inc.windows(2).all(|w| w[0] > w[1]), "row 0 is the highest beam");
        }
    }

    #[test]
    fn short_range_lasers_fire_over_half_a_turn_and_top_all_round() {
        let rig = laser_rig(&LidarConfig::hdl32e());
        assert_eq!(rig[0].model(0.0).rays(), 32 * 1084);
        for s in &rig[1..] {
            assert_eq!(s.model(0.0).rays(), SHORT_RANGE_ROWS * SHORT_RANGE_COLS / 2);
        }
    }
}
