//! Evaluation boxes and the devkit's loading and filtering (`eval/common/loaders.py`): ground truth from an
//! opened dataset, predictions from a [`Submission`], matched to a split, with the class-range, point-count and
//! bicycle-rack filters.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use calico_data::DetectionClass;
use calico_data::nuscenes::tables::ATTRIBUTE_NAMES;
use calico_data::nuscenes::{LIDAR_CHANNEL, NuScenes, Split};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::error::{Error, Result};
use crate::submission::{PredictedBox, Submission};

/// Category name of the boxes used only to filter bicycles and motorcycles.
pub const BICYCLE_RACK: &str = "static_object.bicycle_rack";

/// One box as the metrics see it (a `DetectionBox` of the devkit), global frame.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalBox {
    /// Centre (m).
    pub translation: [f64; 3],
    /// `[w, l, h]` (m).
    pub size: [f64; 3],
    /// Rotation `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// `[vx, vy]` (m/s); NaN for ground truth without a velocity estimate.
    pub velocity: [f64; 2],
    /// Benchmark class.
    pub class: DetectionClass,
    /// Confidence (`-1` for ground truth).
    pub score: f64,
    /// Attribute: 0 for `""`, `1 + position` in [`ATTRIBUTE_NAMES`] otherwise.
    pub attribute: u8,
    /// LiDAR + radar points (`-1` for predictions unless the file gives `num_pts`).
    pub num_pts: i64,
    /// xy distance to the ego pose of the sample's LIDAR_TOP keyframe (m).
    pub ego_dist_m: f64,
}

/// The ground truth and predictions of one sample.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleBoxes {
    /// The sample token.
    pub token: String,
    /// Ground truth, in `sample['anns']` order (annotation table order).
    pub gt: Vec<EvalBox>,
    /// Predictions, in results-file order.
    pub pred: Vec<EvalBox>,
}

/// What the metrics run on: samples in the devkit's flattening order, boxes filtered.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EvalSet {
    /// One entry per sample of the split.
    pub samples: Vec<SampleBoxes>,
}

/// Counts of boxes through the filters, as the devkit prints them (total, after distance, after points, after
/// bike racks).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FilterCounts {
    /// Boxes loaded.
    pub total: usize,
    /// After `ego_dist < class range`.
    pub after_distance: usize,
    /// After dropping `num_pts == 0`.
    pub after_points: usize,
    /// After dropping bicycles and motorcycles centred in a bicycle rack.
    pub after_bike_racks: usize,
}

/// Attribute code of a name (see [`EvalBox::attribute`]); `None` for an unknown name.
pub fn attribute_code(name: &str) -> Option<u8> {
    if name.is_empty() {
        return Some(0);
    }
    ATTRIBUTE_NAMES
        .iter()
        .position(|a| *a == name)
        .map(|p| p as u8 + 1)
}

/// `quaternion_yaw`: atan2 of the rotated +x axis (scale-free, so the quaternion need not be unit).
pub fn yaw_of(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (x * y + w * z)).atan2(w * w + x * x - y * y - z * z)
}

/// A bicycle rack as `points_in_box` uses it: corner 0 and the three edge vectors from it.
#[derive(Debug, Clone, Copy)]
struct Rack {
    p1: Vector3<f64>,
    edges: [Vector3<f64>; 3],
}

impl Rack {
    fn new(translation: [f64; 3], size_wlh: [f64; 3], rotation: [f64; 4]) -> Rack {
        let [w, x, y, z] = rotation;
        let r = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)).to_rotation_matrix();
        let c = Vector3::from(translation);
        let [bw, bl, bh] = size_wlh;
        let corner =
            |sx: f64, sy: f64, sz: f64| r * Vector3::new(sx * bl / 2.0, sy * bw / 2.0, sz * bh / 2.0) + c;
        let p1 = corner(1.0, 1.0, 1.0);
        let edges = [
            corner(-1.0, 1.0, 1.0) - p1,
            corner(1.0, -1.0, 1.0) - p1,
            corner(1.0, 1.0, -1.0) - p1,
        ];
        Rack { p1, edges }
    }

    /// `points_in_box` (inclusive on every face).
    fn contains(&self, point: [f64; 3]) -> bool {
        let v = Vector3::from(point) - self.p1;
        self.edges.iter().all(|e| {
            let d = e.dot(&v);
            0.0 <= d && d <= e.dot(e)
        })
    }
}

/// `filter_eval_boxes` for one sample: class range (strict `<`), then `num_pts != 0`, then bicycles and
/// motorcycles whose centre lies in a rack.
fn filter_sample(boxes: &mut Vec<EvalBox>, racks: &[Rack], counts: &mut FilterCounts) {
    counts.total += boxes.len();
    boxes.retain(|b| b.ego_dist_m < f64::from(b.class.range_m()));
    counts.after_distance += boxes.len();
    boxes.retain(|b| b.num_pts != 0);
    counts.after_points += boxes.len();
    boxes.retain(|b| {
        !matches!(b.class, DetectionClass::Bicycle | DetectionClass::Motorcycle)
            || !racks.iter().any(|r| r.contains(b.translation))
    });
    counts.after_bike_racks += boxes.len();
}

