//! A small hand-made keyframe for tests, doctests and benches: a ray-cast 32-ring scan of a ground plane, a
//! round wall and two cars, on the nuScenes sensor mounting (LiDAR yawed −90° in the ego frame), with one older
//! sweep and optionally six small noise images.

use calico_data::{
    Annotation, CameraFrame, CameraId, ClassLabel, DetectionClass, LidarPoint, PointCloud, Sample,
};
use calico_geometry::Box3d;
use image::RgbImage;
use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::corrupt::BeamLayout;

/// Height of the sensor above the ground (m).
const SENSOR_HEIGHT_M: f32 = 1.84;

/// The nuScenes LIDAR_TOP mounting: 0.94 m ahead of the rear axle, 1.84 m up, yawed −90° (sensor +y = ego +x).
pub fn nuscenes_ego_from_lidar() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.94, 0.0, 1.84),
        UnitQuaternion::from_euler_angles(0.0, 0.0, -std::f64::consts::FRAC_PI_2),
    )
}

fn car(center_in_lidar: [f32; 2], yaw_rad: f32, token: &str) -> Annotation {
    Annotation {
        box_in_lidar: Box3d::new(
            Point3::new(center_in_lidar[0], center_in_lidar[1], -SENSOR_HEIGHT_M + 0.8),
            [1.9, 4.5, 1.6],
            yaw_rad,
        ),
        label: ClassLabel::Detection(DetectionClass::Car),
        category: "vehicle.car".into(),
        attribute: Some("vehicle.parked".into()),
        num_lidar_pts: 0,
        num_radar_pts: 0,
        instance_token: token.into(),
        visibility: None,
    }
}

/// Ray–box intersection distance (slab test in the box frame), `None` when the ray misses.
fn ray_box(dir: &Vector3<f32>, b: &Box3d) -> Option<f32> {
    let o = b.to_local(&Point3::origin());
    let d = b.to_local(&Point3::from(*dir)) - o;
    let half = [b.length_m() / 2.0, b.width_m() / 2.0, b.height_m() / 2.0];
    let (mut t0, mut t1) = (0.0f32, f32::MAX);
    for a in 0..3 {
        if d[a].abs() < 1e-9 {
            if o[a].abs() > half[a] {
                return None;
            }
            continue;
        }
        let (ta, tb) = ((-half[a] - o[a]) / d[a], (half[a] - o[a]) / d[a]);
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    (t0 <= t1 && t0 > 0.0).then_some(t0)
}

/// The fixture keyframe (deterministic from `seed`, which moves the cars a little and seeds the images).
pub fn sample(seed: u64, with_images: bool) -> Sample {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let jitter = rng.random_range(-1.0f32..1.0);
    // Sensor frame: +y is ego forward, +x is ego right.
    let annotations = vec![
        car(
            [3.5, 14.0 + jitter],
            std::f32::consts::FRAC_PI_2,
            "car-ahead-right",
        ),
        car(
            [-3.0, -11.0 - jitter],
            std::f32::consts::FRAC_PI_2 + 0.2,
            "car-behind-left",
        ),
    ];
    let beams = BeamLayout::hdl32e();
    let mut keyframe = Vec::new();
    for ring in 0..beams.beams {
        let t = ring as f32 / (beams.beams - 1) as f32;
        let elev =
            (beams.elevation_deg[0] + t * (beams.elevation_deg[1] - beams.elevation_deg[0])).to_radians();
        for step in 0..360 {
            let az = (step as f32).to_radians();
            let dir = Vector3::new(elev.cos() * az.cos(), elev.cos() * az.sin(), elev.sin());
            let ground = (elev < 0.0).then(|| SENSOR_HEIGHT_M / -elev.sin());
            let wall = 40.0 / elev.cos();
            let mut hit = (ground.unwrap_or(f32::MAX).min(wall), 20.0);
            for a in &annotations {
                if let Some(t) = ray_box(&dir, &a.box_in_lidar).filter(|&t| t < hit.0) {
                    // 2 cm inside the surface, as real returns of a box-annotated car are.
                    hit = (t + 0.02, 80.0);
                }
            }
            if hit.0 <= 70.0 {
                let p = dir * hit.0;
                keyframe.push(LidarPoint {
                    x_m: p.x,
                    y_m: p.y,
                    z_m: p.z,
                    intensity: hit.1,
                    time_lag_s: 0.0,
                });
            }
        }
    }
    let keyframe_points = keyframe.len();
    let sweep: Vec<LidarPoint> = keyframe
        .iter()
        .step_by(3)
        .map(|p| LidarPoint {
            y_m: p.y_m - 0.3,
            time_lag_s: 0.05,
            ..*p
        })
        .collect();
    keyframe.extend(sweep);
    let ego_from_lidar = nuscenes_ego_from_lidar();
    let cameras = if with_images {
        cameras(&ego_from_lidar, &mut rng)
    } else {
        Vec::new()
    };
    Sample {
        token: format!("fixture-{seed}"),
        scene_name: "fixture-scene".into(),
        timestamp_us: 1_600_000_000_000_000 + seed as i64 * 500_000,
        lidar: PointCloud { points: keyframe },
        keyframe_points,
        invalid_points_dropped: 0,
        ego_from_lidar,
        global_from_ego: Isometry3::from_parts(
            Translation3::new(400.0, 1100.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7),
        ),
        cameras,
        annotations,
    }
}

fn cameras(ego_from_lidar: &Isometry3<f64>, rng: &mut ChaCha8Rng) -> Vec<CameraFrame> {
    let yaws = [0.0f64, -55.0, 55.0, 180.0, 110.0, -110.0];
    CameraId::NUSCENES
        .into_iter()
        .zip(yaws)
        .map(|(camera, yaw_deg)| {
            // Camera frame: z forward, x right, y down; ego: x forward, y left, z up.
            let optical =
                UnitQuaternion::from_matrix(&Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0));
            let ego_from_camera = Isometry3::from_parts(
                Translation3::new(1.5, 0.0, 1.5),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_deg.to_radians()) * optical,
            );
            let image = RgbImage::from_fn(48, 27, |_, _| {
                image::Rgb([rng.random(), rng.random(), rng.random()])
            });
            CameraFrame {
                camera,
                image,
                intrinsics: Matrix3::new(30.0, 0.0, 24.0, 0.0, 30.0, 13.5, 0.0, 0.0, 1.0),
                ego_from_camera,
                lidar_from_camera: ego_from_lidar.inverse() * ego_from_camera,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cars_are_hit_and_rings_are_recovered() {
        let s = sample(0, true);
        let kf = &s.lidar.points[..s.keyframe_points];
        for a in &s.annotations {
            let n = kf
                .iter()
                .filter(|p| {
                    a.box_in_lidar
                        .contains_with_margin(&Point3::new(p.x_m, p.y_m, p.z_m), 0.01)
                })
                .count();
            assert!(n > 50, "{}: {n} points", a.instance_token);
        }
        let b = BeamLayout::hdl32e();
        let rings: std::collections::BTreeSet<usize> =
            kf.iter().map(|p| b.ring(p.x_m, p.y_m, p.z_m)).collect();
        assert!(rings.len() >= 28, "{} rings", rings.len());
        assert_eq!(s.cameras.len(), 6);
    }
}
