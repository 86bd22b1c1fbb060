//! Cluster filters of semantic pooling (docs/method.md §3.2 step 3): a cluster is dropped when any test
//! fails.
//!
//! All tests use the cluster's points in the LiDAR frame: the ego test and the z tests use coordinate maxima,
//! the thinness test the minimum-area rectangle of the (x, y) points (rotating calipers on the convex hull),
//! the area tests the convex hull's area (as shapely's `MultiPoint(...).convex_hull.area` in the development
//! code).

use serde::{Deserialize, Serialize};

/// How the ego filter reads "within 1.5 m of the ego".
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EgoExclusion {
    /// The development code as written: drop when `max|y| < h` **or** `max|x| < h`. This also drops every
    /// cluster lying entirely inside the strip `|x| < h` or the strip `|y| < h` (docs/method.md §3.2 step 3 keeps
    /// it for fidelity).
    AsWritten,
    /// What was probably meant: drop when `max|x| < h` **and** `max|y| < h` (the cluster lies in the ego box).
    EgoBox,
    /// No ego test.
    Off,
}

/// Why a cluster was dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejection {
    /// Within the ego exclusion.
    Ego,
    /// Highest point below `min_top_z_m`.
    TooLow,
    /// Highest point above `max_top_z_m`.
    TooHigh,
    /// Minimum-area rectangle degenerate or with a short/long side ratio below `min_aspect_ratio`.
    Thin,
    /// Convex-hull area below `min_hull_area_m2`.
    TooSmall,
    /// Convex-hull area above `max_hull_area_m2`.
    TooLarge,
}

impl Rejection {
    /// All reasons, in the order they are tested.
    pub const ALL: [Rejection; 6] = [
        Rejection::Ego,
        Rejection::TooLow,
        Rejection::TooHigh,
        Rejection::Thin,
        Rejection::TooSmall,
        Rejection::TooLarge,
    ];

    /// Position in [`Rejection::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// The cluster filters (drop a cluster when any test fails).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentFilter {
    /// Ego test variant.
    pub ego: EgoExclusion,
    /// Half extent of the ego exclusion (1.5 m).
    pub ego_half_extent_m: f32,
    /// Drop when the highest point is below this (−1.841 + 0.25 = −1.591 m, "too low").
    pub min_top_z_m: f32,
    /// Drop when the highest point is above this (3.0 m, "too high").
    pub max_top_z_m: f32,
    /// Drop when the shorter/longer side of the minimum-area rectangle is below this, or the longer side is
    /// 0 (0.1, "too thin").
    pub min_aspect_ratio: f32,
    /// Drop when the convex-hull area is below this (0.25 m²).
    pub min_hull_area_m2: f32,
    /// Drop when the convex-hull area is above this (20 m²).
    pub max_hull_area_m2: f32,
}

impl SegmentFilter {
    /// The development code's thresholds (docs/method.md §3.2), ego test as written.
    pub fn nuscenes() -> Self {
        Self {
            ego: EgoExclusion::AsWritten,
            ego_half_extent_m: 1.5,
            min_top_z_m: -1.841 + 0.25,
            max_top_z_m: 3.0,
            min_aspect_ratio: 0.1,
            min_hull_area_m2: 0.25,
            max_hull_area_m2: 20.0,
        }
    }

    /// No test at all (every cluster kept).
    pub fn off() -> Self {
        Self {
            ego: EgoExclusion::Off,
            ego_half_extent_m: 0.0,
            min_top_z_m: f32::NEG_INFINITY,
            max_top_z_m: f32::INFINITY,
            min_aspect_ratio: 0.0,
            min_hull_area_m2: 0.0,
            max_hull_area_m2: f32::INFINITY,
        }
    }

    /// Tests one cluster. Returns the first failed test, or None to keep it.
    pub fn check(&self, points: &[[f32; 3]], scratch: &mut HullScratch) -> Option<Rejection> {
        let (mut ax, mut ay, mut top) = (0.0f32, 0.0f32, f32::NEG_INFINITY);
        for p in points {
            ax = ax.max(p[0].abs());
            ay = ay.max(p[1].abs());
            top = top.max(p[2]);
        }
        let h = self.ego_half_extent_m;
        let ego = match self.ego {
            EgoExclusion::AsWritten => ay < h || ax < h,
            EgoExclusion::EgoBox => ax < h && ay < h,
            EgoExclusion::Off => false,
        };
        if ego {
            return Some(Rejection::Ego);
        }
        if top < self.min_top_z_m {
            return Some(Rejection::TooLow);
        }
        if top > self.max_top_z_m {
            return Some(Rejection::TooHigh);
        }
        scratch.points.clear();
        scratch
            .points
            .extend(points.iter().map(|p| [p[0] as f64, p[1] as f64]));
        convex_hull(&mut scratch.points, &mut scratch.hull);
        let hull = &scratch.hull;
        let [short, long] = min_area_rect_sides(hull);
        if long == 0.0 || short / long < self.min_aspect_ratio as f64 {
            return Some(Rejection::Thin);
        }
        let area = polygon_area(hull);
        if area < self.min_hull_area_m2 as f64 {
            return Some(Rejection::TooSmall);
        }
        if area > self.max_hull_area_m2 as f64 {
            return Some(Rejection::TooLarge);
        }
        None
    }
}

