//! Every loss and op of calico-contrast run fused and generic (`calico_ops::OpsMode`): PRC, PLRC, RAPC, RAD and
//! the baselines (PointContrast, PLRC-grid, SimIPU, BEVDistill), and the bilinear BEV sampler. The loss and the
//! gradient of every input agree to 1e-4 (relative) in f32 and 1e-10 in f64, on the fused op's single-exp
//! path (unit features) and its exact two-pass path (norm-4 features).

mod common;

use calico_contrast::{
    BevFrame, LossConfig, bevdistill_dense, plrc, plrc_grid, point_contrast, prc, rad, rapc, sample_bev,
    simipu,
};
use calico_ops::testing::{ModeComparison, compare_modes};
use candle_core::{DType, Device, Tensor, Var};
use common::{features, mixed_regions, var};

fn tol(dtype: DType) -> f64 {
    if dtype == DType::F64 { 1e-10 } else { 1e-4 }
}

fn assert_agree(cmp: &ModeComparison, tol: f64, what: &str, inputs_with_grad: usize) {
    if let Err(e) = cmp.check(tol) {
        panic!("{what}: {e}");
    }
    let missing = cmp.without_gradient().len();
    assert_eq!(
        cmp.names.len() - missing,
        inputs_with_grad,
        "{what}: gradients {:?}",
        cmp.without_gradient()
    );
    assert!(
        cmp.fused.loss.is_finite() && cmp.fused.loss > 0.0,
        "{what}: loss {}",
        cmp.fused.loss
    );
}

type Loss = fn(&Tensor, &Tensor, &Tensor, &[i32], &LossConfig) -> calico_contrast::Result<Tensor>;

#[test]
fn every_point_loss_both_ways() {
    let (p, d) = (160, 24);
    let regions = mixed_regions(p);
    let cfg = LossConfig::calico();
    let losses: [(&str, Loss, usize); 7] = [
        ("prc", |a, b, _, r, c| prc(a, b, r, c), 2),
        ("plrc", |a, b, _, r, c| plrc(a, b, r, c), 2),
        ("rapc", |a, b, _, r, c| rapc(a, b, r, c), 2),
        ("rad (teacher detached)", |a, b, _, r, c| rad(a, b, r, c), 1),
        ("pointcontrast", |a, b, _, _, c| point_contrast(a, b, c), 2),
        ("plrc-grid", |a, b, _, r, c| plrc_grid(a, b, r, c), 2),
        ("simipu", |a, b, z, _, c| simipu(a, b, z, c), 3),
    ];
    for dtype in [DType::F32, DType::F64] {
        for norm in [1.0, 4.0] {
            let scaled = |seed| {
                features(p, d, seed)
                    .into_iter()
                    .map(|x| x * norm)
                    .collect::<Vec<_>>()
            };
            let (a, b, z) = (
                var(&scaled(1), p, d, dtype),
                var(&scaled(2), p, d, dtype),
                var(&scaled(3), p, d, dtype),
            );
            let vars = vec![
                ("a".to_string(), a.clone()),
                ("b".to_string(), b.clone()),
                ("z_cam".to_string(), z.clone()),
            ];
            for (name, f, with_grad) in losses {
                let cmp = compare_modes(&vars, || {
                    f(a.as_tensor(), b.as_tensor(), z.as_tensor(), &regions, &cfg)
                })
                .unwrap();
                assert_agree(
                    &cmp,
                    tol(dtype),
                    &format!("{name} {dtype:?} norm {norm}"),
                    with_grad,
                );
            }
        }
    }
}

#[test]
fn bev_sampling_and_bevdistill_both_ways() {
    let (b, c, nx, ny) = (2, 5, 9, 7);
    let frame = BevFrame::new(-4.5, -3.5, 1.0).unwrap();
    // Points inside, on the border (some corners outside the map) and outside.
    let pts: Vec<[f32; 2]> = (0..60)
        .map(|i| [-5.0 + 0.17 * i as f32, -4.0 + 0.13 * ((i * 7) % 60) as f32])
        .collect();
    let bidx: Vec<u32> = (0..60).map(|i| (i % 2) as u32).collect();
    let weights: Vec<f32> = (0..b * nx * ny).map(|i| ((i * 5) % 11) as f32 / 10.0).collect();
    for dtype in [DType::F32, DType::F64] {
        let map = |seed| {
            Var::from_tensor(
                &Tensor::from_vec(features(b * c * nx * ny, 1, seed), (b, c, nx, ny), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap(),
            )
            .unwrap()
        };
        let (m, t) = (map(4), map(5));
        let r = Tensor::from_vec(features(pts.len() * c, 1, 6), (pts.len(), c), &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap();
        let vars = vec![("map".to_string(), m.clone())];
        let cmp = compare_modes(&vars, || {
            let s = sample_bev(m.as_tensor(), &frame, &bidx, &pts)?;
            Ok::<_, calico_contrast::Error>((s * &r)?.sum_all()?)
        })
        .unwrap();
        assert_agree(&cmp, tol(dtype), &format!("bev sample {dtype:?}"), 1);

        let vars = vec![
            ("student".to_string(), m.clone()),
            ("teacher".to_string(), t.clone()),
        ];
        let cmp = compare_modes(&vars, || bevdistill_dense(m.as_tensor(), t.as_tensor(), &weights)).unwrap();
        assert_agree(&cmp, tol(dtype), &format!("bevdistill {dtype:?}"), 1);
    }
}
