//! Loss values against hand-worked closed forms, limits, invariances, and fused = composed (values and
//! gradients), with finite-difference gradient checks in f64.

mod common;

use calico_contrast::losses::{
    plrc_grid_spec, plrc_spec, point_contrast_spec, prc_spec, rad_spec, rad_weights, rapc_spec,
    symmetric_instance_spec,
};
use calico_contrast::{LossConfig, NceSpec, composed_nce, plrc, point_contrast, prc, rad, rapc, simipu};
use candle_core::{DType, Device, Tensor};
use common::*;

fn cfg_tau(tau: f64) -> LossConfig {
    LossConfig {
        plrc_tau: tau,
        rapc_tau: tau,
        rad_tau: tau,
        point_contrast_tau: tau,
        ..LossConfig::calico()
    }
}

fn t(rows: &[[f64; 2]]) -> Tensor {
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    Tensor::from_vec(flat, (rows.len(), 2), &Device::Cpu).unwrap()
}

fn scalar(x: &Tensor) -> f64 {
    x.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

#[test]
fn point_contrast_closed_form() {
    // z1 = z2 = [e1, e2], τ = 1: each row has logits [1, 0] with the positive at 1:
    // −log(e / (e + 1)) = log(1 + 1/e) for both rows.
    let z = t(&[[1.0, 0.0], [0.0, 1.0]]);
    let v = scalar(&point_contrast(&z, &z, &cfg_tau(1.0)).unwrap());
    assert!((v - (1.0 + (-1f64).exp()).ln()).abs() < 1e-12, "{v}");
}

#[test]
fn plrc_and_rapc_closed_form() {
    // Points 0, 1 in region 0 with feature e1, point 2 semantic-less with e2, τ = 1, same in both views.
    // s = [[1,1,0],[1,1,0],[0,0,1]].
    let z = t(&[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
    let regions = [0, 0, -1];
    let cfg = cfg_tau(1.0);
    // PLRC: anchors 0, 1; Pos = {0, 1}; lse = log(2e + 1), mean positive logit 1 -> log(2e + 1) − 1 in both
    // directions.
    let e = 1f64.exp();
    let want_plrc = (2.0 * e + 1.0).ln() - 1.0;
    let v = scalar(&plrc(&z, &z, &regions, &cfg).unwrap());
    assert!((v - want_plrc).abs() < 1e-12, "{v} vs {want_plrc}");
    // RAPC: rows 0, 1 drop the other region-0 point: −log(e / (e + 1)); row 2 keeps all: −log(e / (e + 2)).
    let want_rapc = (2.0 * (1.0 + 1.0 / e).ln() + (1.0 + 2.0 / e).ln()) / 3.0;
    let v = scalar(&rapc(&z, &z, &regions, &cfg).unwrap());
    assert!((v - want_rapc).abs() < 1e-12, "{v} vs {want_rapc}");
    let alpha = cfg.prc_alpha;
    let v = scalar(&prc(&z, &z, &regions, &cfg).unwrap());
    assert!((v - (alpha * want_plrc + (1.0 - alpha) * want_rapc)).abs() < 1e-12);
}

#[test]
fn rad_closed_form_weights_regions_equally() {
    // Regions {0: 3 points, 1: 1 point, background: 1 point}: each region weighs 1/3 in total.
    let w = rad_weights(&[0, 0, 0, 1, -1]);
    let want = [1.0 / 9.0, 1.0 / 9.0, 1.0 / 9.0, 1.0 / 3.0, 1.0 / 3.0];
    assert!(w.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-15), "{w:?}");
    // Identical student/teacher features -> every point's InfoNCE is log 5, so the weighted mean is log 5.
    let z = t(&[[0.6, 0.8]; 5]);
    let v = scalar(&rad(&z, &z, &[0, 0, 0, 1, -1], &cfg_tau(0.1)).unwrap());
    assert!((v - 5f64.ln()).abs() < 1e-12);
}

#[test]
fn identical_features_give_log_of_candidate_count() {
    let p = 20;
    let z = Tensor::from_vec([0.6f64, 0.8].repeat(p), (p, 2), &Device::Cpu).unwrap();
    let regions = mixed_regions(p);
    let cfg = LossConfig::calico();
    let lp = (p as f64).ln();
    assert!((scalar(&plrc(&z, &z, &regions, &cfg).unwrap()) - lp).abs() < 1e-12);
    assert!((scalar(&point_contrast(&z, &z, &cfg).unwrap()) - lp).abs() < 1e-12);
    // RAPC: anchor of region r with n_r points has P − n_r + 1 candidates; semantic-less anchors have P.
    let mut want = 0.0;
    for &r in &regions {
        let n = if r < 0 {
            1
        } else {
            regions.iter().filter(|&&x| x == r).count()
        };
        want += ((p - n + 1) as f64).ln() / p as f64;
    }
    assert!((scalar(&rapc(&z, &z, &regions, &cfg).unwrap()) - want).abs() < 1e-12);
}

#[test]
fn perfectly_separated_features_give_near_zero() {
    // One-hot features per point, τ = 0.01: exp(−1/τ) ≈ 4e−44.
    let p = 6;
    let eye = Tensor::eye(p, DType::F64, &Device::Cpu).unwrap();
    let cfg = cfg_tau(0.01);
    assert!(scalar(&point_contrast(&eye, &eye, &cfg).unwrap()) < 1e-30);
    let regions = [0, 0, 1, 2, -1, -1];
    assert!(scalar(&rapc(&eye, &eye, &regions, &cfg).unwrap()) < 1e-30);
    assert!(scalar(&rad(&eye, &eye, &regions, &cfg).unwrap()) < 1e-30);
    // Regions of one point: PLRC -> 0 as well.
    assert!(scalar(&plrc(&eye, &eye, &[0, 1, 2, 3, -1, -1], &cfg).unwrap()) < 1e-30);
    // PLRC's floor with same-region points identical is mean log |Pos(i)|: region 0 has 2 points.
    let z = t(&[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
    let v = scalar(
        &plrc(
            &z,
            &z,
            &[0, 0, -1],
            &LossConfig {
                plrc_tau: 0.01,
                ..cfg
            },
        )
        .unwrap(),
    );
    assert!((v - 2f64.ln()).abs() < 1e-12, "{v}");
}

#[test]
fn scene_without_semantic_rich_points() {
    let p = 16;
    let (a, b) = (features(p, 8, 1), features(p, 8, 2));
    let regions = vec![-1; p];
    let cfg = LossConfig::calico();
    let (v, ga, gb) = value_and_grads(&a, &b, p, 8, DType::F64, |x, y| plrc(x, y, &regions, &cfg));
    assert_eq!(v, 0.0);
    assert!(ga.iter().chain(&gb).all(|&g| g == 0.0));
    let (v_prc, ..) = value_and_grads(&a, &b, p, 8, DType::F64, |x, y| prc(x, y, &regions, &cfg));
    let (v_rapc, ..) = value_and_grads(&a, &b, p, 8, DType::F64, |x, y| rapc(x, y, &regions, &cfg));
    assert!((v_prc - (1.0 - cfg.prc_alpha) * v_rapc).abs() < 1e-12);
    // RAD: one background region = plain InfoNCE mean.
    let cfg1 = LossConfig {
        point_contrast_tau: cfg.rad_tau,
        ..cfg.clone()
    };
    let (v_rad, ..) = value_and_grads(&a, &b, p, 8, DType::F64, |x, y| rad(x, y, &regions, &cfg));
    let (v_nce, ..) = value_and_grads(&a, &b, p, 8, DType::F64, |x, y| point_contrast(x, y, &cfg1));
    assert!((v_rad - v_nce).abs() < 1e-12);
}

fn all_specs(p: usize) -> Vec<(&'static str, NceSpec)> {
    let regions = mixed_regions(p);
    let cfg = LossConfig::calico();
    vec![
        ("plrc", plrc_spec(&regions, &cfg)),
        ("rapc", rapc_spec(&regions, &cfg)),
        ("prc", prc_spec(&regions, &cfg)),
        ("rad", rad_spec(&regions, &cfg)),
        ("pointcontrast", point_contrast_spec(p, &cfg)),
        ("plrc_grid", plrc_grid_spec(&regions, &cfg)),
        ("simipu_term", symmetric_instance_spec(p, 0.07, 1.0)),
    ]
}

#[test]
fn fused_equals_composed_values_and_gradients_f64() {
    let (p, d) = (37, 5);
    let (a, b) = (features(p, d, 11), features(p, d, 12));
    for (name, spec) in all_specs(p) {
        let (vf, gaf, gbf) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| {
            fused_nce_only(x, y, spec.clone())
        });
        let (vc, gac, gbc) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| composed_nce(x, y, &spec));
        assert!(
            (vf - vc).abs() < 1e-12 * vc.abs().max(1.0),
            "{name}: {vf} vs {vc}"
        );
        assert!(max_abs_diff(&gaf, &gac) < 1e-12, "{name} grad a");
        assert!(max_abs_diff(&gbf, &gbc) < 1e-12, "{name} grad b");
        assert!(gaf.iter().any(|&g| g != 0.0), "{name} has zero gradient");
    }
}

#[test]
fn fused_equals_composed_on_the_exact_fallback_path() {
    // Features of norm 8 make 2σ = 2·64/τ exceed the fast path's bound, so the two-pass kernels run.
    let (p, d) = (29, 4);
    let scale = |v: Vec<f64>| v.into_iter().map(|x| 8.0 * x).collect::<Vec<_>>();
    let (a, b) = (scale(features(p, d, 13)), scale(features(p, d, 14)));
    for (name, spec) in all_specs(p) {
        let (vf, gaf, gbf) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| {
            fused_nce_only(x, y, spec.clone())
        });
        let (vc, gac, gbc) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| composed_nce(x, y, &spec));
        assert!(
            (vf - vc).abs() < 1e-10 * vc.abs().max(1.0),
            "{name}: {vf} vs {vc}"
        );
        assert!(max_abs_diff(&gaf, &gac) < 1e-10, "{name} grad a");
        assert!(max_abs_diff(&gbf, &gbc) < 1e-10, "{name} grad b");
    }
}

