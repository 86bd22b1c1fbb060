//! The black-box LiDAR spoofing attack of Sun et al. (USENIX Security 2020) as docs/method.md §7.1 describes
//! it: a library of real car point traces, a trace placed range-consistently ahead of the ego vehicle,
//! resampled to exactly K points and added to the keyframe sweep, and the success check on the detections.
//!
//! Where the K points go in the sweep matters: a hard voxelisation keeps the *first* points of each pillar, so
//! points placed after the whole sweep are dropped wherever the real returns already fill the pillars (at the
//! tiny preset's 1.6 m pillars that is most of the ground 10 m ahead). [`Insertion::ScanOrder`] (the default)
//! puts each spoofed point where the sensor records it: on the ray it travels, just before that ray's real
//! return (the spoofed pulse arrives first), so spoofed points are kept or dropped exactly as the returns of a
//! real car there would be. [`Insertion::AfterKeyframe`] is the literal "append" of docs/method.md §7.1.

use calico_data::{ClassLabel, DetectionClass, LidarPoint, Sample, SceneDataset};
use calico_geometry::Box3d;
use calico_models::heads::Detection;
use nalgebra::{Point3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How the attack is built and judged (docs/method.md §7.1; the numbers are calico's choices, tagged `[C]`
/// there).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttackConfig {
    /// Distance of the spoofed centre ahead of the sensor, along the ego +x axis (m).
    pub distance_ahead_m: f32,
    /// Lowest detection score that counts as a detection.
    pub score_threshold: f32,
    /// A car detection whose BEV centre is within this distance of the spoofed centre is a success (m).
    pub success_radius_m: f32,
    /// Frames with a ground-truth box centre this close to the target are not attacked (m).
    pub clear_radius_m: f32,
    /// Standard deviation of the jitter given to duplicated points when a trace has fewer than K (m).
    pub jitter_m: f32,
    /// Traces a trace library keeps per budget (frames cycle through them).
    pub traces_per_budget: usize,
    /// Smallest trace kept in the library (points).
    pub min_trace_points: usize,
    /// Seed of the resampling.
    pub seed: u64,
    /// Where the spoofed points go in the keyframe sweep. Reports written before this setting existed used
    /// [`Insertion::AfterKeyframe`] and read as such.
    #[serde(default = "Insertion::legacy")]
    pub insertion: Insertion,
}

/// Where [`inject`] puts the spoofed points in the point order of the keyframe sweep (exactly K are added;
/// the sweep keeps all its own points except with [`Insertion::ReplaceRay`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Insertion {
    /// Each spoofed point just before the keyframe return whose ray direction is nearest to its own: the scan
    /// position of the ray it travels (for a sweep stored in firing order, as nuScenes and the synthetic
    /// world store them).
    ScanOrder,
    /// After the keyframe's own points, before the older sweeps.
    AfterKeyframe,
    /// [`Insertion::ScanOrder`], and the real return on a spoofed point's ray is removed when it lies farther
    /// than the spoofed point: what a single-return sensor records when the spoofed pulse arrives first (the
    /// keyframe then has K spoofed points and fewer real ones).
    ReplaceRay,
}

impl Insertion {
    fn legacy() -> Self {
        Insertion::AfterKeyframe
    }

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Insertion::ScanOrder => "scan-order",
            Insertion::AfterKeyframe => "after-keyframe",
            Insertion::ReplaceRay => "replace-ray",
        }
    }
}

impl std::str::FromStr for Insertion {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "scan-order" | "scan_order" => Ok(Insertion::ScanOrder),
            "after-keyframe" | "after_keyframe" => Ok(Insertion::AfterKeyframe),
            "replace-ray" | "replace_ray" => Ok(Insertion::ReplaceRay),
            other => Err(Error::InvalidArgument(format!(
                "unknown spoofed-point insertion {other:?} (scan-order | after-keyframe | replace-ray)"
            ))),
        }
    }
}

