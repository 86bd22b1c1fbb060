//! Criterion benches: one LiDAR sweep (32 x 1084 rays) and one camera image (400 x 225) in a tiny-preset world
//! with a spawned scene, seeded.

use calico_sim::SimConfig;
use calico_sim::camera::CameraModel;
use calico_sim::lidar::LidarModel;
use calico_sim::raycast::{Layer, Scene};
use calico_sim::traffic::spawn::spawn_scene;
use calico_sim::world::World;
use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::Vec3;
use rand::SeedableRng;

fn bench_sensors(c: &mut Criterion) {
    let cfg = SimConfig::tiny();
    let world = World::generate(&cfg.world, cfg.locations[0], 7);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let Some(actors) = spawn_scene(&world.grid, &cfg.traffic, 2.0, &mut rng) else {
        return;
    };
    let parts = actors
        .actors
        .iter()
        .enumerate()
        .flat_map(|(k, a)| a.global_parts(1.0).into_iter().map(move |p| (p, Some(k as u32))))
        .collect();
    let objects = Layer::new(parts);
    let empty = Layer::empty();
    let scene = Scene {
        grid: &world.grid,
        layers: [&world.statics, &empty, &objects],
    };
    let ego = actors.ego.state_at(1.0);
    let lidar = LidarModel::new(&cfg.lidar);
    let yaw = glamx::Rot3::from_rotation_z(ego.yaw_rad - std::f32::consts::FRAC_PI_2);
    let origin = Vec3::new(ego.xy[0], ego.xy[1], 1.84);
    c.bench_function("lidar_sweep_hdl32e_tiny_world", |b| {
        b.iter(|| lidar.scan(&scene, yaw, origin, 1))
    });
    let cam = CameraModel::rig(0.25).remove(0);
    let global_from_ego = Isometry3::from_parts(
        Translation3::new(f64::from(ego.xy[0]), f64::from(ego.xy[1]), 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), f64::from(ego.yaw_rad)),
    );
    let pose = global_from_ego * cam.ego_from_camera;
    c.bench_function("camera_front_400x225_tiny_world", |b| {
        b.iter(|| cam.render(&scene, &pose, 400.0))
    });
}

criterion_group!(benches, bench_sensors);
criterion_main!(benches);
