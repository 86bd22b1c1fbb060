//! Helpers shared by calico-data's integration tests.

use calico_data::waymo::proto::{self, LaserName};
use calico_data::waymo::{compress_matrix_float, transform_from_matrix};
use nalgebra::Matrix4;

/// A Waymo frame with one FRONT laser (identity extrinsic and pose; `calibration` gives the beam
/// inclinations), an `h x w` range image with returns at `ranges` along its first row (intensity 0.5,
/// elongation 0, no label), and one vehicle label `label_id` 3 m ahead.
pub fn one_laser_frame(
    context: &str,
    t_us: i64,
    calibration: proto::LaserCalibration,
    (h, w): (usize, usize),
    ranges: &[f32],
    label_id: &str,
) -> proto::Frame {
    let mut image = vec![0.0f32; h * w * 4];
    for (c, &r) in ranges.iter().enumerate() {
        image[c * 4..c * 4 + 4].copy_from_slice(&[r, 0.5, 0.0, -1.0]);
    }
    let identity = transform_from_matrix(&Matrix4::identity());
    proto::Frame {
        context: Some(proto::Context {
            name: Some(context.into()),
            laser_calibrations: vec![proto::LaserCalibration {
                name: Some(LaserName::Front as i32),
                extrinsic: Some(identity.clone()),
                ..calibration
            }],
            ..Default::default()
        }),
        timestamp_micros: Some(t_us),
        pose: Some(identity),
        lasers: vec![proto::Laser {
            name: Some(LaserName::Front as i32),
            ri_return1: Some(proto::RangeImage {
                range_image_compressed: Some(compress_matrix_float(&image, &[h as i32, w as i32, 4])),
                ..Default::default()
            }),
            ri_return2: None,
        }],
        laser_labels: vec![proto::Label {
            r#box: Some(proto::LabelBox {
                center_x: Some(3.0),
                width: Some(1.0),
                length: Some(2.0),
                height: Some(1.5),
                ..Default::default()
            }),
            r#type: Some(proto::LabelType::Vehicle as i32),
            id: Some(label_id.into()),
            ..Default::default()
        }],
        ..Default::default()
    }
}
