//! Every layer against a dense 3-D convolution computed naively on small grids: output sites, forward and the
//! gradients of features, weight and bias, on the fused path and on the generic path, in f64 and f32.

mod common;

use calico_ops::{OpsMode, with_ops_mode};
use calico_sparse::{
    ConvGeometry, IndexKey, RulebookCache, SparseConv3d, SparseConvConfig, SparseInverseConv3d, SparseTensor,
    SubMConv3d,
};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::*;

/// One layer configuration on one random grid.
struct Case {
    shape: [usize; 3],
    batch: usize,
    density: f64,
    c_in: usize,
    c_out: usize,
    cfg: SparseConvConfig,
}

/// Tolerance of a path against the f64 oracle.
fn tol(dtype: DType) -> f64 {
    match dtype {
        DType::F64 => 1e-12,
        _ => 2e-6,
    }
}

/// Runs `layer` on the case's random input and checks output sites, values and gradients against the dense
/// oracle.
fn check(case: &Case, seed: u64, submanifold: bool, dtype: DType, mode: OpsMode) {
    let dev = Device::Cpu;
    let coords = random_sites(seed, case.shape, case.batch, case.density);
    let n = coords.len();
    let xv = random_var(seed + 1, n, case.c_in, dtype);
    let x =
        SparseTensor::from_coords(xv.as_tensor().clone(), coords.clone(), case.shape, case.batch).unwrap();
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, dtype, &dev);
    let mut cache = RulebookCache::new();
    let (y, weight, bias, geometry) = with_ops_mode(mode, || {
        if submanifold {
            let l = SubMConv3d::new(case.c_in, case.c_out, case.cfg, Some(IndexKey::from("k")), vb).unwrap();
            seed_varmap(&vm, seed + 2);
            let g = ConvGeometry::submanifold(case.cfg.kernel, case.cfg.dilation).unwrap();
            (
                l.forward(&x, &mut cache).unwrap(),
                l.weight().clone(),
                l.bias().cloned(),
                g,
            )
        } else {
            let l = SparseConv3d::new(case.c_in, case.c_out, case.cfg, None, vb).unwrap();
            seed_varmap(&vm, seed + 2);
            let g = ConvGeometry::strided(
                case.cfg.kernel,
                case.cfg.stride,
                case.cfg.padding,
                case.cfg.dilation,
            )
            .unwrap();
            (
                l.forward(&x, &mut cache).unwrap(),
                l.weight().clone(),
                l.bias().cloned(),
                g,
            )
        }
    });
    let input = Dense::from_sparse(
        &coords,
        &values(xv.as_tensor()),
        case.c_in,
        case.shape,
        case.batch,
    );
    let outs = if submanifold {
        coords.clone()
    } else {
        dense_output_sites(&geometry, &input)
    };
    assert_eq!(y.sites().coords(), &outs[..], "output sites");
    let (w, b) = (values(&weight), bias.as_ref().map(values));
    let want = dense_conv(&geometry, &input, &outs, &w, b.as_deref(), case.c_out);
    let got = values(y.features());
    assert!(
        rel_err(&got, &want) < tol(dtype),
        "forward: {}",
        rel_err(&got, &want)
    );

    let r = random_vec(seed + 3, outs.len() * case.c_out);
    let grads = grads_of_dot(y.features(), &r, mode);
    let (dx, dw) = dense_conv_grads(&geometry, &input, &coords, &outs, &w, &r, case.c_out);
    let got_dx = values(grads.get(xv.as_tensor()).unwrap());
    let got_dw = values(grads.get(&weight).unwrap());
    assert!(
        rel_err(&got_dx, &dx) < tol(dtype),
        "dx: {}",
        rel_err(&got_dx, &dx)
    );
    assert!(
        rel_err(&got_dw, &dw) < tol(dtype),
        "dw: {}",
        rel_err(&got_dw, &dw)
    );
    if let Some(bias) = &bias {
        let db: Vec<f64> = (0..case.c_out)
            .map(|c| r.iter().skip(c).step_by(case.c_out).sum())
            .collect();
        let got_db = values(grads.get(bias).unwrap());
        assert!(
            rel_err(&got_db, &db) < tol(dtype),
            "db: {}",
            rel_err(&got_db, &db)
        );
    }
}

fn each_path(f: impl Fn(DType, OpsMode)) {
    for dtype in [DType::F64, DType::F32] {
        for mode in [OpsMode::Fused, OpsMode::Generic] {
            f(dtype, mode);
        }
    }
}

