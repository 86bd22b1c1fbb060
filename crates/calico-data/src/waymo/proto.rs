//! Hand-written prost structs for the subset of the Waymo Open Dataset v1 `Frame` proto that calico reads.
//!
//! The field numbers and scalar types follow `waymo_open_dataset/dataset.proto` and `label.proto` (proto2, package
//! `waymo.open_dataset`, see `docs/data-formats.md` §4.2). Every proto2 scalar is `optional` (prost keeps presence),
//! repeated scalars that the official files write unpacked (`Transform.transform`, `intrinsic`,
//! `beam_inclinations`, `MatrixShape.dims`) are declared `packed = "false"` so that frames we write are byte-for-byte
//! what the official Python protos would write; on decoding prost accepts packed and unpacked encodings alike.
//! Fields we do not use (camera labels, no-label-zone polygons, map features, keypoints, ...) are simply not
//! declared: prost skips unknown fields.

/// Laser identifiers (`LaserName.Name`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum LaserName {
    /// Not a laser.
    Unknown = 0,
    /// The roof-top 64-beam laser (the only one with a per-pixel pose).
    Top = 1,
    /// The front short-range laser.
    Front = 2,
    /// The left short-range laser.
    SideLeft = 3,
    /// The right short-range laser.
    SideRight = 4,
    /// The rear short-range laser.
    Rear = 5,
}

/// Camera identifiers (`CameraName.Name`; v1 frames have the first five).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum CameraName {
    /// Not a camera.
    Unknown = 0,
    /// Front camera.
    Front = 1,
    /// Front-left camera.
    FrontLeft = 2,
    /// Front-right camera.
    FrontRight = 3,
    /// Left side camera.
    SideLeft = 4,
    /// Right side camera.
    SideRight = 5,
    /// Rear-left camera (later releases only).
    RearLeft = 6,
    /// Rear camera (later releases only).
    Rear = 7,
    /// Rear-right camera (later releases only).
    RearRight = 8,
}

/// Object types of a laser label (`Label.Type`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum LabelType {
    /// `TYPE_UNKNOWN`.
    Unknown = 0,
    /// `TYPE_VEHICLE`.
    Vehicle = 1,
    /// `TYPE_PEDESTRIAN`.
    Pedestrian = 2,
    /// `TYPE_SIGN`.
    Sign = 3,
    /// `TYPE_CYCLIST`.
    Cyclist = 4,
}

/// Difficulty levels of a label (`Label.DifficultyLevel`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum DifficultyLevel {
    /// `UNKNOWN`: the metrics tool derives the level from the point count.
    Unknown = 0,
    /// `LEVEL_1`.
    Level1 = 1,
    /// `LEVEL_2`.
    Level2 = 2,
}

/// A 4x4 row-major homogeneous transform (`Transform`, 16 doubles, unpacked).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Transform {
    /// The 16 values, row-major.
    #[prost(double, repeated, packed = "false", tag = "1")]
    pub transform: Vec<f64>,
}

/// The dimensions of a matrix (`MatrixShape`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct MatrixShape {
    /// Dimensions, outermost first (`[H, W, C]` for range images).
    #[prost(int32, repeated, packed = "false", tag = "1")]
    pub dims: Vec<i32>,
}

/// A row-major float tensor (`MatrixFloat`; `data` is packed).
#[derive(Clone, PartialEq, prost::Message)]
pub struct MatrixFloat {
    /// Row-major values.
    #[prost(float, repeated, tag = "1")]
    pub data: Vec<f32>,
    /// The shape.
    #[prost(message, optional, tag = "2")]
    pub shape: Option<MatrixShape>,
}

/// A row-major int32 tensor (`MatrixInt32`; `data` is packed).
#[derive(Clone, PartialEq, prost::Message)]
pub struct MatrixInt32 {
    /// Row-major values.
    #[prost(int32, repeated, tag = "1")]
    pub data: Vec<i32>,
    /// The shape.
    #[prost(message, optional, tag = "2")]
    pub shape: Option<MatrixShape>,
}

