//! The harnesses end to end on fixture frames with a transparent stand-in detector (a point-count clusterer,
//! so the expected outcome is known): ASR per budget, skipped frames, the corruption sweep and CE / mCE.

use calico_data::{ClassLabel, DetectionClass, Sample};
use calico_geometry::Box3d;
use calico_models::heads::Detection;
use calico_robust::harness::{CorruptionResult, Detector};
use calico_robust::spoof::{AttackConfig, TraceLibrary};
use calico_robust::{CorruptConfig, Corruption, attack_run, corrupt_run, corruption_errors, fixture};
use nalgebra::Point3;

/// Reports a car (label 0) at the mean of every group of at least `min_points` above-ground keyframe points
/// lying within 4 m (BEV) of the group's first point (nearest to the sensor); its "NDS" is the share of ground-truth cars it finds
/// within 2 m, minus 0.1 per false detection, clamped to [0, 1].
struct Clusterer {
    min_points: usize,
}

impl Clusterer {
    fn detect(&self, s: &Sample) -> Vec<Detection> {
        let mut pts: Vec<[f32; 2]> = s.lidar.points[..s.keyframe_points]
            .iter()
            .filter(|p| p.z_m > -1.75 && p.x_m.hypot(p.y_m) < 35.0)
            .map(|p| [p.x_m, p.y_m])
            .collect();
        // Seeds nearest to the sensor first, so the outcome does not depend on the point order.
        pts.sort_by(|a, b| {
            a[0].hypot(a[1])
                .total_cmp(&b[0].hypot(b[1]))
                .then(a[0].total_cmp(&b[0]))
                .then(a[1].total_cmp(&b[1]))
        });
        let mut out = Vec::new();
        while let Some(seed) = pts.first().copied() {
            let (near, far): (Vec<[f32; 2]>, Vec<[f32; 2]>) = pts
                .iter()
                .partition(|p| (p[0] - seed[0]).hypot(p[1] - seed[1]) <= 4.0);
            pts = far;
            if near.len() >= self.min_points {
                let n = near.len() as f32;
                let (x, y) = near
                    .iter()
                    .fold((0.0, 0.0), |(a, b), p| (a + p[0] / n, b + p[1] / n));
                out.push(Detection {
                    bbox: Box3d::new(Point3::new(x, y, -1.0), [1.9, 4.5, 1.6], 0.0),
                    label: 0,
                    score: 0.9,
                });
            }
        }
        out
    }
}

impl Detector for Clusterer {
    fn name(&self) -> String {
        format!("clusterer-{}", self.min_points)
    }
    fn car_label(&self) -> usize {
        0
    }
    fn predict(&self, samples: &[Sample]) -> calico_robust::Result<Vec<Vec<Detection>>> {
        Ok(samples.iter().map(|s| self.detect(s)).collect())
    }
    fn nds(&self, samples: &[Sample], dets: &[Vec<Detection>]) -> calico_robust::Result<f64> {
        let (mut found, mut cars, mut false_pos) = (0usize, 0usize, 0usize);
        for (s, d) in samples.iter().zip(dets) {
            let gt: Vec<&Box3d> = s
                .annotations
                .iter()
                .filter(|a| a.label == ClassLabel::Detection(DetectionClass::Car))
                .map(|a| &a.box_in_lidar)
                .collect();
            let near = |b: &Box3d, c: &Box3d| (b.center.x - c.center.x).hypot(b.center.y - c.center.y) <= 2.0;
            cars += gt.len();
            found += gt.iter().filter(|g| d.iter().any(|x| near(&x.bbox, g))).count();
            false_pos += d.iter().filter(|x| !gt.iter().any(|g| near(&x.bbox, g))).count();
        }
        Ok((found as f64 / cars.max(1) as f64 - 0.1 * false_pos as f64).clamp(0.0, 1.0))
    }
    /// It looks at every point (no voxelisation cap).
    fn kept_points(&self, s: &Sample) -> calico_robust::Result<Option<Vec<bool>>> {
        Ok(Some(vec![true; s.lidar.len()]))
    }
}

fn frames() -> Vec<Sample> {
    (0..4).map(|i| fixture::sample(i, false)).collect()
}

#[test]
fn attack_success_needs_enough_points() {
    let samples = frames();
    let library = TraceLibrary::from_samples(samples.iter(), 10);
    let cfg = AttackConfig::paper();
    let r = attack_run(
        &Clusterer { min_points: 70 },
        &samples,
        &library,
        &[60, 100, 200],
        &cfg,
    )
    .unwrap();
    assert_eq!(r.frames_used.len(), 4);
    assert!(r.skipped_clean_detection.is_empty() && r.skipped_occupied.is_empty());
    let asr: Vec<f64> = r.budgets.iter().map(|b| b.asr).collect();
    assert_eq!(
        asr,
        [0.0, 1.0, 1.0],
        "60 points stay below the detector's 70, 100 and 200 do not"
    );
    assert!((r.mean_asr - 2.0 / 3.0).abs() < 1e-12);
    // The clusterer scores every box 0.9: the best car score at the target is 0.9 exactly where it succeeds.
    let best: Vec<f64> = r.budgets.iter().map(|b| b.mean_best_car_score).collect();
    assert!(
        best.iter()
            .zip([0.0, 0.9, 0.9])
            .all(|(a, b)| (a - b).abs() < 1e-6),
        "{best:?}"
    );
    assert_eq!(
        r.clean_mean_best_car_score, 0.0,
        "no car at the target before the attack"
    );
    // The clusterer keeps every point, so all K spoofed points reach it.
    let kept: Vec<Option<f64>> = r.budgets.iter().map(|b| b.mean_spoofed_points_kept).collect();
    assert_eq!(kept, [Some(60.0), Some(100.0), Some(200.0)]);
    // Deterministic.
    let again = attack_run(
        &Clusterer { min_points: 70 },
        &samples,
        &library,
        &[60, 100, 200],
        &cfg,
    )
    .unwrap();
    assert_eq!(again.budgets, r.budgets);
}

