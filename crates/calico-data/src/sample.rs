//! The typed sample every dataset reader returns, and the dataset trait.
//!
//! A [`Sample`] is one annotated keyframe: the aggregated LiDAR cloud in the keyframe LiDAR frame, the camera
//! images with their calibrations, and the boxes in the LiDAR frame. Readers of different datasets (nuScenes,
//! Waymo) fill the same struct, so training code never branches on the dataset.

use calico_geometry::Box3d;
use nalgebra::{Isometry3, Matrix3};
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::nuscenes::tables::DetectionClass;

/// A dataset of keyframes addressed by index.
pub trait SceneDataset: Send + Sync {
    /// Number of samples.
    fn len(&self) -> usize;
    /// Loads sample `index` (`Error::IndexOutOfRange` past the end).
    fn get(&self, index: usize) -> Result<Sample>;
    /// Whether the dataset has no samples.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One annotated keyframe with all its sensor data, in the keyframe LiDAR frame.
#[derive(Debug, Clone)]
pub struct Sample {
    /// The dataset's identifier of the keyframe (nuScenes sample token, Waymo `<context>_<timestamp>`).
    pub token: String,
    /// The scene (sequence) name, as the splits list it.
    pub scene_name: String,
    /// Keyframe LiDAR timestamp, microseconds since the Unix epoch.
    pub timestamp_us: i64,
    /// Points in the keyframe LiDAR frame: the keyframe's own points first, then the older sweeps in time order
    /// going back; `time_lag_s` is 0 for the keyframe's points.
    pub lidar: PointCloud,
    /// Number of leading points of `lidar` that come from the keyframe sweep itself (after close-point removal).
    pub keyframe_points: usize,
    /// Points the reader dropped, over the keyframe and its sweeps, because a value was NaN or infinite or a
    /// coordinate absurd ([`crate::limits::plausible_point`]); real data has none, so callers warn when it is
    /// not 0.
    pub invalid_points_dropped: usize,
    /// Keyframe LiDAR → ego (calibrated sensor).
    pub ego_from_lidar: Isometry3<f64>,
    /// Ego → global at the keyframe LiDAR timestamp (ego pose).
    pub global_from_ego: Isometry3<f64>,
    /// Camera images in the dataset's channel order (nuScenes: [`CameraId::NUSCENES`]); empty when images were
    /// not requested.
    pub cameras: Vec<CameraFrame>,
    /// Boxes of the detection classes, in the keyframe LiDAR frame.
    pub annotations: Vec<Annotation>,
}

impl Sample {
    /// Keyframe LiDAR → global.
    pub fn global_from_lidar(&self) -> Isometry3<f64> {
        self.global_from_ego * self.ego_from_lidar
    }
}

/// A point cloud as a flat vector of [`LidarPoint`]s (castable to `&[f32]` with `bytemuck`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// The points.
    pub points: Vec<LidarPoint>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The points as a flat `[x, y, z, intensity, time_lag_s]*` slice.
    pub fn as_flat(&self) -> &[f32] {
        bytemuck::cast_slice(&self.points)
    }
}

/// One LiDAR return: position (m, in the cloud's frame), intensity (0–255 for nuScenes) and the age of its sweep
/// relative to the keyframe (s, ≥ 0). Layout is 5 packed `f32`, BEVFusion's `[x, y, z, intensity, time]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LidarPoint {
    /// x (m).
    pub x_m: f32,
    /// y (m).
    pub y_m: f32,
    /// z (m).
    pub z_m: f32,
    /// Return intensity.
    pub intensity: f32,
    /// Keyframe time minus sweep time (s).
    pub time_lag_s: f32,
}

/// A camera channel of nuScenes or Waymo.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum CameraId {
    /// nuScenes `CAM_FRONT`.
    CamFront,
    /// nuScenes `CAM_FRONT_RIGHT`.
    CamFrontRight,
    /// nuScenes `CAM_FRONT_LEFT`.
    CamFrontLeft,
    /// nuScenes `CAM_BACK`.
    CamBack,
    /// nuScenes `CAM_BACK_LEFT`.
    CamBackLeft,
    /// nuScenes `CAM_BACK_RIGHT`.
    CamBackRight,
    /// Waymo `FRONT`.
    WaymoFront,
    /// Waymo `FRONT_LEFT`.
    WaymoFrontLeft,
    /// Waymo `FRONT_RIGHT`.
    WaymoFrontRight,
    /// Waymo `SIDE_LEFT`.
    WaymoSideLeft,
    /// Waymo `SIDE_RIGHT`.
    WaymoSideRight,
}

impl CameraId {
    /// The 6 nuScenes cameras in BEVFusion's order.
    pub const NUSCENES: [CameraId; 6] = [
        CameraId::CamFront,
        CameraId::CamFrontRight,
        CameraId::CamFrontLeft,
        CameraId::CamBack,
        CameraId::CamBackLeft,
        CameraId::CamBackRight,
    ];

