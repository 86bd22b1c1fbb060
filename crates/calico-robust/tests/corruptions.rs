//! Every corruption: severity 0 is the identity, strength grows strictly with the severity (measured from the
//! outside: displacement of tagged points, image L1 change, extrinsics error), determinism from the seed, and
//! the keyframe-first layout survives.

use calico_data::Sample;
use calico_robust::{Corruption, CorruptionContext, EgoMotion, Sensor, fixture};
use nalgebra::Vector3;
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn moving() -> CorruptionContext {
    CorruptionContext::hdl32e(EgoMotion {
        velocity_mps: [8.0, 0.3],
        yaw_rate_rad_s: 0.1,
    })
}

fn apply(c: Corruption, s: &Sample, severity: u8, seed: u64) -> Sample {
    c.apply(s, severity, &moving(), &mut ChaCha8Rng::seed_from_u64(seed))
        .unwrap()
}

fn assert_identical(a: &Sample, b: &Sample, what: &str) {
    assert_eq!(a.lidar, b.lidar, "{what}: points");
    assert_eq!(a.keyframe_points, b.keyframe_points, "{what}");
    assert_eq!(a.cameras.len(), b.cameras.len(), "{what}");
    for (x, y) in a.cameras.iter().zip(&b.cameras) {
        assert_eq!(x.image, y.image, "{what}: image");
        assert_eq!(x.lidar_from_camera, y.lidar_from_camera, "{what}: extrinsics");
        assert_eq!(x.ego_from_camera, y.ego_from_camera, "{what}: extrinsics");
    }
}

#[test]
fn severity_zero_is_the_identity_for_every_corruption() {
    let s = fixture::sample(3, true);
    for c in Corruption::ALL {
        assert_identical(&apply(c, &s, 0, 7), &s, c.name());
        assert!(
            c.apply(&s, 6, &moving(), &mut ChaCha8Rng::seed_from_u64(0))
                .is_err()
        );
    }
}

/// The fixture with every point's index stored in its time lag, so a corrupted point can be traced back to
/// its original (no corruption touches the time lag).
fn tagged() -> Sample {
    let mut s = fixture::sample(5, true);
    for (i, p) in s.lidar.points.iter_mut().enumerate() {
        p.time_lag_s = i as f32;
    }
    s
}

/// Σ over the original points of min(displacement, cap), a removed point counting `cap`.
fn point_damage(clean: &Sample, out: &Sample, cap_m: f64) -> f64 {
    let mut moved = vec![cap_m; clean.lidar.len()];
    for q in &out.lidar.points {
        let p = &clean.lidar.points[q.time_lag_s as usize];
        let d = Vector3::new(q.x_m - p.x_m, q.y_m - p.y_m, q.z_m - p.z_m).norm();
        moved[q.time_lag_s as usize] = f64::from(d).min(cap_m);
    }
    moved.iter().sum()
}

/// Σ |Δ| over every image byte.
fn image_damage(clean: &Sample, out: &Sample) -> f64 {
    clean
        .cameras
        .iter()
        .zip(&out.cameras)
        .map(|(a, b)| {
            a.image
                .iter()
                .zip(b.image.iter())
                .map(|(x, y)| f64::from(x.abs_diff(*y)))
                .sum::<f64>()
        })
        .sum()
}

/// Σ over cameras of (rotation error in degrees + translation error in metres) of `lidar_from_camera`.
fn calibration_damage(clean: &Sample, out: &Sample) -> f64 {
    clean
        .cameras
        .iter()
        .zip(&out.cameras)
        .map(|(a, b)| {
            let d = a.lidar_from_camera.inverse() * b.lidar_from_camera;
            d.rotation.angle().to_degrees() + d.translation.vector.norm()
        })
        .sum()
}