#[test]
fn frames_with_an_object_or_a_detection_at_the_target_are_not_attacked() {
    let mut samples = frames();
    // A ground-truth car right at the target of frame 0.
    let mut blocker = samples[0].annotations[0].clone();
    let t = calico_robust::target_xy(&samples[0], 10.0);
    blocker.box_in_lidar.center = Point3::new(t[0] + 1.0, t[1], -1.0);
    samples[0].annotations.push(blocker);
    // Frame 1 already has a car-sized cluster of points at the target (no box): the clean model sees a car.
    let library = TraceLibrary::from_samples(samples.iter(), 10);
    let cfg = AttackConfig::paper();
    let s1 = &samples[1];
    let spoofed = calico_robust::spoof::spoof(
        s1,
        &library.traces()[0],
        150,
        &cfg,
        &mut rand::SeedableRng::seed_from_u64(0),
    )
    .unwrap();
    samples[1] = spoofed.sample;
    let r = attack_run(&Clusterer { min_points: 70 }, &samples, &library, &[100], &cfg).unwrap();
    assert_eq!(r.skipped_occupied, [samples[0].token.clone()]);
    assert_eq!(r.skipped_clean_detection, [samples[1].token.clone()]);
    assert_eq!(r.frames_used.len(), 2);
}

#[test]
fn corruption_sweep_and_corruption_errors() {
    let samples: Vec<Sample> = (0..3).map(|i| fixture::sample(i, true)).collect();
    let mut cfg = CorruptConfig::full();
    cfg.corruptions = vec![
        Corruption::BeamDropping,
        Corruption::IncompleteEcho,
        Corruption::Brightness,
    ];
    cfg.severities = vec![1, 3, 5];
    let strong = corrupt_run(&Clusterer { min_points: 40 }, &samples, &cfg, &|_, _, _| {}).unwrap();
    let weak = corrupt_run(&Clusterer { min_points: 150 }, &samples, &cfg, &|_, _, _| {}).unwrap();
    assert_eq!(strong.results.len(), 3);
    assert!(strong.results.iter().all(|r| r.nds.len() == 3));
    assert_eq!(strong.clean_nds, 1.0, "every fixture car found on clean frames");
    // Incomplete echo at severity 5 removes 95 % of the car points: the cars are lost.
    let echo = &strong.results[1];
    assert!(echo.nds[2] < echo.nds[0], "{echo:?}");
    // A LiDAR-only detector does not see the images.
    assert_eq!(strong.results[2].nds, [1.0, 1.0, 1.0]);
    // Against itself every defined CE is 1; brightness (NDS 1 throughout) has none.
    let own = corruption_errors(&strong, &strong).unwrap();
    assert_eq!(own.undefined, [Corruption::Brightness]);
    assert!(own.rows.iter().all(|r| (r.ce - 1.0).abs() < 1e-12) && (own.mce - 1.0).abs() < 1e-12);
    // Hand-made reference: CE = Σ(1 − NDS) / Σ(1 − NDS_ref).
    let mut reference = strong.clone();
    reference.model = "reference".into();
    reference.results = vec![CorruptionResult {
        corruption: Corruption::IncompleteEcho,
        nds: vec![0.5, 0.5, 0.5],
    }];
    let t = corruption_errors(&strong, &reference).unwrap();
    assert_eq!(t.rows.len(), 1);
    let expect = echo.nds.iter().map(|v| 1.0 - v).sum::<f64>() / 1.5;
    assert!((t.rows[0].ce - expect).abs() < 1e-12 && (t.mce - expect).abs() < 1e-12);
    // Reports of different frames are refused.
    let mut other = weak.clone();
    other.frames.pop();
    assert!(corruption_errors(&strong, &other).is_err());
}

#[test]
fn camera_corruptions_are_not_applicable_without_images() {
    let samples = frames();
    let mut cfg = CorruptConfig::full();
    cfg.corruptions = vec![Corruption::Darkness, Corruption::Fog];
    cfg.severities = vec![2];
    let r = corrupt_run(&Clusterer { min_points: 40 }, &samples, &cfg, &|_, _, _| {}).unwrap();
    assert_eq!(r.not_applicable, [Corruption::Darkness]);
    assert_eq!(r.results.len(), 1);
}
