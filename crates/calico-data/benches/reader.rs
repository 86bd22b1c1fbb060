//! Criterion benches of the nuScenes reader on a seeded fixture: `.pcd.bin` parsing, the 10-sweep aggregation,
//! one full keyframe (10 sweeps + 6 images + boxes) and the 6×200×200 map target.

use calico_data::LoadOptions;
use calico_data::nuscenes::NuScenes;
use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
use calico_data::nuscenes::lidar::read_pcd_bin;
use calico_geometry::BevGrid;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

fn bench_reader(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    // nuScenes-sized sweeps (34k points, 20 Hz) but small images, so the bench setup stays quick.
    let spec = FixtureSpec {
        image_size: Some([800, 450]),
        ..FixtureSpec::realistic(1, 3)
    };
    write_fixture(dir.path(), &spec).expect("fixture");
    let nusc = NuScenes::open(dir.path(), &spec.version).expect("open");
    let sample = nusc.scene_samples(0)[2];
    let key = nusc.keyframe(sample, "LIDAR_TOP").expect("lidar");
    let path = nusc.root().join(&nusc.tables().sample_data[key].filename);

    let mut g = c.benchmark_group("nuscenes_reader");
    g.sample_size(20);
    g.throughput(Throughput::Elements(spec.points_per_sweep as u64));
    g.bench_function("read_pcd_bin_34k", |b| {
        b.iter(|| read_pcd_bin(&path).expect("read"))
    });
    g.throughput(Throughput::Elements(10 * spec.points_per_sweep as u64));
    g.bench_function("multisweep_10x34k", |b| {
        b.iter(|| nusc.multisweep(sample, 10, 1.0).expect("sweep"))
    });
    g.throughput(Throughput::Elements(1));
    let options = LoadOptions::nuscenes();
    g.bench_function("load_keyframe_10_sweeps_6_images_800x450", |b| {
        b.iter(|| nusc.load(sample, &options).expect("load"))
    });
    let grid = BevGrid::new([-50.0, 50.0], [-50.0, 50.0], 0.5).expect("grid");
    g.bench_function("map_target_6x200x200", |b| {
        b.iter(|| nusc.map_target(sample, &grid).expect("map"))
    });
    g.finish();
}

criterion_group!(benches, bench_reader);
criterion_main!(benches);
