//! Criterion benches of every loss, forward and forward+backward, at P = N + M = 2048 and 4096 points,
//! D = 128, on seeded inputs (`examples/shared/inputs.rs`, the same inputs as the PyTorch comparison).
//!
//! Ids: `<loss>/fwd/<points>` and `<loss>/fwd_bwd/<points>`. For `bevdistill`, `<points>` is the number of
//! BEV cells (`[1, 128, 64, 32]` and `[1, 128, 64, 64]`). `cargo bench -p calico-contrast`
//! (use `RAYON_NUM_THREADS=2` to compare with the 2-thread PyTorch figures).

#[path = "../examples/shared/inputs.rs"]
mod inputs;

use std::time::Duration;

use calico_contrast::{
    LossConfig, bevdistill_dense, plrc, plrc_grid, point_contrast, prc, rad, rapc, simipu,
};
use candle_core::{Device, Tensor, Var};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use inputs::D;

type LossFn<'a> = Box<dyn Fn() -> calico_contrast::Result<Tensor> + 'a>;

fn var(v: &[f32], shape: &[usize]) -> Var {
    let t = Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap_or_else(|e| panic!("bench input: {e}"));
    Var::from_tensor(&t).unwrap_or_else(|e| panic!("bench var: {e}"))
}

fn bench_losses(c: &mut Criterion) {
    let cfg = LossConfig::calico();
    for p in [2048usize, 4096] {
        let x = inputs::make(p, 2026 + p as u64);
        let (z1, z2, zc) = (var(&x.z1, &[p, D]), var(&x.z2, &[p, D]), var(&x.zc, &[p, D]));
        let [mx, my] = x.map_dims;
        let sm = var(&x.student_map, &[1, D, mx, my]);
        let tm = Tensor::from_vec(x.teacher_map.clone(), (1, D, mx, my), &Device::Cpu)
            .unwrap_or_else(|e| panic!("{e}"));
        let (a, b, zc) = (z1.as_tensor(), z2.as_tensor(), zc.as_tensor());
        let r = &x.regions;
        let losses: Vec<(&str, LossFn)> = vec![
            ("prc", Box::new(|| prc(a, b, r, &cfg))),
            ("plrc", Box::new(|| plrc(a, b, r, &cfg))),
            ("rapc", Box::new(|| rapc(a, b, r, &cfg))),
            ("rad", Box::new(|| rad(a, b, r, &cfg))),
            ("pointcontrast", Box::new(|| point_contrast(a, b, &cfg))),
            ("plrc_grid", Box::new(|| plrc_grid(a, b, &x.grid_regions, &cfg))),
            ("simipu", Box::new(|| simipu(a, b, zc, &cfg))),
            (
                "bevdistill",
                Box::new(|| bevdistill_dense(sm.as_tensor(), &tm, &x.fg_weights)),
            ),
        ];
        for (name, f) in &losses {
            let mut g = c.benchmark_group(*name);
            g.sample_size(10)
                .warm_up_time(Duration::from_millis(500))
                .measurement_time(Duration::from_secs(3));
            g.bench_function(BenchmarkId::new("fwd", p), |bench| {
                bench.iter(|| f().unwrap_or_else(|e| panic!("{name}: {e}")))
            });
            g.bench_function(BenchmarkId::new("fwd_bwd", p), |bench| {
                bench.iter(|| {
                    f().and_then(|l| Ok(l.backward()?))
                        .unwrap_or_else(|e| panic!("{name}: {e}"))
                })
            });
            g.finish();
        }
    }
}

criterion_group!(benches, bench_losses);
criterion_main!(benches);
