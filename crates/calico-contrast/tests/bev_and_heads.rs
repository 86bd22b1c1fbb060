//! The bilinear BEV sampler (values, zero padding, gradient vs finite differences), the projection head
//! (unit norm, every variable gets a gradient), and BEVDistill (Gaussian radius by hand, fused = composed).

mod common;

use calico_contrast::{
    BevBox, BevFrame, ProjectionHead, ProjectionHeadConfig, bevdistill_dense, bevdistill_dense_composed,
    foreground_weights, gaussian_radius, sample_bev,
};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use common::features;

fn map_f64(b: usize, c: usize, nx: usize, ny: usize, seed: u64) -> Vec<f64> {
    features(b * c * nx * ny, 1, seed)
        .iter()
        .enumerate()
        .map(|(i, v)| v * (1.0 + (i % 7) as f64))
        .collect()
}

#[test]
fn bilinear_weights_by_hand() {
    // Single channel 2 x 2 map [[1, 2], [3, 4]] (ix rows, iy columns), cell 1 m, origin (0, 0): cell centres at
    // 0.5 and 1.5. The point (1.0, 0.75) has u = 0.5, v = 0.25: (1·0.75 + 2·0.25)·0.5 + (3·0.75 + 4·0.25)·0.5 = 2.25.
    let map = Tensor::from_vec(vec![1f64, 2.0, 3.0, 4.0], (1, 1, 2, 2), &Device::Cpu).unwrap();
    let f = BevFrame::new(0.0, 0.0, 1.0).unwrap();
    // (0.0, 0.5): u = −0.5 → half of column ix = 0 only (the other corner is outside): 0.5 · 1 = 0.5.
    let pts = [[1.0, 0.75], [0.0, 0.5], [-5.0, -5.0]];
    let out = sample_bev(&map, &f, &[0, 0, 0], &pts)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    assert!((out[0] - 2.25).abs() < 1e-12, "{out:?}");
    assert!((out[1] - 0.5).abs() < 1e-12, "{out:?}");
    assert_eq!(out[2], 0.0);
}

#[test]
fn bilinear_gradient_matches_finite_differences() {
    let (b, c, nx, ny) = (2, 3, 5, 4);
    let data = map_f64(b, c, nx, ny, 3);
    let f = BevFrame::new(-2.0, -1.0, 0.5).unwrap();
    let pts = [[-1.3, -0.2], [0.1, 0.7], [-2.1, 0.95], [0.3, -0.9], [-0.6, 0.2]];
    let bidx = [0, 1, 1, 0, 1];
    let weights = features(pts.len() * c, 1, 9);
    let wt = Tensor::from_vec(weights.clone(), (pts.len(), c), &Device::Cpu).unwrap();
    let eval = |d: &[f64]| {
        let m = Tensor::from_vec(d.to_vec(), (b, c, nx, ny), &Device::Cpu).unwrap();
        let out = sample_bev(&m, &f, &bidx, &pts).unwrap();
        (out * &wt)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let v = Var::from_tensor(&Tensor::from_vec(data.clone(), (b, c, nx, ny), &Device::Cpu).unwrap()).unwrap();
    let loss = (sample_bev(v.as_tensor(), &f, &bidx, &pts).unwrap() * &wt)
        .unwrap()
        .sum_all()
        .unwrap();
    let g = loss
        .backward()
        .unwrap()
        .get(v.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let h = 1e-6;
    let mut touched = 0;
    for i in 0..data.len() {
        let (mut p, mut m) = (data.clone(), data.clone());
        p[i] += h;
        m[i] -= h;
        let num = (eval(&p) - eval(&m)) / (2.0 * h);
        assert!((num - g[i]).abs() < 1e-8, "cell {i}: fd {num} vs {}", g[i]);
        touched += usize::from(g[i] != 0.0);
    }
    assert!(touched > 10);
}

#[test]
fn projection_head_is_unit_norm_and_every_variable_gets_a_gradient() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let head = ProjectionHead::new(&ProjectionHeadConfig::calico(16), vb).unwrap();
    let x = Tensor::randn(0f32, 1.0, (64, 16), &Device::Cpu).unwrap();
    let z = head.forward(&x, true).unwrap();
    assert_eq!(z.dims(), &[64, 128]);
    let norms = z.sqr().unwrap().sum(1).unwrap().to_vec1::<f32>().unwrap();
    assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-5));
    let target = Tensor::randn(0f32, 1.0, (64, 128), &Device::Cpu).unwrap();
    let loss = (z * target).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut trained = 0;
    for (name, var) in data.iter() {
        if name.contains("running") {
            continue;
        }
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name} has no gradient"));
        let mag = g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(mag > 0.0, "{name} has a zero gradient");
        trained += 1;
    }
    assert_eq!(trained, 6, "fc1/fc2 weight+bias and bn weight+bias");
}