fn strength(c: Corruption, clean: &Sample, out: &Sample) -> f64 {
    match c.sensor() {
        // A delayed frame moves every point and removes none: its displacement is not capped.
        Sensor::Lidar if c == Corruption::TemporalMisalignment => point_damage(clean, out, f64::INFINITY),
        Sensor::Lidar => point_damage(clean, out, 1.0),
        Sensor::Camera => image_damage(clean, out),
        Sensor::CameraCalibration => calibration_damage(clean, out),
    }
}

#[test]
fn strength_grows_strictly_with_severity() {
    let s = tagged();
    for c in Corruption::ALL {
        let values: Vec<f64> = (0..=5)
            .map(|sev| strength(c, &s, &apply(c, &s, sev, 11)))
            .collect();
        assert!(values[0].abs() < 1e-9, "{}: {values:?}", c.name());
        assert!(
            values.windows(2).all(|w| w[1] > w[0]),
            "{} not strictly increasing: {values:?}",
            c.name()
        );
    }
}

#[test]
fn corruptions_are_deterministic_and_keep_the_keyframe_first() {
    let s = fixture::sample(2, true);
    for c in Corruption::ALL {
        let a = apply(c, &s, 3, 99);
        assert_identical(&a, &apply(c, &s, 3, 99), c.name());
        assert!(a.keyframe_points <= a.lidar.len());
        let (kf, older) = a.lidar.points.split_at(a.keyframe_points);
        assert!(kf.iter().all(|p| p.time_lag_s == 0.0), "{}", c.name());
        assert!(older.iter().all(|p| p.time_lag_s > 0.0), "{}", c.name());
        assert_eq!(a.annotations.len(), s.annotations.len());
        assert_eq!(a.token, s.token);
    }
}

#[test]
fn temporal_misalignment_needs_ego_motion_and_beams_drop_whole_rings() {
    let s = fixture::sample(0, false);
    let still = CorruptionContext::hdl32e(EgoMotion::stationary());
    let out = Corruption::TemporalMisalignment
        .apply(&s, 5, &still, &mut ChaCha8Rng::seed_from_u64(0))
        .unwrap();
    assert_eq!(out.lidar, s.lidar, "a standing ego sees no temporal misalignment");
    let beams = still.beams;
    let ring_counts = |x: &Sample| {
        let mut n = vec![0usize; beams.beams];
        for p in &x.lidar.points[..x.keyframe_points] {
            n[beams.ring(p.x_m, p.y_m, p.z_m)] += 1;
        }
        n
    };
    let (before, after) = (
        ring_counts(&s),
        ring_counts(&apply(Corruption::BeamDropping, &s, 2, 4)),
    );
    let emptied = before
        .iter()
        .zip(&after)
        .filter(|(b, a)| **b > 0 && **a == 0)
        .count();
    let kept_whole = before
        .iter()
        .zip(&after)
        .filter(|(b, a)| **b > 0 && a == b)
        .count();
    assert_eq!(
        emptied + kept_whole,
        before.iter().filter(|b| **b > 0).count(),
        "rings are all or nothing"
    );
    assert_eq!(emptied, 8, "severity 2 drops a quarter of 32 rings");
}

#[test]
fn camera_dropout_blanks_whole_cameras() {
    let s = fixture::sample(1, true);
    for sev in 0..=5u8 {
        let out = apply(Corruption::CameraDropout, &s, sev, 3);
        let black = out
            .cameras
            .iter()
            .filter(|c| c.image.iter().all(|v| *v == 0))
            .count();
        assert_eq!(black, usize::from(sev));
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]
    #[test]
    fn point_loss_never_shrinks_with_severity(seed in 0u64..10_000, which in 0usize..5) {
        let c = [Corruption::Fog, Corruption::Rain, Corruption::Snow, Corruption::BeamDropping,
                 Corruption::IncompleteEcho][which];
        let s = fixture::sample(seed % 4, false);
        let counts: Vec<usize> = (0..=5).map(|sev| apply(c, &s, sev, seed).lidar.len()).collect();
        prop_assert!(counts.windows(2).all(|w| w[1] <= w[0]), "{}: {:?}", c.name(), counts);
    }
}