#[test]
fn fused_f32_is_close_to_f64() {
    let (p, d) = (300, 16);
    let (a, b) = (features(p, d, 5), features(p, d, 6));
    // Unit features take the single-exp path in f32; norm-4 features the exact two-pass path.
    for norm in [1.0, 4.0] {
        let (a, b): (Vec<f64>, Vec<f64>) = (
            a.iter().map(|x| x * norm).collect(),
            b.iter().map(|x| x * norm).collect(),
        );
        for (name, spec) in all_specs(p) {
            let (v32, ga32, _) = value_and_grads(&a, &b, p, d, DType::F32, |x, y| {
                fused_nce_only(x, y, spec.clone())
            });
            let (v64, ga64, _) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| {
                fused_nce_only(x, y, spec.clone())
            });
            assert!(
                (v32 - v64).abs() < 2e-6 * v64.abs(),
                "{name} norm {norm}: {v32} vs {v64}"
            );
            let gmax = ga64.iter().fold(0.0f64, |m, g| m.max(g.abs()));
            assert!(
                max_abs_diff(&ga32, &ga64) < 1e-4 * gmax,
                "{name} norm {norm} f32 grad"
            );
        }
    }
}

#[test]
fn gradients_match_finite_differences() {
    let (p, d) = (12, 4);
    let (a, b) = (features(p, d, 21), features(p, d, 22));
    let h = 1e-6;
    for (name, spec) in all_specs(p) {
        let f = |x: &Tensor, y: &Tensor| fused_nce_only(x, y, spec.clone());
        let (_, ga, gb) = value_and_grads(&a, &b, p, d, DType::F64, f);
        for idx in [0, 7, 19, 33, p * d - 1] {
            for (which, g) in [(0, &ga), (1, &gb)] {
                let mut plus = if which == 0 { a.clone() } else { b.clone() };
                let mut minus = plus.clone();
                plus[idx] += h;
                minus[idx] -= h;
                let eval = |v: &[f64]| {
                    let (x, y) = if which == 0 { (v, &b[..]) } else { (&a[..], v) };
                    value_and_grads(x, y, p, d, DType::F64, f).0
                };
                let num = (eval(&plus) - eval(&minus)) / (2.0 * h);
                assert!(
                    (num - g[idx]).abs() < 1e-7,
                    "{name} input {which} [{idx}]: fd {num} vs {}",
                    g[idx]
                );
            }
        }
    }
}