#[test]
fn gaussian_radius_by_hand() {
    // (h, w) = (4, 2), overlap 0.1: r1 = (6 + √(36 − 4·7.2/1.1))/2 = 4.5667, r2 = (12 + √(144 − 115.2))/2 = 8.683,
    // r3 = (−1.2 + √(1.44 + 11.52))/2 = 1.2; the minimum is 1.2.
    assert!((gaussian_radius(4.0, 2.0, 0.1) - 1.2).abs() < 1e-12);
    let r1 = (6.0 + (36.0f64 - 4.0 * 7.2 / 1.1).sqrt()) / 2.0;
    assert!(gaussian_radius(40.0, 40.0, 0.99) <= r1.max(40.0));
}

#[test]
fn foreground_gaussian_peaks_at_the_box_cell() {
    let f = BevFrame::new(0.0, 0.0, 1.0).unwrap();
    let bx = BevBox {
        center_xy_m: [4.5, 2.5],
        length_m: 4.0,
        width_m: 2.0,
        yaw_rad: 0.3,
    };
    let w = foreground_weights(&[bx], &f, 10, 6, 0.1, 1);
    // radius = max(1, ⌊1.2⌋) = 1, σ = 3/6 = 0.5: neighbours get exp(−1/(2·0.25)) = e^−2, diagonals e^−4.
    assert_eq!(w[4 * 6 + 2], 1.0);
    assert!((w[5 * 6 + 2] as f64 - (-2f64).exp()).abs() < 1e-7);
    assert!((w[5 * 6 + 3] as f64 - (-4f64).exp()).abs() < 1e-7);
    assert_eq!(w[6 * 6 + 2], 0.0);
    assert!(
        (w.iter().map(|&v| v as f64).sum::<f64>() - (1.0 + 4.0 * (-2f64).exp() + 4.0 * (-4f64).exp())).abs()
            < 1e-6
    );
}

#[test]
fn bevdistill_fused_equals_composed_and_closed_form() {
    let (b, c, nx, ny) = (2, 3, 4, 5);
    let s = map_f64(b, c, nx, ny, 1);
    let t = map_f64(b, c, nx, ny, 2);
    let w: Vec<f32> = (0..b * nx * ny).map(|i| ((i * 7) % 5) as f32 / 4.0).collect();
    let mk = |v: &[f64]| {
        Var::from_tensor(&Tensor::from_vec(v.to_vec(), (b, c, nx, ny), &Device::Cpu).unwrap()).unwrap()
    };
    let (vs, vt) = (mk(&s), mk(&t));
    let lf = bevdistill_dense(vs.as_tensor(), vt.as_tensor(), &w).unwrap();
    let gf = lf.backward().unwrap();
    let lc = bevdistill_dense_composed(vs.as_tensor(), vt.as_tensor(), &w).unwrap();
    let gc = lc.backward().unwrap();
    let (a, bb) = (lf.to_scalar::<f64>().unwrap(), lc.to_scalar::<f64>().unwrap());
    assert!((a - bb).abs() < 1e-12 * bb);
    let flat = |g: &candle_core::backprop::GradStore| {
        g.get(vs.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()
    };
    let (x, y) = (flat(&gf), flat(&gc));
    assert!(x.iter().zip(&y).all(|(p, q)| (p - q).abs() < 1e-12));
    assert!(gf.get(vt.as_tensor()).is_none(), "the teacher is detached");
    // By hand: Σ w Σ_c (s − t)² / Σ w.
    let mut num = 0.0;
    for bi in 0..b {
        for ci in 0..c {
            for cell in 0..nx * ny {
                let k = (bi * c + ci) * nx * ny + cell;
                num += w[bi * nx * ny + cell] as f64 * (s[k] - t[k]).powi(2);
            }
        }
    }
    let den: f64 = w.iter().map(|&v| v as f64).sum();
    assert!((a - num / den).abs() < 1e-12 * a);
}

#[test]
fn bev_box_from_a_nuscenes_box() {
    let b = calico_geometry::Box3d::new(nalgebra::Point3::new(1.0, -2.0, 0.5), [1.8, 4.5, 1.6], 0.7);
    let bb = BevBox::from(&b);
    assert_eq!(
        bb,
        BevBox {
            center_xy_m: [1.0, -2.0],
            length_m: 4.5,
            width_m: 1.8,
            yaw_rad: 0.7
        }
    );
}