fn ego_dist(translation: [f64; 3], ego: [f64; 3]) -> f64 {
    let (dx, dy) = (translation[0] - ego[0], translation[1] - ego[1]);
    (dx * dx + dy * dy).sqrt()
}

fn pred_box(b: &PredictedBox, ego: [f64; 3]) -> EvalBox {
    EvalBox {
        translation: b.translation,
        size: b.size,
        rotation: b.rotation,
        velocity: b.velocity,
        class: b.detection_name,
        score: b.detection_score,
        attribute: attribute_code(&b.attribute_name).unwrap_or(0),
        num_pts: b.num_pts.unwrap_or(-1),
        ego_dist_m: ego_dist(b.translation, ego),
    }
}

/// The sample indexes (table order) of a split, as the devkit selects them.
pub fn split_samples(nusc: &NuScenes, split: &Split) -> Result<Vec<usize>> {
    let names: HashSet<String> = split
        .scene_names(nusc.root(), nusc.version())?
        .into_iter()
        .collect();
    let mut out = Vec::new();
    for i in 0..nusc.tables().sample.len() {
        if names.contains(&nusc.scene_of(i)?.name) {
            out.push(i);
        }
    }
    Ok(out)
}

/// The samples to evaluate, in the devkit's order: the results-file order for an official split (whose sample
/// set must equal the split's), the table order for a `splits.json` split (every split sample must have an
/// entry; entries of other samples are ignored, as the devkit does).
fn ordered_split<'a>(
    nusc: &NuScenes,
    split: &Split,
    sub: &'a Submission,
    path: &Path,
) -> Result<Vec<(usize, &'a [PredictedBox])>> {
    let samples = split_samples(nusc, split)?;
    let mismatch = |reason: String| Error::SplitMismatch {
        path: path.to_path_buf(),
        split: split.name().to_string(),
        reason,
    };
    if samples.is_empty() {
        return Err(mismatch("the split has no samples in this dataset".into()));
    }
    let by_token: HashMap<&str, &[PredictedBox]> = sub
        .results
        .0
        .iter()
        .map(|(t, b)| (t.as_str(), b.as_slice()))
        .collect();
    let tokens = |i: usize| nusc.tables().sample[i].token.as_str();
    for &s in &samples {
        if !by_token.contains_key(tokens(s)) {
            return Err(mismatch(format!(
                "sample {} of the split has no entry",
                tokens(s)
            )));
        }
    }
    if matches!(split, Split::Custom(_)) {
        return Ok(samples.iter().map(|&s| (s, by_token[tokens(s)])).collect());
    }
    let in_split: HashSet<usize> = samples.iter().copied().collect();
    let mut out = Vec::with_capacity(samples.len());
    for (token, boxes) in &sub.results.0 {
        match nusc.sample_index(token) {
            Ok(s) if in_split.contains(&s) => out.push((s, boxes.as_slice())),
            _ => return Err(mismatch(format!("sample {token} is not in the split"))),
        }
    }
    Ok(out)
}

/// Per-annotation facts the loader needs, resolved once from the tables.
struct GtTables {
    sample_anns: Vec<Vec<usize>>,
    category: Vec<String>,
    attribute: Vec<u8>,
}

fn gt_tables(nusc: &NuScenes) -> Result<GtTables> {
    let t = nusc.tables();
    let cats: HashMap<&str, &str> = t
        .category
        .iter()
        .map(|c| (c.token.as_str(), c.name.as_str()))
        .collect();
    let inst: HashMap<&str, &str> = t
        .instance
        .iter()
        .map(|i| {
            (
                i.token.as_str(),
                cats.get(i.category_token.as_str()).copied().unwrap_or(""),
            )
        })
        .collect();
    let attrs: HashMap<&str, &str> = t
        .attribute
        .iter()
        .map(|a| (a.token.as_str(), a.name.as_str()))
        .collect();
    let mut g = GtTables {
        sample_anns: vec![Vec::new(); t.sample.len()],
        category: Vec::with_capacity(t.sample_annotation.len()),
        attribute: Vec::with_capacity(t.sample_annotation.len()),
    };
    for (i, a) in t.sample_annotation.iter().enumerate() {
        g.sample_anns[nusc.sample_index(&a.sample_token)?].push(i);
        g.category.push(
            inst.get(a.instance_token.as_str())
                .copied()
                .unwrap_or("")
                .to_string(),
        );
        let name = a
            .attribute_tokens
            .first()
            .and_then(|tok| attrs.get(tok.as_str()).copied());
        let code = name
            .map_or(Some(0), attribute_code)
            .ok_or_else(|| Error::BadGroundTruth {
                token: a.token.clone(),
                reason: format!("unknown attribute {name:?}"),
            })?;
        g.attribute.push(code);
    }
    Ok(g)
}

