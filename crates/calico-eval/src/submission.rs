//! The official nuScenes detection submission format (`eval/detection/README.md`): strict reading and a writer
//! that never emits `null` or `NaN`.
//!
//! ```json
//! {"meta": {"use_camera": false, "use_lidar": true, "use_radar": false, "use_map": false, "use_external": false},
//!  "results": {"<sample_token>": [{"sample_token": "<sample_token>", "translation": [x, y, z],
//!    "size": [w, l, h], "rotation": [w, x, y, z], "velocity": [vx, vy], "detection_name": "car",
//!    "detection_score": 0.87, "attribute_name": "vehicle.moving"}]}}
//! ```
//!
//! All coordinates are global. The order of the `results` keys is kept: the devkit flattens predictions in that
//! order for official splits, and the order breaks ties in score.

use std::fmt;
use std::io::Write;
use std::path::Path;

use calico_data::DetectionClass;
use calico_data::nuscenes::tables::{ATTRIBUTE_NAMES, write_atomic};
use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{Error, Result};

/// Most boxes one sample may carry (`max_boxes_per_sample`).
pub const MAX_BOXES_PER_SAMPLE: usize = 500;

/// The `meta` block: which inputs the method used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Meta {
    /// Camera input.
    pub use_camera: bool,
    /// LiDAR input.
    pub use_lidar: bool,
    /// Radar input.
    pub use_radar: bool,
    /// Map input.
    pub use_map: bool,
    /// External data.
    pub use_external: bool,
}

impl Meta {
    /// A LiDAR-only method.
    pub fn lidar() -> Meta {
        Meta {
            use_lidar: true,
            ..Meta::default()
        }
    }

    /// A camera + LiDAR fusion method.
    pub fn fusion() -> Meta {
        Meta {
            use_camera: true,
            use_lidar: true,
            ..Meta::default()
        }
    }
}

/// One predicted box, global frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictedBox {
    /// The sample this box belongs to (equal to its key in `results`).
    pub sample_token: String,
    /// Box centre (m); `translation[2]` affects no metric.
    pub translation: [f64; 3],
    /// `[w, l, h]` (m), all > 0.
    pub size: [f64; 3],
    /// Box → global rotation `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// `[vx, vy]` (m/s).
    pub velocity: [f64; 2],
    /// One of the 10 benchmark classes.
    pub detection_name: DetectionClass,
    /// Confidence; sorts the predictions.
    pub detection_score: f64,
    /// One of the 8 attribute names, or `""`.
    pub attribute_name: String,
    /// Accepted because the devkit accepts it: a box with `num_pts == 0` is filtered out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_pts: Option<i64>,
    /// Accepted because the devkit accepts it; ignored (recomputed from the ego pose).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ego_translation: Option<[f64; 3]>,
}

/// A whole results file: `meta` plus the boxes of each sample, in file order.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Submission {
    /// Inputs used.
    pub meta: Meta,
    /// `(sample_token, boxes)` in file order.
    pub results: Results,
}

/// The `results` object as an ordered list of `(sample_token, boxes)` (a JSON object on disk).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Results(pub Vec<(String, Vec<PredictedBox>)>);

impl Serialize for Results {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (token, boxes) in &self.0 {
            map.serialize_entry(token, boxes)?;
        }
        map.end()
    }
}

impl<'de> Deserialize<'de> for Results {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct OrderedVisitor;
        impl<'de> Visitor<'de> for OrderedVisitor {
            type Value = Results;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("an object mapping sample tokens to lists of boxes")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Results, A::Error> {
                let mut out = Vec::new();
                while let Some(entry) = map.next_entry::<String, Vec<PredictedBox>>()? {
                    out.push(entry);
                }
                Ok(Results(out))
            }
        }
        deserializer.deserialize_map(OrderedVisitor)
    }
}

