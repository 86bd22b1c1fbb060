//! The spoofing attack: exactly K points, placed where intended (10 m ahead along the ego +x axis from the
//! calibration, for any sensor mounting), range-consistently, appended to the keyframe sweep; the success test.

use calico_data::Sample;
use calico_geometry::Box3d;
use calico_models::heads::Detection;
use calico_robust::fixture;
use calico_robust::spoof::{
    AttackConfig, TraceLibrary, best_car_score_at, car_detected_at, place_trace, spoof, target_xy,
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
                // Keyframe points, then the K spoofed points (lag 0), then the untouched older sweeps.
                assert_eq!(
                    a.lidar.points[..s.keyframe_points],
                    s.lidar.points[..s.keyframe_points]
                );
                assert_eq!(
                    a.lidar.points[s.keyframe_points + k..],
                    s.lidar.points[s.keyframe_points..]
                );
                let spoofed = &a.lidar.points[s.keyframe_points..s.keyframe_points + k];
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