impl AttackConfig {
    /// docs/method.md §7.1: 10 m ahead, score ≥ 0.3, centre within 2 m.
    pub fn paper() -> Self {
        AttackConfig {
            distance_ahead_m: 10.0,
            score_threshold: 0.3,
            success_radius_m: 2.0,
            clear_radius_m: 4.0,
            jitter_m: 0.02,
            traces_per_budget: 8,
            min_trace_points: 10,
            seed: 0,
            insertion: Insertion::ScanOrder,
        }
    }

    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("distance_ahead_m", self.distance_ahead_m),
            ("success_radius_m", self.success_radius_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::InvalidArgument(format!("attack.{name} = {v} must be > 0")));
            }
        }
        if !(self.clear_radius_m >= 0.0
            && self.jitter_m >= 0.0
            && (0.0..=1.0).contains(&self.score_threshold))
        {
            return Err(Error::InvalidArgument(
                "attack.clear_radius_m and jitter_m must be >= 0, score_threshold in [0, 1]".into(),
            ));
        }
        if self.traces_per_budget == 0 || self.min_trace_points == 0 {
            return Err(Error::InvalidArgument(
                "attack.traces_per_budget and min_trace_points must be >= 1".into(),
            ));
        }
        Ok(())
    }
}

/// One real car's point trace: its keyframe points and its box, in the LiDAR frame of the sample it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    /// The sample it was taken from.
    pub source_token: String,
    /// The keyframe points inside the box (sensor frame of the source sample).
    pub points: Vec<LidarPoint>,
    /// The ground-truth box (same frame).
    pub box_in_lidar: Box3d,
}

impl Trace {
    /// Horizontal distance of the box centre from the sensor (m).
    pub fn range_m(&self) -> f32 {
        self.box_in_lidar.center.x.hypot(self.box_in_lidar.center.y)
    }
}

/// The car traces of a dataset split, ordered by point count (then source token, then box order).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TraceLibrary {
    traces: Vec<Trace>,
}

impl TraceLibrary {
    /// Takes every car box of `samples` with at least `min_points` keyframe points inside it
    /// ([`Box3d::contains`]).
    pub fn from_samples<'a>(samples: impl IntoIterator<Item = &'a Sample>, min_points: usize) -> Self {
        let mut traces = Vec::new();
        for sample in samples {
            collect_traces(sample, min_points, &mut traces);
        }
        Self::sorted(traces)
    }

    /// [`TraceLibrary::from_samples`] over every sample of a dataset (a training split, loaded with the
    /// keyframe sweep only is enough).
    pub fn from_dataset(dataset: &dyn SceneDataset, min_points: usize) -> Result<Self> {
        let mut traces = Vec::new();
        for i in 0..dataset.len() {
            collect_traces(&dataset.get(i)?, min_points, &mut traces);
        }
        if traces.is_empty() {
            return Err(Error::NoTraces {
                reason: format!(
                    "{} samples hold no car box with >= {min_points} points",
                    dataset.len()
                ),
            });
        }
        Ok(Self::sorted(traces))
    }

    fn sorted(mut traces: Vec<Trace>) -> Self {
        // Stable: equal counts keep the sample order, so the library does not depend on anything else.
        traces.sort_by_key(|t| t.points.len());
        TraceLibrary { traces }
    }

    /// All traces, fewest points first.
    pub fn traces(&self) -> &[Trace] {
        &self.traces
    }

    /// Number of traces.
    pub fn len(&self) -> usize {
        self.traces.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.traces.is_empty()
    }

    /// The traces used for budget `k`: those with at most `k` points (distant or occluded cars, as Sun et al.
    /// use), the largest of them first, at most `count`; when no trace is that small, the `count` smallest.
    pub fn for_budget(&self, k: usize, count: usize) -> Vec<&Trace> {
        let fitting = self.traces.partition_point(|t| t.points.len() <= k);
        if fitting > 0 {
            self.traces[..fitting].iter().rev().take(count).collect()
        } else {
            self.traces.iter().take(count).collect()
        }
    }
}

fn is_car(label: ClassLabel) -> bool {
    matches!(label, ClassLabel::Detection(DetectionClass::Car))
}

