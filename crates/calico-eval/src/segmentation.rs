//! BEV map segmentation IoU with BEVFusion's protocol (`nuscenes_dataset.py: evaluate_map`): TP / FP / FN
//! summed over the whole evaluation set per class and threshold, `IoU = tp / (tp + fp + fn + 1e-7)`, the best
//! threshold chosen per class, mIoU = mean of the per-class best.

use crate::error::{Error, Result};

/// BEVFusion's thresholds on the sigmoid outputs (`pred >= t`).
pub const BEVFUSION_THRESHOLDS: [f32; 7] = [0.35, 0.40, 0.45, 0.50, 0.55, 0.60, 0.65];

/// Accumulates TP / FP / FN per class and threshold over a whole evaluation set.
///
/// Counts are exact integers (BEVFusion sums in float32 tensors, which agrees below 2^24 cells per class and
/// threshold); thresholds compare as `f32`, as torch compares the float32 predictions.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentationMetric {
    classes: usize,
    thresholds: Vec<f32>,
    /// `[class][threshold]` flattened, likewise `fp`, `fn_`.
    tp: Vec<u64>,
    fp: Vec<u64>,
    fn_: Vec<u64>,
    /// Scratch histograms (per class: how many thresholds each cell passes), kept to avoid allocation.
    hist_pos: Vec<u64>,
    hist_neg: Vec<u64>,
}

/// IoUs of a finished [`SegmentationMetric`].
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentationSummary {
    /// The thresholds, in order.
    pub thresholds: Vec<f32>,
    /// `iou[class][threshold]`.
    pub iou: Vec<Vec<f64>>,
    /// Per class, the max over thresholds (`iou@max`).
    pub iou_max: Vec<f64>,
    /// Mean over classes of `iou_max` (`map/mean/iou@max`).
    pub miou: f64,
}

impl SegmentationMetric {
    /// An empty accumulator for `classes` classes with [`BEVFUSION_THRESHOLDS`].
    pub fn new(classes: usize) -> SegmentationMetric {
        Self::with_thresholds(classes, &BEVFUSION_THRESHOLDS)
    }

    /// An empty accumulator with custom thresholds (sorted ascending here).
    pub fn with_thresholds(classes: usize, thresholds: &[f32]) -> SegmentationMetric {
        let mut thresholds = thresholds.to_vec();
        thresholds.sort_by(f32::total_cmp);
        let n = classes * thresholds.len();
        SegmentationMetric {
            classes,
            hist_pos: vec![0; thresholds.len() + 1],
            hist_neg: vec![0; thresholds.len() + 1],
            thresholds,
            tp: vec![0; n],
            fp: vec![0; n],
            fn_: vec![0; n],
        }
    }

    /// Adds one sample: `pred` holds probabilities, `target` 0/1 labels (non-zero is positive), both laid out
    /// `[class, cells...]` with the same number of cells per class (any spatial layout, the same for both).
    pub fn update(&mut self, pred: &[f32], target: &[u8]) -> Result<()> {
        if pred.len() != target.len() {
            return Err(Error::ShapeMismatch {
                what: "target",
                expected: pred.len(),
                got: target.len(),
            });
        }
        if self.classes == 0 || !pred.len().is_multiple_of(self.classes) {
            return Err(Error::ShapeMismatch {
                what: "prediction (not a multiple of the class count)",
                expected: self.classes,
                got: pred.len(),
            });
        }
        let cells = pred.len() / self.classes;
        let nt = self.thresholds.len();
        for c in 0..self.classes {
            self.hist_pos.iter_mut().for_each(|h| *h = 0);
            self.hist_neg.iter_mut().for_each(|h| *h = 0);
            let (p, t) = (
                &pred[c * cells..(c + 1) * cells],
                &target[c * cells..(c + 1) * cells],
            );
            for (&pv, &tv) in p.iter().zip(t) {
                // Number of thresholds the cell passes (`pred >= t`); thresholds are ascending.
                let k = self.thresholds.partition_point(|&th| pv >= th);
                if tv != 0 {
                    self.hist_pos[k] += 1;
                } else {
                    self.hist_neg[k] += 1;
                }
            }
            // Cells passing more than `ti` thresholds are predicted positive at threshold `ti`.
            let (mut pos_above, mut neg_above) = (0u64, 0u64);
            let pos_total: u64 = self.hist_pos.iter().sum();
            for ti in (0..nt).rev() {
                pos_above += self.hist_pos[ti + 1];
                neg_above += self.hist_neg[ti + 1];
                let i = c * nt + ti;
                self.tp[i] += pos_above;
                self.fp[i] += neg_above;
                self.fn_[i] += pos_total - pos_above;
            }
        }
        Ok(())
    }