/// One return of one laser (`RangeImage`): every payload is a zlib-compressed serialized matrix.
#[derive(Clone, PartialEq, prost::Message)]
pub struct RangeImage {
    /// zlib of a `MatrixFloat` `[H, W, 4]`: range (m), intensity, elongation, is_in_no_label_zone.
    #[prost(bytes = "vec", optional, tag = "2")]
    pub range_image_compressed: Option<Vec<u8>>,
    /// zlib of a `MatrixInt32` `[H, W, 6]`: (camera, x, y) twice.
    #[prost(bytes = "vec", optional, tag = "3")]
    pub camera_projection_compressed: Option<Vec<u8>>,
    /// zlib of a `MatrixFloat` `[H, W, 6]`: per-pixel vehicle pose (roll, pitch, yaw, x, y, z); TOP return 1 only.
    #[prost(bytes = "vec", optional, tag = "4")]
    pub range_image_pose_compressed: Option<Vec<u8>>,
    /// zlib of a `MatrixFloat` of scene flow (unused by calico).
    #[prost(bytes = "vec", optional, tag = "5")]
    pub range_image_flow_compressed: Option<Vec<u8>>,
    /// zlib of a `MatrixInt32` of segmentation labels (unused by calico).
    #[prost(bytes = "vec", optional, tag = "6")]
    pub segmentation_label_compressed: Option<Vec<u8>>,
    /// Deprecated uncompressed range image; honoured when the compressed one is absent.
    #[prost(message, optional, tag = "1")]
    pub range_image: Option<MatrixFloat>,
}

/// One laser's data in a frame (`Laser`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Laser {
    /// Which laser.
    #[prost(enumeration = "LaserName", optional, tag = "1")]
    pub name: Option<i32>,
    /// The first (strongest) return.
    #[prost(message, optional, tag = "2")]
    pub ri_return1: Option<RangeImage>,
    /// The second return.
    #[prost(message, optional, tag = "3")]
    pub ri_return2: Option<RangeImage>,
}

/// Calibration of one laser (`LaserCalibration`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct LaserCalibration {
    /// Which laser.
    #[prost(enumeration = "LaserName", optional, tag = "1")]
    pub name: Option<i32>,
    /// Explicit beam inclinations (rad), bottom beam first; may be empty (then uniform from min/max).
    #[prost(double, repeated, packed = "false", tag = "2")]
    pub beam_inclinations: Vec<f64>,
    /// Lowest inclination (rad) for the uniform case.
    #[prost(double, optional, tag = "3")]
    pub beam_inclination_min: Option<f64>,
    /// Highest inclination (rad) for the uniform case.
    #[prost(double, optional, tag = "4")]
    pub beam_inclination_max: Option<f64>,
    /// Laser to vehicle transform.
    #[prost(message, optional, tag = "5")]
    pub extrinsic: Option<Transform>,
}

/// Calibration of one camera (`CameraCalibration`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct CameraCalibration {
    /// Which camera.
    #[prost(enumeration = "CameraName", optional, tag = "1")]
    pub name: Option<i32>,
    /// `[f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3]`.
    #[prost(double, repeated, packed = "false", tag = "2")]
    pub intrinsic: Vec<f64>,
    /// Camera (Waymo camera frame: x forward, y left, z up) to vehicle transform.
    #[prost(message, optional, tag = "3")]
    pub extrinsic: Option<Transform>,
    /// Image width (px).
    #[prost(int32, optional, tag = "4")]
    pub width: Option<i32>,
    /// Image height (px).
    #[prost(int32, optional, tag = "5")]
    pub height: Option<i32>,
    /// Rolling shutter read-out direction (enum value, kept raw).
    #[prost(int32, optional, tag = "6")]
    pub rolling_shutter_direction: Option<i32>,
}

/// Segment-level context (`Context`; `stats` is not read).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Context {
    /// The segment id (context name).
    #[prost(string, optional, tag = "1")]
    pub name: Option<String>,
    /// The camera calibrations.
    #[prost(message, repeated, tag = "2")]
    pub camera_calibrations: Vec<CameraCalibration>,
    /// The laser calibrations.
    #[prost(message, repeated, tag = "3")]
    pub laser_calibrations: Vec<LaserCalibration>,
}

/// A camera image (`CameraImage`; velocity and segmentation are not read).
#[derive(Clone, PartialEq, prost::Message)]
pub struct CameraImage {
    /// Which camera.
    #[prost(enumeration = "CameraName", optional, tag = "1")]
    pub name: Option<i32>,
    /// JPEG bytes.
    #[prost(bytes = "vec", optional, tag = "2")]
    pub image: Option<Vec<u8>>,
    /// Vehicle to global pose at the image time.
    #[prost(message, optional, tag = "3")]
    pub pose: Option<Transform>,
    /// Timestamp of `pose` (seconds).
    #[prost(double, optional, tag = "5")]
    pub pose_timestamp: Option<f64>,
    /// Shutter duration (s).
    #[prost(double, optional, tag = "6")]
    pub shutter: Option<f64>,
    /// Trigger time (s).
    #[prost(double, optional, tag = "7")]
    pub camera_trigger_time: Option<f64>,
    /// Read-out end time (s).
    #[prost(double, optional, tag = "8")]
    pub camera_readout_done_time: Option<f64>,
}