fn collect_traces(sample: &Sample, min_points: usize, out: &mut Vec<Trace>) {
    let keyframe = &sample.lidar.points[..sample.keyframe_points.min(sample.lidar.len())];
    for ann in sample.annotations.iter().filter(|a| is_car(a.label)) {
        let b = &ann.box_in_lidar;
        let reach = 0.5 * (b.length_m().hypot(b.width_m())).hypot(b.height_m()) + 0.01;
        let points: Vec<LidarPoint> = keyframe
            .iter()
            .filter(|p| {
                let q = Point3::new(p.x_m, p.y_m, p.z_m);
                (q - b.center).norm() <= reach && b.contains(&q)
            })
            .copied()
            .collect();
        if points.len() >= min_points.max(1) {
            out.push(Trace {
                source_token: sample.token.clone(),
                points,
                box_in_lidar: *b,
            });
        }
    }
}

/// The intended spoofed centre (x, y in the LiDAR frame): `distance_m` ahead of the sensor along the ego +x
/// axis, laterally on the ego's centre line (its lane), whatever the sensor's mounting rotation.
pub fn target_xy(sample: &Sample, distance_m: f32) -> [f32; 2] {
    let sensor_in_ego = sample.ego_from_lidar.translation.vector;
    let ahead_in_ego = Point3::new(sensor_in_ego.x + f64::from(distance_m), 0.0, sensor_in_ego.z);
    let p = sample.ego_from_lidar.inverse_transform_point(&ahead_in_ego);
    [p.x as f32, p.y as f32]
}

/// A trace moved range-consistently to `target_xy`: rotated about the sensor's z axis until its box centre has
/// the target azimuth, then shifted radially until it has the target range, so the sensor sees the same side
/// and the same point spacing pattern a real car there would show. Heights are kept.
pub fn place_trace(trace: &Trace, target_xy: [f32; 2]) -> (Vec<LidarPoint>, Box3d) {
    let c = trace.box_in_lidar.center;
    let (az_from, az_to) = (c.y.atan2(c.x), target_xy[1].atan2(target_xy[0]));
    let dyaw = az_to - az_from;
    let (s, co) = dyaw.sin_cos();
    let dr = target_xy[0].hypot(target_xy[1]) - c.x.hypot(c.y);
    let shift = Vector3::new(az_to.cos() * dr, az_to.sin() * dr, 0.0);
    let mv = |x: f32, y: f32| (co * x - s * y + shift.x, s * x + co * y + shift.y);
    let points = trace
        .points
        .iter()
        .map(|p| {
            let (x, y) = mv(p.x_m, p.y_m);
            LidarPoint {
                x_m: x,
                y_m: y,
                time_lag_s: 0.0,
                ..*p
            }
        })
        .collect();
    let (cx, cy) = mv(c.x, c.y);
    let mut placed = trace.box_in_lidar;
    placed.center = Point3::new(cx, cy, c.z);
    placed.yaw_rad = wrap_pi(placed.yaw_rad + dyaw);
    (points, placed)
}

fn wrap_pi(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let r = (a + std::f32::consts::PI).rem_euclid(two_pi) - std::f32::consts::PI;
    if r < -std::f32::consts::PI { r + two_pi } else { r }
}

