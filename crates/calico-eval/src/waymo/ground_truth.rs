//! Ground truth from calico-data: the laser labels of a decoded [`WaymoFrame`] or of every frame of a Waymo
//! dataset (labels only, no range image is converted).

use calico_data::AnyDataset;
use calico_data::waymo::{PointConverter, PointOptions, WaymoDataset, WaymoFrame};
use rayon::prelude::*;

use super::{WaymoFrameKey, WaymoGroundTruth};
use crate::{Error, Result};

impl WaymoGroundTruth {
    /// The labels of `frame` with a class (`TYPE_UNKNOWN` is skipped), in file order, with their stored
    /// difficulty and point count (boxes without points stay in the list; the metrics ignore them).
    pub fn from_frame(frame: &WaymoFrame) -> Vec<WaymoGroundTruth> {
        let key = WaymoFrameKey::new(frame.context_name.clone(), frame.timestamp_micros);
        frame
            .labels
            .iter()
            .filter_map(|l| {
                Some(WaymoGroundTruth {
                    frame: key.clone(),
                    box_in_vehicle: l.box_in_vehicle,
                    class: l.class?,
                    difficulty: l.detection_difficulty,
                    num_lidar_points: l.num_lidar_points_in_box,
                })
            })
            .collect()
    }
}

/// The labels of frame `index`, decoded without its lasers and images.
fn frame_labels(ds: &WaymoDataset, index: usize) -> Result<Vec<WaymoGroundTruth>> {
    let mut proto = ds.frame_proto(index)?;
    proto.lasers.clear();
    proto.images.clear();
    let frame = WaymoFrame::from_proto(&proto, &PointOptions::official(), &mut PointConverter::new())
        .map_err(|reason| {
            let (path, offset) = ds.record_location(index).unwrap_or_default();
            Error::BadGroundTruth {
                token: format!("{}@{offset} (frame {index})", path.display()),
                reason,
            }
        })?;
    Ok(WaymoGroundTruth::from_frame(&frame))
}

/// The ground truth of every frame of a Waymo dataset, in frame order (frames are read in parallel).
///
/// Errors: a nuScenes dataset, or a frame that cannot be read or decoded (the error names the file and record).
pub fn waymo_ground_truth(dataset: &AnyDataset) -> Result<Vec<WaymoGroundTruth>> {
    let AnyDataset::Waymo(ds) = dataset else {
        return Err(Error::InvalidArgument(format!(
            "waymo ground truth needs a waymo dataset, got {}",
            dataset.kind().name()
        )));
    };
    let per_frame: Vec<Vec<WaymoGroundTruth>> = (0..ds.len())
        .into_par_iter()
        .map(|i| frame_labels(ds, i))
        .collect::<Result<_>>()?;
    Ok(per_frame.into_iter().flatten().collect())
}
