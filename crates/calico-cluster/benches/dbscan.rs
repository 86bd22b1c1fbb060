//! DBSCAN on seeded synthetic driving clouds: one sweep (~34k points) and ten sweeps (~340k points), 3-D at
//! eps 0.5 m / 5 samples and 2-D (x, y) at eps 0.75 m / 5 samples, on rayon's default pool and on one thread.

use calico_cluster::synthetic::{SceneConfig, driving_scene};
use calico_cluster::{BorderRule, Clustering, Dbscan, DbscanParams, Dims};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};

fn clouds() -> [(&'static str, Vec<[f32; 3]>); 2] {
    [
        ("34k", driving_scene(&SceneConfig::sweep(0)).points),
        ("340k", driving_scene(&SceneConfig::ten_sweeps(0)).points),
    ]
}

fn configs() -> [(&'static str, DbscanParams); 2] {
    let border = BorderRule::NearestCore;
    [
        (
            "3d",
            DbscanParams {
                eps_m: 0.5,
                min_samples: 5,
                dims: Dims::Xyz,
                border,
            },
        ),
        (
            "2d",
            DbscanParams {
                eps_m: 0.75,
                min_samples: 5,
                dims: Dims::Xy,
                border,
            },
        ),
    ]
}

fn bench(c: &mut Criterion) {
    let clouds = clouds();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("thread pool");
    for (group_name, pool) in [("dbscan", None), ("dbscan_1thread", Some(&one))] {
        let mut group = c.benchmark_group(group_name);
        group.sample_size(20);
        for (dim_name, params) in configs() {
            for (size_name, pts) in &clouds {
                group.throughput(Throughput::Elements(pts.len() as u64));
                let mut dbscan = Dbscan::new(params.clone()).expect("params");
                let mut out = Clustering::default();
                let id = BenchmarkId::from_parameter(format!("{dim_name}/{size_name}"));
                group.bench_function(id, |b| {
                    b.iter(|| match pool {
                        Some(p) => p.install(|| dbscan.run_into(pts, &mut out)),
                        None => dbscan.run_into(pts, &mut out),
                    })
                });
            }
        }
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
