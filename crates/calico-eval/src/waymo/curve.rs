//! The area under a precision/recall curve as `ComputeMeanAveragePrecision` (`metrics_utils.cc`) computes it.

use std::collections::BTreeMap;

/// Slack of the gap test when points are inserted (`kError`).
const RECALL_GAP_SLACK: f32 = 1e-6;

/// AP of one curve given as parallel `precisions` / `recalls` (one point per score cutoff, any order), in `f32`.
///
/// Keeps the best precision per recall, with `recall 0 → precision 1` added; walks from the highest recall down
/// carrying the running maximum precision (the monotone envelope), inserting a point every `max_recall_delta`
/// where a gap exceeds `max_recall_delta + 1e-6` (at the envelope value of the higher recalls); gives the
/// recall-0 point the precision of the point before it; and sums trapezoids. Empty or mismatched input gives 0.
/// Recalls must be finite and non-negative (they are `tp / (tp + fn)`).
pub fn average_precision(precisions: &[f32], recalls: &[f32], max_recall_delta: f32) -> f32 {
    if precisions.is_empty() || precisions.len() != recalls.len() {
        return 0.0;
    }
    // Non-negative finite f32 order as their bit patterns: a faithful key for `std::map<float, float>`.
    let mut best: BTreeMap<u32, f32> = BTreeMap::new();
    best.insert(0.0f32.to_bits(), 1.0);
    for (&p, &r) in precisions.iter().zip(recalls) {
        let key = if r == 0.0 { 0.0f32.to_bits() } else { r.to_bits() };
        let entry = best.entry(key).or_insert(0.0);
        *entry = entry.max(p);
    }
    let mut curve: Vec<(f32, f32)> = Vec::with_capacity(best.len() + 32); // (precision, recall), recall falling
    let mut last_recall = best.keys().next().map_or(0.0, |&k| f32::from_bits(k));
    let mut max_precision = 0.0f32;
    for (&key, &p) in best.iter().rev() {
        let r = f32::from_bits(key);
        while last_recall - r > max_recall_delta + RECALL_GAP_SLACK {
            last_recall -= max_recall_delta;
            curve.push((max_precision, last_recall));
        }
        max_precision = p.max(max_precision);
        curve.push((max_precision, r));
        last_recall = r;
    }
    let len = curve.len();
    if len >= 2 {
        curve[len - 1].0 = curve[len - 2].0;
    }
    let mut ap = 0.0f32;
    for w in curve.windows(2) {
        let (p0, r0) = w[0];
        let (p1, r1) = w[1];
        ap = (f64::from(ap) + 0.5 * f64::from(r0 - r1) * f64::from(p0 + p1)) as f32;
    }
    ap
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_curve_has_area_one() {
        // 20 inserted steps of 0.05 summed in f32 overshoot by one ulp: the official op reports 1.0000001 for
        // one perfectly detected box, and so does this.
        let ap = average_precision(&[1.0, 1.0], &[1.0, 0.0], 0.05);
        assert!((ap - 1.0).abs() < 1e-6, "{ap}");
    }

    #[test]
    fn only_recall_zero_has_area_zero() {
        assert_eq!(average_precision(&[1.0; 3], &[0.0; 3], 0.05), 0.0);
        assert_eq!(average_precision(&[], &[], 0.05), 0.0);
    }

    #[test]
    fn envelope_and_insertion() {
        // Points (p 0.5, r 1.0) and (p 1.0, r 0.5): envelope 0.5 on (0.5, 1], 1 on [0, 0.5].
        let ap = average_precision(&[0.5, 1.0], &[1.0, 0.5], 0.05);
        // Inserted points at 0.95, 0.90, ... carry precision 0.5 down to 0.55; then 0.5 → 1.0 jumps over one
        // trapezoid of width 0.05 (mean 0.75), then 1.0 down to 0.
        let expected = 0.5 * 0.45 + 0.05 * 0.75 + 0.5;
        assert!((ap - expected).abs() < 1e-5, "{ap} vs {expected}");
    }

    #[test]
    fn lone_point_at_full_recall() {
        // (p 0.5, r 1): the recall-0 point takes 0.5 from its neighbour, so the area is 0.5.
        let ap = average_precision(&[0.5], &[1.0], 0.05);
        assert!((ap - 0.5).abs() < 1e-5, "{ap}");
    }
}
