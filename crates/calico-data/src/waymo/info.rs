//! The per-frame summary printed by `cargo xtask info --dataset waymo --root DIR`.

use std::path::Path;

use serde::Serialize;

use super::dataset::{decode_frame, tfrecord_files};
use super::frame::waymo_class;
use super::points::PointConverter;
use super::proto::LabelType;
use super::tfrecord::TfRecordReader;
use crate::sample::WaymoClass;
use crate::{Error, Result};

/// Label counts of one frame (`TYPE_UNKNOWN` not counted).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct LabelCounts {
    /// `TYPE_VEHICLE` labels.
    pub vehicle: usize,
    /// `TYPE_PEDESTRIAN` labels.
    pub pedestrian: usize,
    /// `TYPE_SIGN` labels.
    pub sign: usize,
    /// `TYPE_CYCLIST` labels.
    pub cyclist: usize,
}

/// One frame's summary.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct WaymoFrameInfo {
    /// The segment id (`Context.name`).
    pub context: String,
    /// Frame timestamp (µs).
    pub timestamp_micros: i64,
    /// Pixels with range > 0 in the first-return range images of all lasers.
    pub points_first_return: usize,
    /// The same over both returns.
    pub points_both_returns: usize,
    /// Labels per class.
    pub labels: LabelCounts,
}

/// The summary of every frame under a root: `{"frames": [...]}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct WaymoInfo {
    /// Frames in file order (files sorted by path).
    pub frames: Vec<WaymoFrameInfo>,
}

/// Streams every `*.tfrecord` under `root` (sorted) and summarises each frame.
///
/// `cargo xtask info --dataset waymo --root DIR` prints `serde_json::to_string(&waymo_info(dir)?)`.
pub fn waymo_info(root: impl AsRef<Path>) -> Result<WaymoInfo> {
    let root = root.as_ref();
    let files = tfrecord_files(root)?;
    if files.is_empty() {
        return Err(Error::BadFile {
            path: root.to_path_buf(),
            reason: "no *.tfrecord file found".to_string(),
        });
    }
    let mut converter = PointConverter::new();
    let mut frames = Vec::new();
    for path in &files {
        let mut reader = TfRecordReader::open(path)?;
        loop {
            let offset = reader.offset();
            let Some(bytes) = reader.next_record()? else { break };
            let frame = decode_frame(bytes, path, offset)?;
            let counts = converter.count(&frame).map_err(|reason| Error::BadFrame {
                path: path.clone(),
                offset,
                reason,
            })?;
            let mut labels = LabelCounts::default();
            for l in &frame.laser_labels {
                match waymo_class(l.r#type()) {
                    Some(WaymoClass::Vehicle) => labels.vehicle += 1,
                    Some(WaymoClass::Pedestrian) => labels.pedestrian += 1,
                    Some(WaymoClass::Sign) => labels.sign += 1,
                    Some(WaymoClass::Cyclist) => labels.cyclist += 1,
                    None => debug_assert_eq!(l.r#type(), LabelType::Unknown),
                }
            }
            frames.push(WaymoFrameInfo {
                context: frame
                    .context
                    .as_ref()
                    .map(|c| c.name().to_string())
                    .unwrap_or_default(),
                timestamp_micros: frame.timestamp_micros(),
                points_first_return: counts.first_return,
                points_both_returns: counts.both_returns,
                labels,
            });
        }
    }
    Ok(WaymoInfo { frames })
}

/// [`waymo_info`] as a `serde_json::Value` (for the xtask CLI).
pub fn waymo_info_json(root: impl AsRef<Path>) -> Result<serde_json::Value> {
    let info = waymo_info(root)?;
    serde_json::to_value(&info)
        .map_err(|e| Error::InvalidArgument(format!("cannot serialise waymo info: {e}")))
}