fn permuted(data: &[f64], d: usize, perm: &[usize]) -> Vec<f64> {
    perm.iter()
        .flat_map(|&i| data[i * d..(i + 1) * d].to_vec())
        .collect()
}

#[test]
fn invariant_to_permuting_points_and_symmetric_to_swapping_views() {
    let (p, d) = (40, 6);
    let (a, b, c) = (features(p, d, 31), features(p, d, 32), features(p, d, 33));
    let regions = mixed_regions(p);
    let perm: Vec<usize> = (0..p).map(|i| (i * 17 + 3) % p).collect();
    let regions_p: Vec<i32> = perm.iter().map(|&i| regions[i]).collect();
    let (ap, bp) = (permuted(&a, d, &perm), permuted(&b, d, &perm));
    for (name, spec) in all_specs(p) {
        let spec_p = NceSpec {
            regions: regions_p.clone(),
            terms: spec
                .terms
                .iter()
                .map(|t| calico_contrast::NceTerm {
                    anchor_weight: perm.iter().map(|&i| t.anchor_weight[i]).collect(),
                    ..t.clone()
                })
                .collect(),
        };
        let (v, ..) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| {
            fused_nce_only(x, y, spec.clone())
        });
        let (vp, ..) = value_and_grads(&ap, &bp, p, d, DType::F64, |x, y| {
            fused_nce_only(x, y, spec_p.clone())
        });
        assert!((v - vp).abs() < 1e-12, "{name} permutation");
        if spec.terms.iter().all(|t| t.symmetric) {
            let (vs, ..) = value_and_grads(&b, &a, p, d, DType::F64, |x, y| {
                fused_nce_only(x, y, spec.clone())
            });
            assert!((v - vs).abs() < 1e-12, "{name} view swap");
        }
    }
    // SimIPU: its intra term is symmetric in the two LiDAR views.
    let cfg = LossConfig::calico();
    let cam = var(&c, p, d, DType::F64);
    let (v1, ..) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| {
        simipu(x, y, cam.as_tensor(), &cfg)
    });
    let no_inter = LossConfig {
        simipu: calico_contrast::SimIpuConfig {
            inter_weight: 0.0,
            ..cfg.simipu.clone()
        },
        ..cfg
    };
    let (v2, ..) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| {
        simipu(x, y, cam.as_tensor(), &no_inter)
    });
    let (v3, ..) = value_and_grads(&b, &a, p, d, DType::F64, |x, y| {
        simipu(x, y, cam.as_tensor(), &no_inter)
    });
    assert!(v1 > v2 && (v2 - v3).abs() < 1e-12);
}