#[test]
fn submanifold_layers_equal_the_dense_convolution_at_the_input_sites() {
    let cases = [
        Case {
            shape: [5, 6, 7],
            batch: 2,
            density: 0.3,
            c_in: 3,
            c_out: 4,
            cfg: SparseConvConfig::cube(3).with_bias(),
        },
        Case {
            shape: [4, 9, 8],
            batch: 1,
            density: 0.4,
            c_in: 2,
            c_out: 5,
            cfg: SparseConvConfig {
                kernel: [3, 1, 5],
                dilation: [1, 2, 2],
                ..SparseConvConfig::cube(1)
            },
        },
        Case {
            shape: [3, 3, 3],
            batch: 3,
            density: 0.9,
            c_in: 1,
            c_out: 1,
            cfg: SparseConvConfig::cube(5),
        },
    ];
    for (i, case) in cases.iter().enumerate() {
        each_path(|dtype, mode| check(case, 10 * i as u64, true, dtype, mode));
    }
}

#[test]
fn strided_layers_equal_the_dense_convolution_at_spconvs_output_sites() {
    let cube = SparseConvConfig::cube(3);
    let cases = [
        Case {
            shape: [7, 8, 9],
            batch: 2,
            density: 0.15,
            c_in: 3,
            c_out: 4,
            cfg: cube.with_stride([2; 3]).with_padding([1; 3]).with_bias(),
        },
        Case {
            shape: [6, 7, 5],
            batch: 1,
            density: 0.2,
            c_in: 2,
            c_out: 3,
            cfg: SparseConvConfig::cube(2).with_stride([2; 3]),
        },
        Case {
            shape: [5, 9, 9],
            batch: 2,
            density: 0.1,
            c_in: 4,
            c_out: 2,
            cfg: SparseConvConfig {
                kernel: [3, 3, 1],
                stride: [2, 1, 3],
                padding: [0, 2, 0],
                dilation: [1, 2, 1],
                bias: false,
            },
        },
        // mmdet3d's conv_out: a kernel and stride along one axis only.
        Case {
            shape: [5, 4, 4],
            batch: 1,
            density: 0.5,
            c_in: 3,
            c_out: 3,
            cfg: SparseConvConfig {
                kernel: [3, 1, 1],
                stride: [2, 1, 1],
                ..cube
            },
        },
    ];
    for (i, case) in cases.iter().enumerate() {
        each_path(|dtype, mode| check(case, 100 + 10 * i as u64, false, dtype, mode));
    }
}

