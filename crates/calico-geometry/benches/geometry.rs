//! Criterion benches: rotated BEV IoU of 10k seeded box pairs, and point-in-box of a 34k-point sweep x 30 boxes.

use calico_geometry::{BevAugmentation, Box3d, bev_iou};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

fn random_box(rng: &mut ChaCha8Rng, spread_m: f32) -> Box3d {
    Box3d::new(
        Point3::new(
            rng.random_range(-spread_m..spread_m),
            rng.random_range(-spread_m..spread_m),
            0.0,
        ),
        [
            rng.random_range(0.5..3.0),
            rng.random_range(0.5..8.0),
            rng.random_range(1.0..3.0),
        ],
        rng.random_range(-std::f32::consts::PI..std::f32::consts::PI),
    )
}

fn bench_iou(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    // Pairs near each other, so almost all of them overlap and go through the polygon clipping.
    let pairs: Vec<(Box3d, Box3d)> = (0..10_000)
        .map(|_| {
            let a = random_box(&mut rng, 50.0);
            let mut b = random_box(&mut rng, 1.5);
            b.center += a.center.coords;
            (a, b)
        })
        .collect();
    let mut group = c.benchmark_group("bev_iou");
    group.throughput(Throughput::Elements(pairs.len() as u64));
    group.bench_function("10k_overlapping_pairs", |bencher| {
        bencher.iter(|| {
            pairs
                .iter()
                .map(|(a, b)| bev_iou(black_box(a), black_box(b)))
                .sum::<f32>()
        })
    });
    group.finish();
}

fn bench_points(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let n = 34_000;
    let mut points = Vec::with_capacity(n * 5);
    for _ in 0..n {
        let r: f32 = rng.random_range(1.0..60.0);
        let phi: f32 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        points.extend_from_slice(&[
            r * phi.cos(),
            r * phi.sin(),
            rng.random_range(-2.0..1.0),
            0.5,
            0.0,
        ]);
    }
    let boxes: Vec<Box3d> = (0..30).map(|_| random_box(&mut rng, 40.0)).collect();
    let mut group = c.benchmark_group("points_in_boxes");
    group.throughput(Throughput::Elements((n * boxes.len()) as u64));
    group.bench_function("34k_points_x_30_boxes", |bencher| {
        bencher.iter(|| {
            boxes
                .iter()
                .map(|b| b.count_points(black_box(&points), 5, 0.0).unwrap_or(0))
                .sum::<usize>()
        })
    });
    group.finish();
    let aug = BevAugmentation {
        rotation_rad: 0.3,
        scale: 1.05,
        flip_x: true,
        flip_y: false,
        translation_m: [0.2; 3],
    };
    let mut group = c.benchmark_group("bev_augmentation");
    group.throughput(Throughput::Elements(n as u64));
    let mut buf = points.clone();
    group.bench_function("34k_points_in_place", |bencher| {
        bencher.iter(|| aug.apply_to_points(black_box(&mut buf), 5))
    });
    group.finish();
}

criterion_group!(benches, bench_iou, bench_points);
criterion_main!(benches);
