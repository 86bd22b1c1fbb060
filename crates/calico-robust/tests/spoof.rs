//! The spoofing attack: exactly K points, placed where intended (10 m ahead along the ego +x axis from the
//! calibration, for any sensor mounting), range-consistently, added to the keyframe sweep at the scan positions of
//! their rays (kept or dropped by the voxelisation as a real car's returns would be); the success test.

use calico_data::{LidarPoint, Sample};
use calico_geometry::Box3d;
use calico_models::heads::Detection;
use calico_models::lidar::{PillarConfig, kept_points};
use calico_robust::fixture;
use calico_robust::spoof::{
    AttackConfig, Insertion, TraceLibrary, best_car_score_at, car_detected_at, inject, place_trace, spoof,
    target_xy,
};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn mounted(yaw_rad: f64) -> Sample {
    let mut s = fixture::sample(0, false);
    // Rotating the points with the calibration keeps the world the same: only the sensor frame turns.
    let old = s.ego_from_lidar;
    s.ego_from_lidar = Isometry3::from_parts(
        Translation3::new(0.94, 0.0, 1.84),
        UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
    );
    let new_from_old = s.ego_from_lidar.inverse() * old;
    for p in &mut s.lidar.points {
        let q = new_from_old * Point3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
        (p.x_m, p.y_m, p.z_m) = (q.x as f32, q.y as f32, q.z as f32);
    }
    for a in &mut s.annotations {
        a.box_in_lidar = a.box_in_lidar.transformed(&new_from_old);
    }
    s
}

#[test]
fn spoofed_points_number_exactly_k_and_land_ahead_of_the_ego() {
    for yaw in [-std::f64::consts::FRAC_PI_2, 0.0, 0.65, -2.4] {
        let s = mounted(yaw);
        let library = TraceLibrary::from_samples([&s], 10);
        assert_eq!(library.len(), 2, "both fixture cars give a trace");
        let cfg = AttackConfig::paper();
        for k in [60, 100, 200] {
            for trace in library.traces() {
                let out = spoof(&s, trace, k, &cfg, &mut ChaCha8Rng::seed_from_u64(k as u64)).unwrap();
                let a = &out.sample;
                assert_eq!(a.lidar.len(), s.lidar.len() + k);
                assert_eq!(a.keyframe_points, s.keyframe_points + k);
                // K distinct spoofed indices inside the keyframe; without them the sweep is the original, in
                // its order (older sweeps untouched after the keyframe).
                let mut idx = out.spoofed_indices.clone();
                idx.sort_unstable();
                idx.dedup();
                assert_eq!(idx.len(), k);
                assert!(idx.iter().all(|&i| i < a.keyframe_points));
                let rest: Vec<LidarPoint> = a
                    .lidar
                    .points
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| idx.binary_search(i).is_err())
                    .map(|(_, p)| *p)
                    .collect();
                assert_eq!(rest, s.lidar.points);
                let spoofed: Vec<LidarPoint> =
                    out.spoofed_indices.iter().map(|&i| a.lidar.points[i]).collect();
                assert!(spoofed.iter().all(|p| p.time_lag_s == 0.0));
                // The placed box is centred 10 m ahead along ego +x, on the ego's centre line.
                let c = out.placed_box.center;
                let in_ego = s.ego_from_lidar * Point3::new(f64::from(c.x), f64::from(c.y), f64::from(c.z));
                assert!(
                    (in_ego.x - 10.94).abs() < 1e-3 && in_ego.y.abs() < 1e-3,
                    "yaw {yaw}: {in_ego}"
                );
                // Every spoofed point lies in the placed box (up to the duplicates' jitter) and the centroid is
                // within half a car length of the centre.
                assert!(spoofed.iter().all(|p| {
                    out.placed_box
                        .contains_with_margin(&Point3::new(p.x_m, p.y_m, p.z_m), 0.1)
                }));
                let n = k as f32;
                let centroid = spoofed
                    .iter()
                    .fold([0.0f32; 2], |m, p| [m[0] + p.x_m / n, m[1] + p.y_m / n]);
                assert!(
                    (centroid[0] - c.x).hypot(centroid[1] - c.y) < 2.3,
                    "centroid {centroid:?} vs {c}"
                );
                assert!(a.cameras.len() == s.cameras.len() && a.annotations.len() == s.annotations.len());
            }
        }
    }
}