#[test]
fn inverse_layers_equal_the_dense_transposed_convolution_back_at_the_input_sites() {
    let shape = [6, 7, 8];
    let (c_in, c_mid, c_out) = (2, 3, 4);
    let cfg = SparseConvConfig::cube(3).with_stride([2; 3]).with_padding([1; 3]);
    let geometry = ConvGeometry::strided(cfg.kernel, cfg.stride, cfg.padding, cfg.dilation).unwrap();
    each_path(|dtype, mode| {
        let dev = Device::Cpu;
        let coords = random_sites(7, shape, 2, 0.2);
        let x0 = SparseTensor::from_coords(
            random_var(8, coords.len(), c_in, dtype).as_tensor().clone(),
            coords.clone(),
            shape,
            2,
        )
        .unwrap();
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, dtype, &dev);
        let key = IndexKey::from("down1");
        let down = SparseConv3d::new(c_in, c_mid, cfg, Some(key.clone()), vb.pp("down")).unwrap();
        let up = SparseInverseConv3d::new(c_mid, c_out, cfg.with_bias(), key, vb.pp("up")).unwrap();
        seed_varmap(&vm, 9);
        let mut cache = RulebookCache::new();
        let mid = with_ops_mode(mode, || down.forward(&x0, &mut cache)).unwrap();
        // The inverse layer's own input: fresh features on the strided layer's output sites.
        let xv = random_var(10, mid.sites().len(), c_mid, dtype);
        let x = mid.with_features(xv.as_tensor().clone()).unwrap();
        let y = with_ops_mode(mode, || up.forward(&x, &mut cache)).unwrap();
        assert!(
            std::sync::Arc::ptr_eq(y.sites(), x0.sites()),
            "back on the input sites"
        );

        // Dense: y[tap(o, r)] += x[o] · W_r over the strided layer's outputs o.
        let input = Dense::from_sparse(&coords, &vec![0.0; coords.len() * c_in], c_in, shape, 2);
        let outs = mid.sites().coords().to_vec();
        let (w, b) = (values(up.weight()), values(up.bias().unwrap()));
        let xs = values(xv.as_tensor());
        let r = random_vec(11, coords.len() * c_out);
        let mut want = Dense::zeros(shape, 2, c_out);
        let (mut dx, mut dw) = (vec![0.0; xs.len()], vec![0.0; w.len()]);
        for (row, &o) in outs.iter().enumerate() {
            for k in 0..geometry.kernel_volume() {
                let Some(i) = tap(&geometry, o, geometry.offset(k), shape) else {
                    continue;
                };
                let cell = input.cell(i).unwrap();
                if !input.active[cell] {
                    continue;
                }
                let i_row = coords.iter().position(|&c| c == i).unwrap();
                for a in 0..c_mid {
                    for bb in 0..c_out {
                        let wv = w[(k * c_mid + a) * c_out + bb];
                        want.data[cell * c_out + bb] += xs[row * c_mid + a] * wv;
                        dx[row * c_mid + a] += wv * r[i_row * c_out + bb];
                        dw[(k * c_mid + a) * c_out + bb] += xs[row * c_mid + a] * r[i_row * c_out + bb];
                    }
                }
            }
        }
        let want: Vec<f64> = coords
            .iter()
            .flat_map(|&s| want.row(s).iter().zip(&b).map(|(v, b)| v + b).collect::<Vec<_>>())
            .collect();
        let got = values(y.features());
        assert!(
            rel_err(&got, &want) < tol(dtype),
            "inverse forward {mode:?}: {}",
            rel_err(&got, &want)
        );
        let grads = grads_of_dot(y.features(), &r, mode);
        let got_dx = values(grads.get(xv.as_tensor()).unwrap());
        let got_dw = values(grads.get(up.weight()).unwrap());
        assert!(
            rel_err(&got_dx, &dx) < tol(dtype),
            "inverse dx: {}",
            rel_err(&got_dx, &dx)
        );
        assert!(
            rel_err(&got_dw, &dw) < tol(dtype),
            "inverse dw: {}",
            rel_err(&got_dw, &dw)
        );
    });
}

#[test]
fn a_finite_difference_agrees_with_the_fused_weight_and_input_gradients() {
    // An oracle independent of the adjoint formulas: central differences of L = Σ y², f64.
    let dev = Device::Cpu;
    let coords = random_sites(21, [4, 5, 6], 1, 0.35);
    let xv = random_var(22, coords.len(), 2, DType::F64);
    let x = SparseTensor::from_coords(xv.as_tensor().clone(), coords, [4, 5, 6], 1).unwrap();
    let vm = VarMap::new();
    let cfg = SparseConvConfig::cube(3)
        .with_stride([2, 1, 2])
        .with_padding([1, 0, 1]);
    let layer = SparseConv3d::new(2, 3, cfg, None, VarBuilder::from_varmap(&vm, DType::F64, &dev)).unwrap();
    seed_varmap(&vm, 23);
    let loss = |x: &SparseTensor| -> f64 {
        let y = layer.forward(x, &mut RulebookCache::new()).unwrap();
        y.features()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    };
    let y = layer.forward(&x, &mut RulebookCache::new()).unwrap();
    let grads = y.features().sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let (gx, gw) = (
        values(grads.get(xv.as_tensor()).unwrap()),
        values(grads.get(layer.weight()).unwrap()),
    );
    let h = 1e-6;
    for (which, base, grad) in [(0, xv.as_tensor().clone(), gx), (1, layer.weight().clone(), gw)] {
        let v0 = values(&base);
        for idx in (0..v0.len()).step_by(7) {
            let at = |d: f64| {
                let mut v = v0.clone();
                v[idx] += d;
                let t = Tensor::from_vec(v, base.shape(), &dev).unwrap();
                if which == 0 {
                    loss(&x.with_features(t).unwrap())
                } else {
                    let vm2 = VarMap::new();
                    let l2 =
                        SparseConv3d::new(2, 3, cfg, None, VarBuilder::from_varmap(&vm2, DType::F64, &dev))
                            .unwrap();
                    vm2.data().lock().unwrap()["weight"].set(&t).unwrap();
                    let y = l2.forward(&x, &mut RulebookCache::new()).unwrap();
                    y.features()
                        .sqr()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar()
                        .unwrap()
                }
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            assert!(
                (fd - grad[idx]).abs() < 1e-6 * (1.0 + fd.abs()),
                "{which} {idx}: {fd} vs {}",
                grad[idx]
            );
        }
    }
}