/// Reusable buffers of [`SegmentFilter::check`].
#[derive(Debug, Default)]
pub struct HullScratch {
    points: Vec<[f64; 2]>,
    hull: Vec<[f64; 2]>,
}

#[inline]
fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// The convex hull of `pts` into `hull`, counter-clockwise, without collinear or repeated vertices
/// (Andrew's monotone chain; `pts` is sorted in place). One point gives one vertex; collinear input gives its
/// two end points.
pub fn convex_hull(pts: &mut [[f64; 2]], hull: &mut Vec<[f64; 2]>) {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    hull.clear();
    let mut last: Option<[f64; 2]> = None;
    let mut distinct = 0;
    for &p in pts.iter() {
        if last != Some(p) {
            distinct += 1;
            last = Some(p);
        }
    }
    if distinct < 3 {
        hull.extend(pts.first().copied());
        if distinct == 2 {
            hull.extend(pts.last().copied());
        }
        return;
    }
    for &p in pts.iter() {
        while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(p);
    }
    let lower = hull.len() + 1;
    for &p in pts.iter().rev().skip(1) {
        while hull.len() >= lower && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(p);
    }
    hull.pop();
}

/// Area of a simple polygon (shoelace formula).
pub fn polygon_area(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    if n < 3 {
        return 0.0;
    }
    let mut s = 0.0;
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        s += a[0] * b[1] - a[1] * b[0];
    }
    s.abs() / 2.0
}

/// Sides `[shorter, longer]` of the minimum-area enclosing rectangle of a convex CCW polygon (rotating
/// calipers: one side of the optimum lies on a hull edge, and the three other support points move monotonically).
pub fn min_area_rect_sides(hull: &[[f64; 2]]) -> [f64; 2] {
    let n = hull.len();
    match n {
        0 | 1 => return [0.0, 0.0],
        2 => {
            let d = ((hull[1][0] - hull[0][0]).powi(2) + (hull[1][1] - hull[0][1]).powi(2)).sqrt();
            return [0.0, d];
        }
        _ => {}
    }
    let dot = |u: [f64; 2], p: [f64; 2]| u[0] * p[0] + u[1] * p[1];
    let (mut right, mut top, mut left) = (0usize, 0usize, 0usize);
    let mut best = (f64::INFINITY, [0.0, 0.0]);
    for i in 0..n {
        let (a, b) = (hull[i], hull[(i + 1) % n]);
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        let u = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
        let v = [-u[1], u[0]];
        let neg_u = [-u[0], -u[1]];
        if i == 0 {
            right = argmax(hull, |p| dot(u, p));
            top = argmax(hull, |p| dot(v, p));
            left = argmax(hull, |p| dot(neg_u, p));
        } else {
            right = advance(hull, right, |p| dot(u, p));
            top = advance(hull, top, |p| dot(v, p));
            left = advance(hull, left, |p| dot(neg_u, p));
        }
        let width = dot(u, hull[right]) - dot(u, hull[left]);
        let height = dot(v, hull[top]) - dot(v, a);
        let area = width * height;
        if area < best.0 {
            best = (area, [width.min(height), width.max(height)]);
        }
    }
    best.1
}

fn argmax(hull: &[[f64; 2]], f: impl Fn([f64; 2]) -> f64) -> usize {
    let mut best = 0;
    for i in 1..hull.len() {
        if f(hull[i]) > f(hull[best]) {
            best = i;
        }
    }
    best
}