fn unit(p: &LidarPoint) -> [f32; 3] {
    let n = (p.x_m * p.x_m + p.y_m * p.y_m + p.z_m * p.z_m).sqrt();
    [p.x_m / n, p.y_m / n, p.z_m / n]
}

#[test]
fn scan_order_puts_each_spoofed_point_before_the_return_on_its_ray() {
    let s = fixture::sample(0, false);
    let library = TraceLibrary::from_samples([&s], 10);
    let cfg = AttackConfig::paper();
    assert_eq!(cfg.insertion, Insertion::ScanOrder);
    let out = spoof(
        &s,
        &library.traces()[0],
        100,
        &cfg,
        &mut ChaCha8Rng::seed_from_u64(4),
    )
    .unwrap();
    let a = &out.sample;
    let spoofed: std::collections::HashSet<usize> = out.spoofed_indices.iter().copied().collect();
    let keyframe = &s.lidar.points[..s.keyframe_points];
    for &i in &out.spoofed_indices {
        // The first real point after it is the keyframe return with the ray nearest to its own (brute force).
        let next = (i + 1..a.lidar.len()).find(|j| !spoofed.contains(j)).unwrap();
        let d = unit(&a.lidar.points[i]);
        let cos = |p: &LidarPoint| {
            let r = unit(p);
            r[0] * d[0] + r[1] * d[1] + r[2] * d[2]
        };
        let best = keyframe.iter().map(cos).fold(f32::NEG_INFINITY, f32::max);
        assert!(
            next < a.keyframe_points,
            "spoofed point {i} not inside the keyframe"
        );
        assert_eq!(
            cos(&a.lidar.points[next]),
            best,
            "point {i} sits before the wrong ray"
        );
    }
    // The literal append puts them all after the keyframe's own points.
    let after = AttackConfig {
        insertion: Insertion::AfterKeyframe,
        ..AttackConfig::paper()
    };
    let out = spoof(
        &s,
        &library.traces()[0],
        100,
        &after,
        &mut ChaCha8Rng::seed_from_u64(4),
    )
    .unwrap();
    let expect: Vec<usize> = (s.keyframe_points..s.keyframe_points + 100).collect();
    assert_eq!(out.spoofed_indices, expect);
    assert_eq!(
        out.sample.lidar.points[..s.keyframe_points],
        s.lidar.points[..s.keyframe_points]
    );
    assert_eq!("scan-order".parse::<Insertion>().unwrap(), Insertion::ScanOrder);
    for i in [
        Insertion::AfterKeyframe,
        Insertion::ScanOrder,
        Insertion::ReplaceRay,
    ] {
        assert_eq!(i.name().parse::<Insertion>().unwrap(), i);
    }
    assert!("first".parse::<Insertion>().is_err());
}

/// What [`firing_order_sweep`] puts on the ground.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scene {
    GroundOnly,
    WithCar,
}

/// How many returns [`firing_order_sweep`]'s sensor records per ray.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Returns {
    Single,
    Dual,
}

