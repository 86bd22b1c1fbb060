//! How well semantic-pooling regions match the ground-truth boxes of a keyframe: box recall and region
//! purity, the measure `cargo xtask pool` reports for a dataset with labels.
//!
//! A point belongs to the first box that contains it. A region's purity is the share of its points in its most
//! common box (0 when most of its points are in no box). A box with at least [`MIN_BOX_POINTS`] points is
//! recalled when some region has it as its most common box and holds at least [`RECALL_SHARE`] of the box's
//! points.

use calico_geometry::Box3d;
use nalgebra::Point3;
use serde::Serialize;

/// Boxes with fewer points than this are not scored for recall.
pub const MIN_BOX_POINTS: usize = 5;

/// The share of a box's points one region must hold for the box to count as recalled.
pub const RECALL_SHARE: f64 = 0.5;

/// The regions of one keyframe scored against its boxes; scores of several keyframes add up with
/// `+`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct RegionScore {
    /// Boxes with at least [`MIN_BOX_POINTS`] points.
    pub boxes: usize,
    /// Of those, boxes recalled by a region.
    pub recalled: usize,
    /// Sum of the purities of the regions.
    pub purity_sum: f64,
    /// Regions (ids `0..=max`; pooling numbers them without gaps).
    pub regions: usize,
}

impl std::ops::Add for RegionScore {
    type Output = RegionScore;

    /// The sum of two scores (of two keyframes).
    fn add(self, other: RegionScore) -> RegionScore {
        RegionScore {
            boxes: self.boxes + other.boxes,
            recalled: self.recalled + other.recalled,
            purity_sum: self.purity_sum + other.purity_sum,
            regions: self.regions + other.regions,
        }
    }
}

impl RegionScore {
    /// Recalled boxes over scored boxes (`None` without a scored box).
    pub fn recall(&self) -> Option<f64> {
        (self.boxes > 0).then(|| self.recalled as f64 / self.boxes as f64)
    }

    /// Mean purity of the regions (`None` without a region).
    pub fn mean_purity(&self) -> Option<f64> {
        (self.regions > 0).then(|| self.purity_sum / self.regions as f64)
    }
}

/// Scores the region ids `regions` (one per point, -1 semantic-less) of the points `points` against `boxes`.
pub fn score_regions(points: &[Point3<f32>], regions: &[i32], boxes: &[Box3d]) -> RegionScore {
    let nb = boxes.len();
    let k = regions
        .iter()
        .copied()
        .max()
        .map_or(0, |m| (m + 1).max(0) as usize);
    let mut box_points = vec![0usize; nb];
    // counts[r * (nb + 1) + b]: points of region r in box b (b = nb: in no box).
    let mut counts = vec![0usize; k * (nb + 1)];
    for (p, &r) in points.iter().zip(regions) {
        let b = boxes.iter().position(|bx| bx.contains(p)).unwrap_or(nb);
        if b < nb {
            box_points[b] += 1;
        }
        if r >= 0 {
            counts[r as usize * (nb + 1) + b] += 1;
        }
    }
    let mut recalled = vec![false; nb];
    let mut purity_sum = 0.0;
    for row in counts.chunks(nb + 1) {
        let total: usize = row.iter().sum();
        if total == 0 {
            continue;
        }
        let (best, best_n) = row[..nb]
            .iter()
            .copied()
            .enumerate()
            .max_by_key(|&(_, c)| c)
            .unwrap_or((0, 0));
        purity_sum += best_n as f64 / total as f64;
        if best_n > 0 && best_n as f64 >= RECALL_SHARE * box_points[best] as f64 {
            recalled[best] = true;
        }
    }
    let eligible: Vec<usize> = (0..nb).filter(|&b| box_points[b] >= MIN_BOX_POINTS).collect();
    RegionScore {
        boxes: eligible.len(),
        recalled: eligible.iter().filter(|&&b| recalled[b]).count(),
        purity_sum,
        regions: k,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_region_covering_a_box_recalls_it_and_a_mixed_region_is_impure() {
        let car = Box3d::new(Point3::new(10.0, 0.0, 1.0), [2.0, 4.0, 2.0], 0.0);
        let far = Box3d::new(Point3::new(-20.0, 0.0, 1.0), [2.0, 4.0, 2.0], 0.0);
        let mut points = Vec::new();
        let mut regions = Vec::new();
        for i in 0..6 {
            points.push(Point3::new(10.0 + 0.1 * i as f32, 0.0, 1.0));
            regions.push(0);
        }
        // Region 1: two points of the far box and two in no box (purity 1/2, and 2 of its 2 points: recalled,
        // but the far box has 2 < 5 points, so it is not scored).
        for x in [-20.0, -20.2, 0.0, 1.0] {
            points.push(Point3::new(x, 0.0, 1.0));
            regions.push(1);
        }
        points.push(Point3::new(5.0, 5.0, 0.0));
        regions.push(-1);
        let s = score_regions(&points, &regions, &[car, far]);
        assert_eq!((s.boxes, s.recalled, s.regions), (1, 1, 2));
        assert!((s.purity_sum - 1.5).abs() < 1e-12);
        assert_eq!(s.recall(), Some(1.0));
        assert_eq!(s.mean_purity(), Some(0.75));
        // Split the car over two regions of three points each: each holds half: still recalled (>= 1/2).
        let split: Vec<i32> = regions
            .iter()
            .enumerate()
            .map(|(i, &r)| if i < 3 { 2 } else { r })
            .collect();
        assert_eq!(score_regions(&points, &split, &[car, far]).recalled, 1);
        let none = score_regions(&points, &vec![-1; points.len()], &[car]);
        assert_eq!((none.boxes, none.recalled, none.mean_purity()), (1, 0, None));
        assert_eq!((s + none).boxes, 2);
    }
}
