//! Full semantic pooling (clip, GPF, 2-D DBSCAN, filters) of one seeded synthetic keyframe (~34k points) on
//! one thread: the per-keyframe cost of `cargo xtask pool`.

use calico_cluster::synthetic::{SceneConfig, driving_scene};
use calico_cluster::{PoolingConfig, SemanticPooling};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

fn bench(c: &mut Criterion) {
    let pts = driving_scene(&SceneConfig::sweep(0)).points;
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("thread pool");
    let mut pooling = SemanticPooling::new(PoolingConfig::nuscenes()).expect("config");
    let mut regions = Vec::new();
    let mut group = c.benchmark_group("pooling");
    group.throughput(Throughput::Elements(pts.len() as u64));
    group.bench_function("keyframe", |b| {
        b.iter(|| one.install(|| pooling.run_into(&pts, &mut regions)))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