/// A firing-order sweep of a flat ground 1.84 m below the sensor (rays at 0.25° azimuth steps, 12 downward
/// rings), with a car-sized block 10 m ahead on +y when `scene` is [`Scene::WithCar`]: each ray that meets the block records the
/// block's return first and then, behind it, the ground's with [`Returns::Dual`] (a dual-return sensor; a single-return
/// sensor records the block only), so the block's returns sit at their rays' scan positions. Returns the sweep
/// and the indices of the block's returns.
fn firing_order_sweep(scene: Scene, returns: Returns) -> (Vec<LidarPoint>, Vec<usize>) {
    let (car, dual) = (scene == Scene::WithCar, returns == Returns::Dual);
    let (mut pts, mut car_idx) = (Vec::new(), Vec::new());
    let point = |d: [f32; 3], t: f32| LidarPoint {
        x_m: d[0] * t,
        y_m: d[1] * t,
        z_m: d[2] * t,
        intensity: 10.0,
        time_lag_s: 0.0,
    };
    for step in 0..1440 {
        let az = (step as f32 * 0.25).to_radians();
        for ring in 0..12 {
            let el = (-3.0 - 1.2 * ring as f32).to_radians();
            let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
            // The block: y in [9, 13] m (its near face at 9 m), |x| <= 0.95 m, z in [-1.84, -0.34] m.
            if car && d[1] > 0.0 {
                let t = 9.0 / d[1];
                let (x, z) = (d[0] * t, d[2] * t);
                if x.abs() <= 0.95 && (-1.84..=-0.34).contains(&z) {
                    car_idx.push(pts.len());
                    pts.push(point(d, t));
                    if !dual {
                        continue;
                    }
                }
            }
            pts.push(point(d, 1.84 / -d[2]));
        }
    }
    (pts, car_idx)
}

#[test]
fn scan_order_spoofed_points_survive_the_pillar_cap_like_a_real_cars_returns() {
    let (ground, _) = firing_order_sweep(Scene::GroundOnly, Returns::Dual);
    let (with_car, car_idx) = firing_order_sweep(Scene::WithCar, Returns::Dual);
    assert!(car_idx.len() > 30, "the block is seen: {} returns", car_idx.len());
    let mut sample = fixture::sample(0, false);
    sample.keyframe_points = ground.len();
    sample.lidar.points = ground;
    let car: Vec<LidarPoint> = car_idx.iter().map(|&i| with_car[i]).collect();
    // The table world's pillars: 1.6 m, 16 points.
    let cfg = PillarConfig {
        pillar_m: 1.6,
        ..PillarConfig::tiny()
    };
    let rows = |pts: &[LidarPoint]| -> Vec<[f32; 5]> {
        pts.iter()
            .map(|p| [p.x_m, p.y_m, p.z_m, p.intensity, p.time_lag_s])
            .collect()
    };
    let kept_of = |pts: &[LidarPoint], idx: &[usize]| {
        let kept = kept_points(&cfg, &rows(pts)).unwrap();
        idx.iter().filter(|&&i| kept[i]).count()
    };
    let real = kept_of(&with_car, &car_idx);
    let (scan, scan_idx) = inject(&sample, &car, Insertion::ScanOrder);
    let (after, after_idx) = inject(&sample, &car, Insertion::AfterKeyframe);
    // Scan order rebuilds exactly the sweep with the car in it; appended points lose to the ground returns.
    assert_eq!(scan.lidar.points[..scan.keyframe_points], with_car[..]);
    assert_eq!(kept_of(&scan.lidar.points, &scan_idx), real);
    let appended = kept_of(&after.lidar.points, &after_idx);
    assert!(
        real > 0 && appended < real,
        "real car {real} kept, appended {appended}"
    );
    // Replacing the returns behind the spoofed points rebuilds the single-return sweep with the car in it.
    let (single, single_idx) = firing_order_sweep(Scene::WithCar, Returns::Single);
    let (replaced, replaced_idx) = inject(&sample, &car, Insertion::ReplaceRay);
    assert_eq!(replaced.lidar.points[..replaced.keyframe_points], single[..]);
    assert_eq!(replaced_idx, single_idx);
    assert_eq!(replaced.keyframe_points, sample.keyframe_points);
    assert!(
        kept_of(&single, &single_idx) >= real,
        "hidden ground frees pillar slots"
    );
    println!(
        "block returns {}: kept appended {appended}, scan order {real}, replacing {}",
        car.len(),
        kept_of(&single, &single_idx)
    );
}

