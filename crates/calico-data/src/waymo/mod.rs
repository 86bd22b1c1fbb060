//! Waymo Open Dataset v1 reader: TFRecord files of `Frame` protos, range images to points, cameras and labels.
//!
//! # Overview
//! - [`tfrecord`]: [`TfRecordReader`] (streaming, one reused buffer, CRCs checked), [`TfRecordIndex`] (record
//!   offsets for random access), [`TfRecordWriter`] / [`write_tfrecord_file`] (atomic).
//! - [`proto`]: hand-written prost structs for the subset of `dataset.proto` / `label.proto` we use.
//! - [`PointConverter`]: range images of all five lasers to [`WaymoPoint`]s (first and second returns, explicit
//!   or uniform inclinations, extrinsics, azimuth correction, TOP per-pixel pose), matching the official
//!   `frame_utils.convert_range_image_to_point_cloud`.
//! - [`WaymoFrame`]: a decoded frame with [`WaymoLaserCalibration`]s, [`WaymoCameraCalibration`]s, JPEG
//!   [`WaymoCameraImage`]s, [`WaymoLabel`]s (oriented [`calico_geometry::Box3d`] in the vehicle frame, speed,
//!   difficulty) and points.
//! - [`WaymoDataset`]: every `*.tfrecord` under a root (sorted), one segment per file, label-fraction subsets by
//!   segment ([`WaymoConfig::label_fraction`]); [`waymo_info`] summarises frames for `cargo xtask info`.
//!
//! # Frames and conventions
//! Everything is in the frame's **vehicle frame** (x forward, y left, z up; `Frame.pose` is `global_from_vehicle`).
//! Waymo's camera frame is x forward, y left, z up; calico's optical camera frame is x right, y down, z forward:
//! `vehicle_from_optical = vehicle_from_waymo_camera * waymo_camera_from_optical` with the fixed rotation
//! [`waymo_camera_from_optical`] (columns: optical x = Waymo -y, optical y = Waymo -z, optical z = Waymo +x).
//! Waymo boxes store `width` (tag 4, along the box y axis) before `length` (tag 5, along x); [`WaymoLabel`]
//! puts them in calico's `[w, l, h]` order.
//!
//! # Example
//! ```
//! use calico_data::waymo::{PointConverter, PointOptions, TfRecordReader, TfRecordWriter, compress_matrix_float, proto};
//! use prost::Message;
//!
//! // One FRONT laser, a 1x4 range image with a single return 10 m away in column 1 (azimuth +pi/4).
//! let mut image = vec![0.0f32; 16];
//! image[4..8].copy_from_slice(&[10.0, 0.5, 0.1, -1.0]);
//! let frame = proto::Frame {
//!     context: Some(proto::Context {
//!         name: Some("segment".into()),
//!         laser_calibrations: vec![proto::LaserCalibration {
//!             name: Some(proto::LaserName::Front as i32),
//!             beam_inclinations: vec![0.0],
//!             extrinsic: Some(proto::Transform { transform: nalgebra::Matrix4::<f64>::identity().as_slice().to_vec() }),
//!             ..Default::default()
//!         }],
//!         ..Default::default()
//!     }),
//!     lasers: vec![proto::Laser {
//!         name: Some(proto::LaserName::Front as i32),
//!         ri_return1: Some(proto::RangeImage {
//!             range_image_compressed: Some(compress_matrix_float(&image, &[1, 4, 4])),
//!             ..Default::default()
//!         }),
//!         ri_return2: None,
//!     }],
//!     ..Default::default()
//! };
//! let mut file = Vec::new();
//! TfRecordWriter::new(&mut file).write_record(&frame.encode_to_vec()).unwrap();
//! let mut reader = TfRecordReader::new(&file[..], "in-memory.tfrecord");
//! let decoded = proto::Frame::decode(reader.next_record().unwrap().unwrap()).unwrap();
//! let mut points = Vec::new();
//! PointConverter::new().convert(&decoded, &PointOptions::official(), &mut points).unwrap();
//! assert_eq!(points.len(), 1);
//! let half_sqrt2 = 10.0 * std::f32::consts::FRAC_1_SQRT_2;
//! assert!((points[0].x_m - half_sqrt2).abs() < 1e-4 && (points[0].y_m - half_sqrt2).abs() < 1e-4);
//! ```
//!
//! Key design decision: the hot path (zlib inflate, `MatrixFloat` decoding, point computation) runs over reusable
//! per-(laser, return) buffers in parallel with rayon, with the `MatrixFloat` walked by hand instead of through
//! prost, so that a steady stream of frames allocates only the output points; the framing layer never sizes an
//! allocation from a length it has not CRC-checked and capped.

mod dataset;
mod frame;
mod info;
pub mod matrix;
mod points;
pub mod proto;
mod scene;
pub mod tfrecord;
mod writer;

pub use dataset::{WaymoConfig, WaymoDataset, WaymoFileReader, decode_frame, tfrecord_files};
pub use frame::{
    WaymoCameraCalibration, WaymoCameraImage, WaymoFrame, WaymoLabel, WaymoLaserCalibration, label_type_name,
    waymo_camera_from_optical, waymo_class,
};
pub use info::{LabelCounts, WaymoFrameInfo, WaymoInfo, waymo_info, waymo_info_json};
pub use points::{PointConverter, PointCounts, PointOptions, ReturnSelection, WaymoPoint};
pub use proto::{CameraName, DifficultyLevel, LabelType, LaserName};
pub use scene::camera_id;
pub use tfrecord::{
    RecordFault, RecordSpan, TfRecordIndex, TfRecordReader, TfRecordWriter, write_tfrecord_file,
};
pub use writer::{compress_matrix_float, compress_matrix_int32, transform_from_matrix, write_frames};
