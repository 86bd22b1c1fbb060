//! Fine-tuning on the Waymo Open Dataset: the detection class set, predictions as
//! [`calico_eval::waymo::WaymoPrediction`]s, the `results_waymo.json` file, and the synthetic Waymo world of
//! the default paths.
//!
//! Waymo boxes, points and velocities are in the frame's vehicle frame, which is the sample's LiDAR frame
//! (`ego_from_lidar` is the identity), so a detection of the model is already a Waymo box: no transform is
//! applied between the head's output and the metrics.

use std::path::Path;

use calico_data::{DatasetKind, WaymoClass};
use calico_eval::waymo::{WaymoFrameKey, WaymoPrediction, class_key};
use calico_geometry::Box3d;
use calico_models::config::NUSCENES_CLASSES;
use calico_models::heads::Detection;
use serde::{Deserialize, Serialize};

use calico_io::io_err;

use crate::error::{Error, Result};

/// The detection classes of a Waymo fine-tune, in head order: the three classes the official leaderboard
/// averages. `TYPE_SIGN` labels are not trained on (the synthetic world has none).
pub const WAYMO_CLASSES: [WaymoClass; 3] = [WaymoClass::Vehicle, WaymoClass::Pedestrian, WaymoClass::Cyclist];

/// The default root of the synthetic Waymo world (relative to the workspace root), with its `training` and
/// `validation` sub-folders.
pub const SYNTHETIC_WAYMO_ROOT: &str = "data/waymo-synthetic";

/// Number of detection classes the head of a `kind` fine-tune predicts (nuScenes 10, Waymo 3).
pub fn num_classes(kind: DatasetKind) -> usize {
    match kind {
        DatasetKind::NuScenes => NUSCENES_CLASSES.len(),
        DatasetKind::Waymo => WAYMO_CLASSES.len(),
    }
}

/// The class names of `kind` in head order (nuScenes detection names, Waymo metric keys).
pub fn class_names(kind: DatasetKind) -> Vec<&'static str> {
    match kind {
        DatasetKind::NuScenes => NUSCENES_CLASSES.to_vec(),
        DatasetKind::Waymo => WAYMO_CLASSES.iter().map(|&c| class_key(c)).collect(),
    }
}

/// The head index of a Waymo class (`None` for signs).
pub fn waymo_class_index(class: WaymoClass) -> Option<usize> {
    WAYMO_CLASSES.iter().position(|&c| c == class)
}

/// One detection of a Waymo sample as a prediction for the metrics: the box as the head gave it (the sample's
/// LiDAR frame is the vehicle frame). `None` for a label outside [`WAYMO_CLASSES`] or a degenerate box
/// (non-finite values or a non-positive size).
pub fn waymo_prediction(frame: &WaymoFrameKey, det: &Detection) -> Option<WaymoPrediction> {
    let class = *WAYMO_CLASSES.get(det.label)?;
    let b = &det.bbox;
    let finite = [b.center.x, b.center.y, b.center.z, b.yaw_rad, det.score]
        .iter()
        .all(|v| v.is_finite());
    if !finite || b.size_wlh_m.iter().any(|&s| !(s.is_finite() && s > 0.0)) {
        return None;
    }
    let mut bbox = *b;
    bbox.velocity_mps = bbox.velocity_mps.map(|v| if v.is_finite() { v } else { 0.0 });
    Some(WaymoPrediction::new(frame.clone(), bbox, class, det.score))
}

/// `results_waymo.json`: every prediction of a run on its evaluation frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoResults {
    /// The predictions, frame by frame in dataset order, by descending score within a frame.
    pub predictions: Vec<WaymoResultBox>,
}

/// One prediction of [`WaymoResults`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoResultBox {
    /// `Context.name` of the frame.
    pub context_name: String,
    /// `Frame.timestamp_micros`.
    pub timestamp_micros: i64,
    /// The predicted class.
    pub class: WaymoClass,
    /// Confidence.
    pub score: f32,
    /// The box in the vehicle frame (centre, `[w, l, h]`, heading, velocity in m/s).
    #[serde(rename = "box")]
    pub bbox: Box3d,
}

impl WaymoResults {
    /// The file of `predictions`.
    pub fn new(predictions: &[WaymoPrediction]) -> Self {
        Self {
            predictions: predictions
                .iter()
                .map(|p| WaymoResultBox {
                    context_name: p.frame.context_name.clone(),
                    timestamp_micros: p.frame.timestamp_micros,
                    class: p.class,
                    score: p.score,
                    bbox: p.box_in_vehicle,
                })
                .collect(),
        }
    }

    /// The predictions of the file.
    pub fn predictions(&self) -> Vec<WaymoPrediction> {
        self.predictions
            .iter()
            .map(|r| {
                WaymoPrediction::new(
                    WaymoFrameKey::new(r.context_name.clone(), r.timestamp_micros),
                    r.bbox,
                    r.class,
                    r.score,
                )
            })
            .collect()
    }

    /// Writes the file atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_vec(self).map_err(|e| Error::InvalidArgument(e.to_string()))?;
        calico_io::write_atomic(path, &json)?;
        Ok(())
    }

    /// Reads a file written by [`WaymoResults::write`] (unknown keys are refused).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(io_err("read", path))?;
        serde_json::from_str(&text).map_err(|e| Error::Run {
            path: path.to_path_buf(),
            reason: format!("not a results_waymo.json file: {e}"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn classes_and_predictions() {
        assert_eq!(num_classes(DatasetKind::Waymo), 3);
        assert_eq!(num_classes(DatasetKind::NuScenes), 10);
        assert_eq!(
            class_names(DatasetKind::Waymo),
            ["vehicle", "pedestrian", "cyclist"]
        );
        assert_eq!(waymo_class_index(WaymoClass::Cyclist), Some(2));
        assert_eq!(waymo_class_index(WaymoClass::Sign), None);
        let key = WaymoFrameKey::new("ctx", 7);
        let bbox = Box3d::new(Point3::new(1.0, 2.0, 0.5), [1.9, 4.5, 1.6], 0.3);
        let det = Detection {
            bbox,
            score: 0.8,
            label: 1,
        };
        let p = waymo_prediction(&key, &det).unwrap();
        assert_eq!(
            (p.class, p.score, p.box_in_vehicle),
            (WaymoClass::Pedestrian, 0.8, bbox)
        );
        assert!(waymo_prediction(&key, &Detection { label: 3, ..det }).is_none());
        let mut flat = det;
        flat.bbox.size_wlh_m[2] = 0.0;
        assert!(waymo_prediction(&key, &flat).is_none());
        let file = WaymoResults::new(std::slice::from_ref(&p));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("results_waymo.json");
        file.write(&path).unwrap();
        assert_eq!(WaymoResults::read(&path).unwrap().predictions(), vec![p]);
    }
}
