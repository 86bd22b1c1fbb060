//! Benchmarks of the detection metrics on an in-memory set (200 samples × 50 predictions, seeded) and of the
//! segmentation accumulator on one BEVFusion-sized sample (6 × 200 × 200).

use calico_data::DetectionClass;
use calico_eval::{EvalBox, EvalSet, SampleBoxes, SegmentationMetric, evaluate};
use criterion::{Criterion, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_box(rng: &mut ChaCha8Rng, class: DetectionClass, score: f64) -> EvalBox {
    let yaw: f64 = rng.random_range(-3.0..3.0);
    EvalBox {
        translation: [rng.random_range(-45.0..45.0), rng.random_range(-45.0..45.0), 1.0],
        size: [rng.random_range(0.5..3.0), rng.random_range(0.5..6.0), 1.5],
        rotation: [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()],
        velocity: [rng.random_range(-5.0..5.0), 0.0],
        class,
        score,
        attribute: 0,
        num_pts: 5,
        ego_dist_m: rng.random_range(0.0..50.0),
    }
}

fn set(seed: u64) -> EvalSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let samples = (0..200)
        .map(|i| {
            let gt: Vec<EvalBox> = (0..50)
                .map(|_| {
                    let c = DetectionClass::ALL[rng.random_range(0..10)];
                    random_box(&mut rng, c, -1.0)
                })
                .collect();
            let pred = gt
                .iter()
                .map(|g| {
                    let mut p = g.clone();
                    p.translation[0] += rng.random_range(-1.0..1.0);
                    p.score = rng.random_range(0.0..1.0);
                    p
                })
                .collect();
            SampleBoxes {
                token: format!("s{i}"),
                gt,
                pred,
            }
        })
        .collect();
    EvalSet { samples }
}

fn bench(c: &mut Criterion) {
    let s = set(1);
    c.bench_function("evaluate_200x50", |b| {
        b.iter(|| evaluate(std::hint::black_box(&s)))
    });
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let pred: Vec<f32> = (0..6 * 200 * 200).map(|_| rng.random_range(0.0..1.0)).collect();
    let target: Vec<u8> = (0..6 * 200 * 200)
        .map(|_| u8::from(rng.random_bool(0.3)))
        .collect();
    c.bench_function("segmentation_update_6x200x200", |b| {
        let mut m = SegmentationMetric::new(6);
        b.iter(|| m.update(std::hint::black_box(&pred), &target))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