/// Loads ground truth for `split` from `nusc` and the predictions of `sub` (read from `path`, which only names
/// errors), applies the devkit's filters to both, and returns them in the devkit's order with the GT and
/// prediction filter counts.
pub fn load_eval_set(
    nusc: &NuScenes,
    split: &Split,
    sub: &Submission,
    path: &Path,
) -> Result<(EvalSet, FilterCounts, FilterCounts)> {
    let order = ordered_split(nusc, split, sub, path)?;
    let g = gt_tables(nusc)?;
    let t = nusc.tables();
    let (mut gt_counts, mut pred_counts) = (FilterCounts::default(), FilterCounts::default());
    let mut set = EvalSet::default();
    for (s, preds) in order {
        let sd = nusc.keyframe(s, LIDAR_CHANNEL)?;
        let ego: [f64; 3] = nusc.global_from_ego(sd).translation.vector.into();
        let mut gt = Vec::new();
        let mut racks = Vec::new();
        for &ai in &g.sample_anns[s] {
            let a = &t.sample_annotation[ai];
            if g.category[ai] == BICYCLE_RACK {
                racks.push(Rack::new(a.translation, a.size, a.rotation));
            }
            let Some(class) = DetectionClass::from_category(&g.category[ai]) else {
                continue;
            };
            let v = nusc.box_velocity(ai);
            gt.push((
                ai,
                EvalBox {
                    translation: a.translation,
                    size: a.size,
                    rotation: a.rotation,
                    velocity: [v[0], v[1]],
                    class,
                    score: -1.0,
                    attribute: g.attribute[ai],
                    num_pts: i64::from(a.num_lidar_pts) + i64::from(a.num_radar_pts),
                    ego_dist_m: ego_dist(a.translation, ego),
                },
            ));
        }
        let mut gt_boxes: Vec<EvalBox> = gt.iter().map(|(_, b)| b.clone()).collect();
        filter_sample(&mut gt_boxes, &racks, &mut gt_counts);
        if let Some(flat) = gt_boxes.iter().find(|b| b.size.iter().any(|&v| v <= 0.0)) {
            let ai = gt.iter().find(|(_, b)| b == flat).map_or(0, |(ai, _)| *ai);
            return Err(Error::BadGroundTruth {
                token: t.sample_annotation[ai].token.clone(),
                reason: "size must be > 0 in every axis (scale_iou asserts it)".into(),
            });
        }
        let mut pred: Vec<EvalBox> = preds.iter().map(|b| pred_box(b, ego)).collect();
        filter_sample(&mut pred, &racks, &mut pred_counts);
        set.samples.push(SampleBoxes {
            token: t.sample[s].token.clone(),
            gt: gt_boxes,
            pred,
        });
    }
    Ok((set, gt_counts, pred_counts))
}

impl EvalSet {
    /// The same set with only the boxes (GT and predictions) whose ego distance lies in `[min_m, max_m)`.
    pub fn restricted_to_distance(&self, min_m: f64, max_m: f64) -> EvalSet {
        let keep = |b: &&EvalBox| b.ego_dist_m >= min_m && b.ego_dist_m < max_m;
        EvalSet {
            samples: self
                .samples
                .iter()
                .map(|s| SampleBoxes {
                    token: s.token.clone(),
                    gt: s.gt.iter().filter(keep).cloned().collect(),
                    pred: s.pred.iter().filter(keep).cloned().collect(),
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rack_containment_is_inclusive_and_rotated() {
        // A 2 m long (x), 1 m wide, 1 m high rack at the origin, rotated 90° about z: it spans |x| <= 0.5 and
        // |y| <= 1 after rotation.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let rack = Rack::new([0.0, 0.0, 0.0], [1.0, 2.0, 1.0], [h, 0.0, 0.0, h]);
        assert!(rack.contains([0.0, 0.9, 0.0]));
        assert!(!rack.contains([0.9, 0.0, 0.0]));
        assert!(!rack.contains([0.0, 0.0, 0.6]), "z counts");
        let axis = Rack::new([0.0, 0.0, 0.0], [1.0, 2.0, 1.0], [1.0, 0.0, 0.0, 0.0]);
        assert!(axis.contains([1.0, 0.5, 0.5]), "faces are inclusive");
    }

    #[test]
    fn yaw_and_attributes() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((yaw_of([h, 0.0, 0.0, h]) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((yaw_of([2.0, 0.0, 0.0, 0.0])).abs() < 1e-12);
        assert_eq!(attribute_code(""), Some(0));
        assert_eq!(attribute_code("vehicle.moving"), Some(6));
        assert_eq!(attribute_code("nope"), None);
    }
}