#[test]
fn rad_teacher_gets_no_gradient() {
    let (p, d) = (10, 3);
    let (a, b) = (features(p, d, 41), features(p, d, 42));
    let regions = mixed_regions(p);
    let (_, gs, gt) = value_and_grads(&a, &b, p, d, DType::F64, |s, t| {
        rad(s, t, &regions, &LossConfig::calico())
    });
    assert!(gs.iter().any(|&g| g != 0.0));
    assert!(gt.iter().all(|&g| g == 0.0));
}

mod props {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn prc_is_nonnegative_and_view_symmetric(seed in 0u64..1000, p in 2usize..30, nreg in 1i32..5) {
            let d = 4;
            let (a, b) = (features(p, d, seed), features(p, d, seed + 7));
            let regions: Vec<i32> = (0..p).map(|i| ((i as i32 * 7 + seed as i32) % (nreg + 1)) - 1).collect();
            let cfg = LossConfig::calico();
            let (v, ..) = value_and_grads(&a, &b, p, d, DType::F64, |x, y| prc(x, y, &regions, &cfg));
            let (vs, ..) = value_and_grads(&b, &a, p, d, DType::F64, |x, y| prc(x, y, &regions, &cfg));
            prop_assert!(v >= 0.0);
            prop_assert!((v - vs).abs() < 1e-12);
        }
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let (p, d) = (300, 32);
    let (a, b) = (features(p, d, 51), features(p, d, 52));
    let spec = prc_spec(&mixed_regions(p), &LossConfig::calico());
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            value_and_grads(&a, &b, p, d, DType::F32, |x, y| {
                fused_nce_only(x, y, spec.clone())
            })
        })
    };
    let (v1, ga1, gb1) = run(1);
    let (v3, ga3, gb3) = run(3);
    assert_eq!(v1.to_bits(), v3.to_bits());
    assert_eq!(ga1, ga3);
    assert_eq!(gb1, gb3);
}