    /// The 5 Waymo cameras in `CameraName` enum order (1..=5).
    pub const WAYMO: [CameraId; 5] = [
        CameraId::WaymoFront,
        CameraId::WaymoFrontLeft,
        CameraId::WaymoFrontRight,
        CameraId::WaymoSideLeft,
        CameraId::WaymoSideRight,
    ];

    /// The channel name on disk (`CAM_FRONT`, Waymo `FRONT`, ...).
    pub fn channel(self) -> &'static str {
        match self {
            CameraId::CamFront => "CAM_FRONT",
            CameraId::CamFrontRight => "CAM_FRONT_RIGHT",
            CameraId::CamFrontLeft => "CAM_FRONT_LEFT",
            CameraId::CamBack => "CAM_BACK",
            CameraId::CamBackLeft => "CAM_BACK_LEFT",
            CameraId::CamBackRight => "CAM_BACK_RIGHT",
            CameraId::WaymoFront => "FRONT",
            CameraId::WaymoFrontLeft => "FRONT_LEFT",
            CameraId::WaymoFrontRight => "FRONT_RIGHT",
            CameraId::WaymoSideLeft => "SIDE_LEFT",
            CameraId::WaymoSideRight => "SIDE_RIGHT",
        }
    }

    /// The nuScenes camera of a channel name, `None` for other names.
    pub fn from_nuscenes_channel(channel: &str) -> Option<Self> {
        Self::NUSCENES.into_iter().find(|c| c.channel() == channel)
    }
}

/// One decoded camera image with its calibration.
#[derive(Debug, Clone)]
pub struct CameraFrame {
    /// Which camera.
    pub camera: CameraId,
    /// The decoded image (RGB8, full resolution as on disk).
    pub image: image::RgbImage,
    /// 3×3 pinhole matrix K (pixels).
    pub intrinsics: Matrix3<f64>,
    /// Camera → ego at the camera's own timestamp (calibrated sensor).
    pub ego_from_camera: Isometry3<f64>,
    /// Camera → keyframe LiDAR, including the ego motion between the camera and LiDAR timestamps
    /// (`lidar_from_ego_l · ego_l_from_global · global_from_ego_c · ego_c_from_camera`, BEVFusion's
    /// `camera2lidar`).
    pub lidar_from_camera: Isometry3<f64>,
}

/// The label of a box: a nuScenes detection class or a Waymo class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ClassLabel {
    /// One of the 10 nuScenes detection classes.
    Detection(DetectionClass),
    /// One of the Waymo label types.
    Waymo(WaymoClass),
}

/// Waymo `Label.Type` (without `TYPE_UNKNOWN`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum WaymoClass {
    /// `TYPE_VEHICLE` (1).
    Vehicle,
    /// `TYPE_PEDESTRIAN` (2).
    Pedestrian,
    /// `TYPE_SIGN` (3).
    Sign,
    /// `TYPE_CYCLIST` (4).
    Cyclist,
}

/// One ground-truth box.
#[derive(Debug, Clone)]
pub struct Annotation {
    /// The box in the keyframe LiDAR frame (centre, `[w, l, h]`, yaw, velocity in m/s; velocity may be NaN when
    /// it is unknown, as in the nuScenes devkit).
    pub box_in_lidar: Box3d,
    /// Its class.
    pub label: ClassLabel,
    /// The dataset's raw category (`vehicle.bus.rigid`, Waymo `TYPE_VEHICLE`).
    pub category: String,
    /// nuScenes attribute name (`vehicle.parked`, ...), if any.
    pub attribute: Option<String>,
    /// LiDAR points in the box, as annotated.
    pub num_lidar_pts: u32,
    /// Radar points in the box, as annotated (0 for Waymo).
    pub num_radar_pts: u32,
    /// The track identifier (nuScenes instance token, Waymo label id).
    pub instance_token: String,
    /// nuScenes visibility level 1..=4, if annotated.
    pub visibility: Option<u8>,
}

/// What [`SceneDataset::get`] loads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadOptions {
    /// Number of LiDAR sweeps aggregated, **including the keyframe** (devkit `nsweeps`); at least 1.
    pub sweeps: usize,
    /// Points with `|x| < d` and `|y| < d` in their own sensor frame are removed (devkit `remove_close`).
    pub min_distance_m: f32,
    /// Whether camera images are decoded.
    pub load_images: bool,
}

impl LoadOptions {
    /// BEVFusion / CALICO on nuScenes: 10 sweeps (keyframe + 9), 1 m close-point removal, images.
    pub fn nuscenes() -> Self {
        LoadOptions {
            sweeps: 10,
            min_distance_m: 1.0,
            load_images: true,
        }
    }

    /// The keyframe sweep only, without images.
    pub fn keyframe_lidar_only() -> Self {
        LoadOptions {
            sweeps: 1,
            min_distance_m: 1.0,
            load_images: false,
        }
    }
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self::nuscenes()
    }
}