    /// Adds the counts of another accumulator with the same classes and thresholds (for parallel evaluation).
    pub fn merge(&mut self, other: &SegmentationMetric) -> Result<()> {
        if other.classes != self.classes || other.thresholds != self.thresholds {
            return Err(Error::ShapeMismatch {
                what: "merged accumulator",
                expected: self.tp.len(),
                got: other.tp.len(),
            });
        }
        for (a, b) in [
            (&mut self.tp, &other.tp),
            (&mut self.fp, &other.fp),
            (&mut self.fn_, &other.fn_),
        ] {
            a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
        }
        Ok(())
    }

    /// `(tp, fp, fn)` of one class at threshold index `t`.
    pub fn counts(&self, class: usize, t: usize) -> Option<(u64, u64, u64)> {
        let i = class.checked_mul(self.thresholds.len())?.checked_add(t)?;
        (class < self.classes && t < self.thresholds.len()).then(|| (self.tp[i], self.fp[i], self.fn_[i]))
    }

    /// The IoUs, per-class best and mIoU.
    pub fn summary(&self) -> SegmentationSummary {
        let nt = self.thresholds.len();
        let iou: Vec<Vec<f64>> = (0..self.classes)
            .map(|c| {
                (0..nt)
                    .map(|t| {
                        let i = c * nt + t;
                        self.tp[i] as f64 / ((self.tp[i] + self.fp[i] + self.fn_[i]) as f64 + 1e-7)
                    })
                    .collect()
            })
            .collect();
        let iou_max: Vec<f64> = iou
            .iter()
            .map(|r| r.iter().copied().fold(f64::NEG_INFINITY, f64::max))
            .collect();
        let miou = iou_max.iter().sum::<f64>() / iou_max.len() as f64;
        SegmentationSummary {
            thresholds: self.thresholds.clone(),
            iou,
            iou_max,
            miou,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_match_a_direct_count() {
        let pred = [0.1f32, 0.35, 0.5, 0.7, 0.9, 0.34, 0.65, 0.2];
        let target = [0u8, 1, 1, 0, 1, 1, 0, 0];
        let mut m = SegmentationMetric::new(2);
        m.update(&pred, &target).unwrap();
        for (ti, &th) in BEVFUSION_THRESHOLDS.iter().enumerate() {
            for c in 0..2 {
                let (p, t) = (&pred[c * 4..c * 4 + 4], &target[c * 4..c * 4 + 4]);
                let tp = p.iter().zip(t).filter(|&(&p, &t)| p >= th && t == 1).count() as u64;
                let fp = p.iter().zip(t).filter(|&(&p, &t)| p >= th && t == 0).count() as u64;
                let fn_ = p.iter().zip(t).filter(|&(&p, &t)| p < th && t == 1).count() as u64;
                assert_eq!(m.counts(c, ti), Some((tp, fp, fn_)), "class {c} threshold {th}");
            }
        }
    }

    #[test]
    fn best_threshold_is_chosen_per_class_and_summed_over_the_set() {
        let mut m = SegmentationMetric::new(2);
        // Class 0 is perfect at 0.35..0.5 only; class 1 never predicted.
        m.update(
            &[0.5, 0.5, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0],
            &[1, 1, 0, 0, 1, 0, 0, 0],
        )
        .unwrap();
        m.update(
            &[0.45, 0.1, 0.1, 0.1, 0.0, 0.0, 0.0, 0.0],
            &[1, 0, 0, 0, 0, 0, 0, 0],
        )
        .unwrap();
        let s = m.summary();
        assert!((s.iou_max[0] - 1.0).abs() < 1e-6, "{s:?}");
        assert!(
            (s.iou[0][3] - 2.0 / 3.0).abs() < 1e-6,
            "threshold 0.5 misses the 0.45 cell"
        );
        assert_eq!(s.iou_max[1], 0.0);
        assert!((s.miou - 0.5).abs() < 1e-6);
        assert!(m.update(&[0.0; 3], &[0; 3]).is_err());
    }

    proptest::proptest! {
        #[test]
        fn histogram_counts_equal_direct_counts(cells in proptest::collection::vec((0.0f32..1.0, proptest::bool::ANY), 1..200)) {
            let pred: Vec<f32> = cells.iter().map(|c| c.0).collect();
            let target: Vec<u8> = cells.iter().map(|c| u8::from(c.1)).collect();
            let mut m = SegmentationMetric::new(1);
            m.update(&pred, &target).unwrap();
            for (ti, &th) in BEVFUSION_THRESHOLDS.iter().enumerate() {
                let tp = cells.iter().filter(|c| c.0 >= th && c.1).count() as u64;
                let fp = cells.iter().filter(|c| c.0 >= th && !c.1).count() as u64;
                let fn_ = cells.iter().filter(|c| c.0 < th && c.1).count() as u64;
                proptest::prop_assert_eq!(m.counts(0, ti), Some((tp, fp, fn_)));
            }
        }
    }
}
