//! Benchmark of the Waymo 3-D detection metrics on a seeded in-memory set sized like real frames (50 frames ×
//! 85 labelled boxes: 60 vehicles, 20 pedestrians, 5 cyclists within ±75 m; one jittered prediction per box
//! plus 30 % false positives), official config (101 score cutoffs, Hungarian matching per cutoff).

use calico_data::WaymoClass;
use calico_data::waymo::DifficultyLevel;
use calico_eval::waymo::{WaymoEvalConfig, WaymoFrameKey, WaymoGroundTruth, WaymoPrediction, evaluate_waymo};
use calico_geometry::Box3d;
use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn set(seed: u64, frames: usize) -> (Vec<WaymoGroundTruth>, Vec<WaymoPrediction>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let kinds = [
        (WaymoClass::Vehicle, [2.0f32, 4.6, 1.7], 60),
        (WaymoClass::Pedestrian, [0.8, 0.9, 1.8], 20),
        (WaymoClass::Cyclist, [0.8, 1.9, 1.7], 5),
    ];
    let (mut gts, mut preds) = (Vec::new(), Vec::new());
    for f in 0..frames {
        let frame = WaymoFrameKey::new(format!("segment-{}", f / 20), f as i64 * 100_000);
        for (class, size, n) in kinds {
            for _ in 0..n {
                let b = Box3d::new(
                    Point3::new(rng.random_range(-75.0..75.0), rng.random_range(-75.0..75.0), 1.0),
                    size,
                    rng.random_range(-3.1..3.1),
                );
                gts.push(WaymoGroundTruth {
                    frame: frame.clone(),
                    box_in_vehicle: b,
                    class,
                    difficulty: DifficultyLevel::Unknown,
                    num_lidar_points: rng.random_range(1..200),
                });
                let mut p = b;
                p.center.x += rng.random_range(-0.3..0.3);
                p.yaw_rad += rng.random_range(-0.2..0.2);
                preds.push(WaymoPrediction::new(
                    frame.clone(),
                    p,
                    class,
                    rng.random_range(0.0..1.0),
                ));
                if rng.random_bool(0.3) {
                    let mut q = b;
                    q.center.y += rng.random_range(-3.0..3.0);
                    preds.push(WaymoPrediction::new(
                        frame.clone(),
                        q,
                        class,
                        rng.random_range(0.0..0.6),
                    ));
                }
            }
        }
    }
    (gts, preds)
}

fn bench(c: &mut Criterion) {
    let (gts, preds) = set(7, 50);
    let config = WaymoEvalConfig::official();
    c.bench_function("waymo_evaluate_50_frames_85_boxes", |b| {
        b.iter(|| evaluate_waymo(&gts, &preds, &config).map(|r| r.map_l2))
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = bench
}
criterion_main!(benches);