/// Whether `name` is an attribute the devkit accepts (`""` or one of the 8 names).
pub fn is_valid_attribute(name: &str) -> bool {
    name.is_empty() || ATTRIBUTE_NAMES.contains(&name)
}

fn check_box(path: &Path, key: &str, index: usize, b: &PredictedBox) -> Result<()> {
    let bad = |reason: String| Error::BadBox {
        path: path.to_path_buf(),
        sample_token: key.to_string(),
        index,
        reason,
    };
    if b.sample_token != key {
        return Err(bad(format!(
            "sample_token {:?} differs from its key in results",
            b.sample_token
        )));
    }
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    if !(finite(&b.translation) && finite(&b.size) && finite(&b.rotation) && finite(&b.velocity)) {
        return Err(bad(
            "a translation, size, rotation or velocity value is not finite".into(),
        ));
    }
    if !b.detection_score.is_finite() {
        return Err(bad(format!(
            "detection_score {} is not finite",
            b.detection_score
        )));
    }
    if b.size.iter().any(|&s| s <= 0.0) {
        return Err(bad(format!("size {:?} must be > 0 in every axis", b.size)));
    }
    if b.rotation.iter().all(|&q| q == 0.0) {
        return Err(bad("rotation is the zero quaternion".into()));
    }
    if !is_valid_attribute(&b.attribute_name) {
        return Err(bad(format!("unknown attribute_name {:?}", b.attribute_name)));
    }
    Ok(())
}

impl Submission {
    /// Checks every box (named on failure as box `index` of sample `key` in `path`): `sample_token` equals its
    /// key, all numbers finite, sizes > 0, a non-zero quaternion, a known attribute, at most 500 boxes per
    /// sample, and no sample key twice.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let mut seen = std::collections::HashSet::with_capacity(self.results.0.len());
        for (key, boxes) in &self.results.0 {
            if !seen.insert(key.as_str()) {
                return Err(Error::BadBox {
                    path: path.to_path_buf(),
                    sample_token: key.clone(),
                    index: 0,
                    reason: "the sample appears twice in results".into(),
                });
            }
            if boxes.len() > MAX_BOXES_PER_SAMPLE {
                return Err(Error::TooManyBoxes {
                    path: path.to_path_buf(),
                    sample_token: key.clone(),
                    count: boxes.len(),
                    max: MAX_BOXES_PER_SAMPLE,
                });
            }
            for (i, b) in boxes.iter().enumerate() {
                check_box(path, key, i, b)?;
            }
        }
        Ok(())
    }

    /// Number of boxes over all samples.
    pub fn num_boxes(&self) -> usize {
        self.results.0.iter().map(|(_, b)| b.len()).sum()
    }
}

/// Reads and validates a results file (see [`Submission::validate`]). JSON errors carry line and column.
pub fn read_results(path: &Path) -> Result<Submission> {
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_results(&bytes, path)
}

/// Parses and validates the bytes of a results file (`path` names it in errors), as [`read_results`] does.
///
/// Non-finite numbers cannot be written in JSON and a number beyond the `f64` range is a JSON error, so every
/// box value is finite after parsing; [`Submission::validate`] still refuses a non-finite value (and any
/// other invalid box) by name, for submissions built in memory. Nesting deeper than serde_json's recursion
/// limit (128) is a JSON error, not a stack overflow.
pub fn parse_results(bytes: &[u8], path: &Path) -> Result<Submission> {
    let sub: Submission = serde_json::from_slice(bytes).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    sub.validate(path)?;
    Ok(sub)
}

/// Writes a results file atomically after [`Submission::validate`], so it never holds `null` or `NaN` (which
/// serde_json would write for a non-finite float, and which the devkit refuses).
pub fn write_results(path: &Path, submission: &Submission) -> Result<()> {
    submission.validate(path)?;
    write_atomic(path, |w| {
        serde_json::to_writer(&mut *w, submission).map_err(std::io::Error::other)?;
        w.write_all(b"\n")
    })?;
    Ok(())
}