/// Moves `i` forward (CCW) while that does not decrease `f`, at most one lap.
fn advance(hull: &[[f64; 2]], mut i: usize, f: impl Fn([f64; 2]) -> f64) -> usize {
    let n = hull.len();
    for _ in 0..n {
        let j = (i + 1) % n;
        if f(hull[j]) >= f(hull[i]) {
            i = j;
        } else {
            break;
        }
    }
    i
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// O(h^2) reference: every hull edge as a rectangle side.
    fn brute_rect(hull: &[[f64; 2]]) -> f64 {
        let n = hull.len();
        let mut best = f64::INFINITY;
        for i in 0..n {
            let (a, b) = (hull[i], hull[(i + 1) % n]);
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            let u = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
            let v = [-u[1], u[0]];
            let pu: Vec<f64> = hull.iter().map(|p| u[0] * p[0] + u[1] * p[1]).collect();
            let pv: Vec<f64> = hull.iter().map(|p| v[0] * p[0] + v[1] * p[1]).collect();
            let w = pu.iter().cloned().fold(f64::MIN, f64::max) - pu.iter().cloned().fold(f64::MAX, f64::min);
            let h = pv.iter().cloned().fold(f64::MIN, f64::max) - pv.iter().cloned().fold(f64::MAX, f64::min);
            best = best.min(w * h);
        }
        best
    }

    #[test]
    fn square_hull_area_and_rectangle() {
        let mut pts = vec![
            [0.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [0.0, 1.0],
            [1.0, 0.5],
            [1.0, 0.0],
            [2.0, 0.0],
        ];
        let mut hull = Vec::new();
        convex_hull(&mut pts, &mut hull);
        assert_eq!(hull.len(), 4);
        assert!((polygon_area(&hull) - 2.0).abs() < 1e-12);
        let [s, l] = min_area_rect_sides(&hull);
        assert!((s - 1.0).abs() < 1e-12 && (l - 2.0).abs() < 1e-12);
    }

    #[test]
    fn filters_follow_the_reference_rules() {
        let f = SegmentFilter::nuscenes();
        let mut hull = HullScratch::default();
        // A car-like footprint 10 m ahead, 1.5 m tall from the ground at -1.84.
        let car: Vec<[f32; 3]> = (0..40)
            .map(|i| {
                [
                    10.0 + (i % 8) as f32 * 0.6,
                    3.0 + (i / 8) as f32 * 0.45,
                    -1.84 + 0.04 * i as f32,
                ]
            })
            .collect();
        assert_eq!(f.check(&car, &mut hull), None);
        // As written, a cluster in the strip |y| < 1.5 is dropped even far ahead; the ego box keeps it.
        let ahead: Vec<[f32; 3]> = car.iter().map(|p| [p[0], p[1] - 3.9, p[2]]).collect();
        assert_eq!(f.check(&ahead, &mut hull), Some(Rejection::Ego));
        let ego_box = SegmentFilter {
            ego: EgoExclusion::EgoBox,
            ..f.clone()
        };
        assert_eq!(ego_box.check(&ahead, &mut hull), None);
        let low: Vec<[f32; 3]> = car.iter().map(|p| [p[0], p[1], -1.7]).collect();
        assert_eq!(f.check(&low, &mut hull), Some(Rejection::TooLow));
        let high: Vec<[f32; 3]> = car.iter().map(|p| [p[0], p[1], p[2] + 3.5]).collect();
        assert_eq!(f.check(&high, &mut hull), Some(Rejection::TooHigh));
        let thin: Vec<[f32; 3]> = (0..20)
            .map(|i| [10.0 + i as f32 * 0.4, 5.0 + (i % 2) as f32 * 0.05, 0.0])
            .collect();
        assert_eq!(f.check(&thin, &mut hull), Some(Rejection::Thin));
        let small: Vec<[f32; 3]> = car
            .iter()
            .map(|p| [10.0 + (p[0] - 10.0) * 0.1, 3.0 + (p[1] - 3.0) * 0.1, 0.0])
            .collect();
        assert_eq!(f.check(&small, &mut hull), Some(Rejection::TooSmall));
        let large: Vec<[f32; 3]> = car
            .iter()
            .map(|p| [10.0 + (p[0] - 10.0) * 3.0, 3.0 + (p[1] - 3.0) * 3.0, 0.0])
            .collect();
        assert_eq!(f.check(&large, &mut hull), Some(Rejection::TooLarge));
    }

    proptest! {
        #[test]
        fn calipers_match_brute_force(pts in prop::collection::vec((-10.0f64..10.0, -10.0f64..10.0), 3..60)) {
            let mut pts: Vec<[f64; 2]> = pts.iter().map(|&(x, y)| [x, y]).collect();
            let mut hull = Vec::new();
            convex_hull(&mut pts, &mut hull);
            prop_assume!(hull.len() >= 3);
            let [s, l] = min_area_rect_sides(&hull);
            let b = brute_rect(&hull);
            prop_assert!((s * l - b).abs() <= 1e-9 * b.max(1.0), "calipers {} brute {}", s * l, b);
            prop_assert!(s * l >= polygon_area(&hull) - 1e-9);
        }
    }
}