/// A 7-DOF upright box (`Label.Box`): length along the box x axis, width along y.
#[derive(Clone, PartialEq, prost::Message)]
pub struct LabelBox {
    /// Centre x (m, vehicle frame).
    #[prost(double, optional, tag = "1")]
    pub center_x: Option<f64>,
    /// Centre y (m).
    #[prost(double, optional, tag = "2")]
    pub center_y: Option<f64>,
    /// Centre z (m).
    #[prost(double, optional, tag = "3")]
    pub center_z: Option<f64>,
    /// Extent along the box y axis (m); tag 4, before length.
    #[prost(double, optional, tag = "4")]
    pub width: Option<f64>,
    /// Extent along the box x axis (m); tag 5.
    #[prost(double, optional, tag = "5")]
    pub length: Option<f64>,
    /// Extent along z (m).
    #[prost(double, optional, tag = "6")]
    pub height: Option<f64>,
    /// Heading (rad) about +z in the vehicle frame.
    #[prost(double, optional, tag = "7")]
    pub heading: Option<f64>,
}

/// Motion of a labelled object (`Label.Metadata`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct LabelMetadata {
    /// Speed x (m/s, vehicle frame).
    #[prost(double, optional, tag = "1")]
    pub speed_x: Option<f64>,
    /// Speed y (m/s).
    #[prost(double, optional, tag = "2")]
    pub speed_y: Option<f64>,
    /// Acceleration x (m/s^2).
    #[prost(double, optional, tag = "3")]
    pub accel_x: Option<f64>,
    /// Acceleration y (m/s^2).
    #[prost(double, optional, tag = "4")]
    pub accel_y: Option<f64>,
    /// Speed z (m/s).
    #[prost(double, optional, tag = "5")]
    pub speed_z: Option<f64>,
    /// Acceleration z (m/s^2).
    #[prost(double, optional, tag = "6")]
    pub accel_z: Option<f64>,
}

/// A laser label (`Label`; keypoints, association and camera-synced boxes are not read).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Label {
    /// The box.
    #[prost(message, optional, tag = "1")]
    pub r#box: Option<LabelBox>,
    /// Speed and acceleration.
    #[prost(message, optional, tag = "2")]
    pub metadata: Option<LabelMetadata>,
    /// Object type.
    #[prost(enumeration = "LabelType", optional, tag = "3")]
    pub r#type: Option<i32>,
    /// Track id, unique within the segment.
    #[prost(string, optional, tag = "4")]
    pub id: Option<String>,
    /// Detection difficulty.
    #[prost(enumeration = "DifficultyLevel", optional, tag = "5")]
    pub detection_difficulty_level: Option<i32>,
    /// Tracking difficulty.
    #[prost(enumeration = "DifficultyLevel", optional, tag = "6")]
    pub tracking_difficulty_level: Option<i32>,
    /// Number of lidar points (all lasers) in the box.
    #[prost(int32, optional, tag = "7")]
    pub num_lidar_points_in_box: Option<i32>,
    /// Number of TOP lidar points in the box.
    #[prost(int32, optional, tag = "13")]
    pub num_top_lidar_points_in_box: Option<i32>,
}

/// One frame of a segment (`Frame`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Frame {
    /// Segment context and calibrations (repeated in every frame).
    #[prost(message, optional, tag = "1")]
    pub context: Option<Context>,
    /// Frame timestamp (µs since the Unix epoch).
    #[prost(int64, optional, tag = "2")]
    pub timestamp_micros: Option<i64>,
    /// Vehicle to global pose; laser labels live in this vehicle frame.
    #[prost(message, optional, tag = "3")]
    pub pose: Option<Transform>,
    /// Camera images.
    #[prost(message, repeated, tag = "4")]
    pub images: Vec<CameraImage>,
    /// Range images of the lasers.
    #[prost(message, repeated, tag = "5")]
    pub lasers: Vec<Laser>,
    /// 3D laser labels.
    #[prost(message, repeated, tag = "6")]
    pub laser_labels: Vec<Label>,
}