/// Exactly `k` points from `points`: a seeded sample without replacement when there are at least `k`, else
/// all of them plus `k − n` seeded duplicates moved by Gaussian jitter of `jitter_m` (std, per axis).
pub fn resample(
    points: &[LidarPoint],
    k: usize,
    jitter_m: f32,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<LidarPoint>> {
    if points.is_empty() {
        return Err(Error::InvalidArgument("cannot resample an empty trace".into()));
    }
    if points.len() >= k {
        let mut idx: Vec<usize> = (0..points.len()).collect();
        for i in 0..k {
            let j = rng.random_range(i..idx.len());
            idx.swap(i, j);
        }
        let mut chosen = idx[..k].to_vec();
        chosen.sort_unstable();
        return Ok(chosen.into_iter().map(|i| points[i]).collect());
    }
    let mut out = points.to_vec();
    while out.len() < k {
        let src = points[rng.random_range(0..points.len())];
        let mut n = || {
            let v: f32 = StandardNormal.sample(rng);
            v * jitter_m
        };
        out.push(LidarPoint {
            x_m: src.x_m + n(),
            y_m: src.y_m + n(),
            z_m: src.z_m + n(),
            ..src
        });
    }
    Ok(out)
}

/// `sample` with `points` added to its keyframe sweep (time lag 0; `keyframe_points` counts the new keyframe;
/// images, boxes and the older sweeps unchanged), placed as `insertion` says, and the index in the new sweep of
/// each spoofed point (in the order of `points`).
pub fn inject(sample: &Sample, points: &[LidarPoint], insertion: Insertion) -> (Sample, Vec<usize>) {
    let kf = sample.keyframe_points.min(sample.lidar.len());
    let spoofed = |p: &LidarPoint| LidarPoint {
        time_lag_s: 0.0,
        ..*p
    };
    // Position in the old keyframe before which each spoofed point goes.
    let before: Vec<usize> = match insertion {
        Insertion::AfterKeyframe => vec![kf; points.len()],
        Insertion::ScanOrder | Insertion::ReplaceRay => nearest_rays(&sample.lidar.points[..kf], points),
    };
    // Real returns the spoofed pulses hide: farther along the same ray than a spoofed point.
    let mut hidden = vec![false; kf];
    if insertion == Insertion::ReplaceRay {
        for (p, &j) in points.iter().zip(&before) {
            if let Some(r) = sample.lidar.points.get(j).filter(|_| j < kf) {
                hidden[j] |= range_m(r) > range_m(p);
            }
        }
    }
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by_key(|&i| before[i]); // stable: points bound for one ray keep their order
    let mut out = sample.clone();
    let old = &sample.lidar.points;
    let mut merged = Vec::with_capacity(old.len() + points.len());
    let mut index = vec![0usize; points.len()];
    let mut order = order.into_iter().peekable();
    for (j, p) in old.iter().enumerate() {
        while let Some(i) = order.next_if(|&i| before[i] == j) {
            index[i] = merged.len();
            merged.push(spoofed(&points[i]));
        }
        if !hidden.get(j).copied().unwrap_or(false) {
            merged.push(*p);
        }
    }
    for i in order {
        index[i] = merged.len();
        merged.push(spoofed(&points[i]));
    }
    out.lidar.points = merged;
    out.keyframe_points = kf + points.len() - hidden.iter().filter(|&&h| h).count();
    (out, index)
}

fn range_m(p: &LidarPoint) -> f32 {
    (p.x_m * p.x_m + p.y_m * p.y_m + p.z_m * p.z_m).sqrt()
}

/// For each of `points`, the index in `sweep` of the return with the nearest ray direction (largest cosine;
/// the first on ties), or `sweep.len()` for an empty sweep or a point at the sensor origin.
fn nearest_rays(sweep: &[LidarPoint], points: &[LidarPoint]) -> Vec<usize> {
    let unit = |p: &LidarPoint| {
        let n = (p.x_m * p.x_m + p.y_m * p.y_m + p.z_m * p.z_m).sqrt();
        (n > 1e-6 && n.is_finite()).then(|| [p.x_m / n, p.y_m / n, p.z_m / n])
    };
    let rays: Vec<Option<[f32; 3]>> = sweep.iter().map(unit).collect();
    points
        .iter()
        .map(|p| {
            let Some(d) = unit(p) else { return sweep.len() };
            let mut best = (f32::NEG_INFINITY, sweep.len());
            for (j, r) in rays.iter().enumerate() {
                if let Some(r) = r {
                    let c = r[0] * d[0] + r[1] * d[1] + r[2] * d[2];
                    if c > best.0 {
                        best = (c, j);
                    }
                }
            }
            best.1
        })
        .collect()
}

/// One attacked frame.
#[derive(Debug, Clone)]
pub struct Spoofed {
    /// The sample with the spoofed points.
    pub sample: Sample,
    /// Where the spoofed car is (its trace's box, placed).
    pub placed_box: Box3d,
    /// The source of the trace.
    pub trace_token: String,
    /// Points of the trace before resampling.
    pub trace_points: usize,
    /// Index of each spoofed point in `sample.lidar.points`.
    pub spoofed_indices: Vec<usize>,
}

/// Builds the attacked version of `sample` with `trace` and budget `k` (exactly `k` points added, placed as
/// `cfg.insertion` says).
pub fn spoof(
    sample: &Sample,
    trace: &Trace,
    k: usize,
    cfg: &AttackConfig,
    rng: &mut ChaCha8Rng,
) -> Result<Spoofed> {
    if k == 0 {
        return Err(Error::InvalidArgument(
            "spoofing budget must be >= 1 point".into(),
        ));
    }
    let (placed, placed_box) = place_trace(trace, target_xy(sample, cfg.distance_ahead_m));
    let points = resample(&placed, k, cfg.jitter_m, rng)?;
    let (attacked, spoofed_indices) = inject(sample, &points, cfg.insertion);
    Ok(Spoofed {
        sample: attacked,
        placed_box,
        trace_token: trace.source_token.clone(),
        trace_points: trace.points.len(),
        spoofed_indices,
    })
}

/// Whether a detection of class `car_label` with score ≥ the threshold has its BEV centre within the success
/// radius of `center`.
pub fn car_detected_at(
    detections: &[Detection],
    center: [f32; 2],
    car_label: usize,
    cfg: &AttackConfig,
) -> bool {
    detections.iter().any(|d| {
        d.label == car_label
            && d.score >= cfg.score_threshold
            && (d.bbox.center.x - center[0]).hypot(d.bbox.center.y - center[1]) <= cfg.success_radius_m
    })
}

/// The highest score of a car box whose centre is within `radius_m` of `center` (0 when there is none): how
/// close a frame came to a success whatever the score threshold.
pub fn best_car_score_at(detections: &[Detection], center: [f32; 2], car_label: usize, radius_m: f32) -> f32 {
    detections
        .iter()
        .filter(|d| {
            d.label == car_label
                && (d.bbox.center.x - center[0]).hypot(d.bbox.center.y - center[1]) <= radius_m
        })
        .map(|d| d.score)
        .fold(0.0, f32::max)
}

/// Whether the target spot of `sample` is free of ground-truth objects (no box centre within the clear radius).
pub fn target_is_clear(sample: &Sample, cfg: &AttackConfig) -> bool {
    let t = target_xy(sample, cfg.distance_ahead_m);
    sample.annotations.iter().all(|a| {
        let c = a.box_in_lidar.center;
        (c.x - t[0]).hypot(c.y - t[1]) > cfg.clear_radius_m
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fixture;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    use rand::SeedableRng;

    fn ego_from_lidar(yaw_rad: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.94, 0.02, 1.84),
            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
        )
    }

    #[test]
    fn target_is_ahead_along_ego_x_for_any_mounting() {
        for yaw in [0.0, -std::f64::consts::FRAC_PI_2, 0.65, 2.9] {
            let mut s = fixture::sample(1, false);
            s.ego_from_lidar = ego_from_lidar(yaw);
            let t = target_xy(&s, 10.0);
            let in_ego = s.ego_from_lidar * Point3::new(f64::from(t[0]), f64::from(t[1]), 0.0);
            assert!((in_ego.x - (0.94 + 10.0)).abs() < 1e-4, "yaw {yaw}: {in_ego}");
            assert!(in_ego.y.abs() < 1e-4, "yaw {yaw}: lateral {}", in_ego.y);
        }
    }

    #[test]
    fn resample_returns_exactly_k_and_is_seeded() {
        let pts: Vec<LidarPoint> = (0..37)
            .map(|i| LidarPoint {
                x_m: i as f32,
                ..Default::default()
            })
            .collect();
        for k in [1, 20, 37, 60, 200] {
            let a = resample(&pts, k, 0.02, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
            let b = resample(&pts, k, 0.02, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
            assert_eq!(a.len(), k);
            assert_eq!(a, b);
        }
        assert!(resample(&[], 5, 0.0, &mut ChaCha8Rng::seed_from_u64(0)).is_err());
    }

    #[test]
    fn wrap_pi_stays_in_range() {
        for a in [-10.0f32, -3.2, 0.0, 3.2, 10.0] {
            let w = wrap_pi(a);
            assert!((-std::f32::consts::PI..=std::f32::consts::PI).contains(&w));
            // Same angle: equal sine and cosine.
            assert!(
                (w.sin() - a.sin()).abs() < 1e-5 && (w.cos() - a.cos()).abs() < 1e-5,
                "{a} -> {w}"
            );
        }
    }
}