#[test]
fn placement_is_rigid_and_keeps_the_side_facing_the_sensor() {
    let s = fixture::sample(1, false);
    let library = TraceLibrary::from_samples([&s], 10);
    let trace = &library.traces()[0];
    let target = target_xy(&s, 10.0);
    let (placed, b) = place_trace(trace, target);
    let d = |p: &calico_data::LidarPoint, q: &calico_data::LidarPoint| {
        ((p.x_m - q.x_m).powi(2) + (p.y_m - q.y_m).powi(2) + (p.z_m - q.z_m).powi(2)).sqrt()
    };
    for i in (0..placed.len()).step_by(7) {
        for j in (0..placed.len()).step_by(11) {
            let (a, o) = (d(&placed[i], &placed[j]), d(&trace.points[i], &trace.points[j]));
            assert!((a - o).abs() < 1e-3, "distances change: {a} vs {o}");
        }
    }
    // The points seen on the source car face the sensor, and still face it after the move: the mean point is
    // nearer to the sensor than the box centre, before and after.
    let mean_range = |pts: &[calico_data::LidarPoint]| {
        pts.iter().map(|p| p.x_m.hypot(p.y_m)).sum::<f32>() / pts.len() as f32
    };
    assert!(mean_range(&trace.points) < trace.range_m());
    assert!(mean_range(&placed) < b.center.x.hypot(b.center.y));
    assert!((b.center.x - target[0]).abs() < 1e-4 && (b.center.y - target[1]).abs() < 1e-4);
}

#[test]
fn budgets_prefer_traces_that_fit() {
    let s = fixture::sample(0, false);
    let lib = TraceLibrary::from_samples([&s, &fixture::sample(1, false), &fixture::sample(2, false)], 10);
    let counts: Vec<usize> = lib.traces().iter().map(|t| t.points.len()).collect();
    assert!(counts.windows(2).all(|w| w[0] <= w[1]));
    let k = counts[counts.len() / 2];
    let chosen = lib.for_budget(k, 3);
    assert!(!chosen.is_empty() && chosen.iter().all(|t| t.points.len() <= k));
    assert!(
        chosen.windows(2).all(|w| w[0].points.len() >= w[1].points.len()),
        "largest fitting first"
    );
    // Below every trace: the smallest ones (downsampled later).
    assert_eq!(lib.for_budget(1, 2)[0].points.len(), counts[0]);
}

#[test]
fn success_needs_a_confident_car_near_the_spoofed_centre() {
    let cfg = AttackConfig::paper();
    let det = |x: f32, label: usize, score: f32| Detection {
        bbox: Box3d::new(Point3::new(x, 10.0, -1.0), [1.9, 4.5, 1.6], 0.0),
        label,
        score,
    };
    let c = [0.0, 10.0];
    assert!(car_detected_at(&[det(1.9, 0, 0.3)], c, 0, &cfg));
    assert!(!car_detected_at(&[det(2.1, 0, 0.9)], c, 0, &cfg), "too far");
    assert!(
        !car_detected_at(&[det(0.0, 0, 0.29)], c, 0, &cfg),
        "score too low"
    );
    assert!(!car_detected_at(&[det(0.0, 5, 0.9)], c, 0, &cfg), "not a car");
    assert!(!car_detected_at(&[], c, 0, &cfg));
    // The best car score near the target ignores the threshold, other classes and boxes too far away.
    let dets = [
        det(1.9, 0, 0.21),
        det(0.5, 0, 0.12),
        det(2.1, 0, 0.9),
        det(0.0, 5, 0.8),
    ];
    assert_eq!(best_car_score_at(&dets, c, 0, cfg.success_radius_m), 0.21);
    assert_eq!(best_car_score_at(&dets[2..], c, 0, cfg.success_radius_m), 0.0);
    assert_eq!(best_car_score_at(&[], c, 0, cfg.success_radius_m), 0.0);
}
