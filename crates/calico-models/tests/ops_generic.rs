//! Every fused op of calico-models against its generic twin (the path a GPU and `CALICO_OPS=generic` take):
//! the loss `Σ op(..) ⊙ r` for a fixed seeded `r`, and the gradient of every input and weight, run once in each
//! `OpsMode` (f32: relative error ≤ 1e-4; f64 where the fused op has f64: ≤ 1e-10). Inputs with ties check
//! that the generic max-pool and segment max route the gradient to the same element as the fused ops.

use calico_models::camera::{FrustumIndices, LssConfig, LssTransform};
use calico_models::heads::{gaussian_focal_loss_sum, sigmoid_focal_loss_per_class, sigmoid_focal_loss_sum};
use calico_models::lidar::segment_max;
use calico_models::nn::{
    Activation, BatchNorm2d, BatchNormConfig, Conv2d, GridResample, LayerNorm, max_pool2d, softmax,
};
use calico_ops::testing::{ModeComparison, compare_modes};
use calico_ops::{OpsMode, with_ops_mode};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Conv2dConfig, VarBuilder, VarMap};

mod nn_common;

use nn_common::{seeded_as as seeded, trainable};

/// A scalar loss of the logits.
type LossFn<'a> = Box<dyn Fn(&Tensor) -> Tensor + 'a>;

const F32_TOL: f64 = 1e-4;
const F64_TOL: f64 = 1e-10;

fn tol(dtype: DType) -> f64 {
    if dtype == DType::F64 { F64_TOL } else { F32_TOL }
}

fn var(shape: &[usize], seed: u64, dtype: DType) -> Var {
    Var::from_tensor(&seeded(shape, seed, dtype)).unwrap()
}

/// `Σ y ⊙ r` with a seeded `r` of `y`'s shape.
fn weighted_sum(y: &Tensor, seed: u64) -> candle_core::Result<Tensor> {
    let r = seeded(y.dims(), seed, y.dtype());
    (y * r)?.sum_all()
}

fn assert_agree(cmp: &ModeComparison, tol: f64, what: &str) {
    if let Err(e) = cmp.check(tol) {
        panic!("{what}: {e}");
    }
    let missing = cmp.without_gradient();
    assert!(missing.is_empty(), "{what}: no gradient for {missing:?}");
}

fn with_input(x: &Var, mut vars: Vec<(String, Var)>) -> Vec<(String, Var)> {
    vars.push(("input".into(), x.clone()));
    vars
}

#[test]
fn conv2d_every_geometry_f32_and_f64() {
    // (kernel, stride, padding) on a 7 x 10 map: the stride-2 case has mixed parities (candle's backward fix).
    for dtype in [DType::F32, DType::F64] {
        for (k, stride, padding) in [(1, 1, 0), (3, 1, 1), (3, 2, 1), (2, 2, 0)] {
            for bias in [true, false] {
                let vm = VarMap::new();
                let vb = VarBuilder::from_varmap(&vm, dtype, &Device::Cpu);
                let cfg = Conv2dConfig {
                    padding,
                    stride,
                    ..Default::default()
                };
                let conv = if bias {
                    Conv2d::new(5, 6, k, cfg, vb).unwrap()
                } else {
                    Conv2d::new_no_bias(5, 6, k, cfg, vb).unwrap()
                };
                let x = var(&[2, 5, 7, 10], 1, dtype);
                let cmp = compare_modes(&with_input(&x, trainable(&vm)), || {
                    weighted_sum(&conv.forward(x.as_tensor()).unwrap(), 2)
                })
                .unwrap();
                assert_agree(
                    &cmp,
                    tol(dtype),
                    &format!("conv {k}x{k}/{stride} pad {padding} bias {bias} {dtype:?}"),
                );
            }
        }
    }
}

/// A batch norm (under `bn.`) with non-trivial affine parameters and running statistics.
fn batch_norm(vm: &VarMap, c: usize) -> BatchNorm2d {
    let vb = VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu);
    let bn = BatchNorm2d::new(c, BatchNormConfig::bev(), vb.pp("bn")).unwrap();
    let data = vm.data().lock().unwrap();
    let set = |name: &str, t: Tensor| data[name].set(&t).unwrap();
    set(
        "bn.weight",
        seeded(&[c], 11, DType::F32).affine(0.5, 1.2).unwrap(),
    );
    set("bn.bias", seeded(&[c], 12, DType::F32));
    set("bn.running_mean", seeded(&[c], 13, DType::F32));
    set(
        "bn.running_var",
        seeded(&[c], 14, DType::F32).affine(0.3, 1.0).unwrap(),
    );
    bn
}

fn running_stats(bn: &BatchNorm2d) -> Vec<f32> {
    let mut v = bn.running_mean().to_vec1::<f32>().unwrap();
    v.extend(bn.running_var().to_vec1::<f32>().unwrap());
    v
}

/// Sets the running statistics in `vm` back to `stats` (mean then variance).
fn restore_running_stats(vm: &VarMap, stats: &[f32]) {
    let c = stats.len() / 2;
    let data = vm.data().lock().unwrap();
    for (name, v) in data.iter() {
        let part = if name.ends_with("running_mean") {
            &stats[..c]
        } else if name.ends_with("running_var") {
            &stats[c..]
        } else {
            continue;
        };
        v.set(&Tensor::from_vec(part.to_vec(), c, &Device::Cpu).unwrap())
            .unwrap();
    }
}

#[test]
fn batch_norm_planes_and_rows_train_and_eval() {
    for shape in [&[2usize, 4, 5, 6][..], &[300, 8]] {
        for train in [true, false] {
            for act in [Activation::Identity, Activation::Relu] {
                let vm = VarMap::new();
                let bn = batch_norm(&vm, shape[1]);
                let x = Var::from_tensor(&seeded(shape, 3, DType::F32).affine(2.0, 0.3).unwrap()).unwrap();
                let before = running_stats(&bn);
                let after = std::cell::RefCell::new(Vec::new());
                let cmp = compare_modes(&with_input(&x, trainable(&vm)), || {
                    let y = bn.forward_act_t(x.as_tensor(), train, act).unwrap();
                    // Each mode starts from the same running statistics; record where it leaves them.
                    after.borrow_mut().push(running_stats(&bn));
                    restore_running_stats(&vm, &before);
                    weighted_sum(&y, 4)
                })
                .unwrap();
                let what = format!("batch norm {shape:?} train {train} {act:?}");
                assert_agree(&cmp, F32_TOL, &what);
                let after = after.into_inner();
                let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
                let err = calico_ops::testing::max_rel_err(&f64s(&after[0]), &f64s(&after[1]));
                assert!(err <= 1e-5, "{what}: running statistics differ by {err:e}");
                assert_eq!(
                    after[0] != before,
                    train,
                    "{what}: running statistics updated iff training"
                );
            }
        }
    }
}

#[test]
fn conv_bn_relu_train_and_eval() {
    for train in [true, false] {
        for act in [Activation::Identity, Activation::Relu] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
            let cfg = Conv2dConfig {
                padding: 1,
                stride: 2,
                ..Default::default()
            };
            let conv = Conv2d::new_no_bias(4, 6, 3, cfg, vb.pp("conv")).unwrap();
            let bn = batch_norm(&vm, 6);
            let x = var(&[2, 4, 9, 8], 5, DType::F32);
            let cmp = compare_modes(&with_input(&x, trainable(&vm)), || {
                weighted_sum(&conv.forward_bn_t(x.as_tensor(), &bn, act, train).unwrap(), 6)
            })
            .unwrap();
            assert_agree(&cmp, F32_TOL, &format!("conv + bn train {train} {act:?}"));
        }
    }
}

/// Integer-valued inputs in [-3, 3]: many ties inside every window and segment.
fn with_ties(shape: &[usize], seed: u64, dtype: DType) -> Var {
    Var::from_tensor(&(seeded(shape, seed, dtype) * 3.0).unwrap().round().unwrap()).unwrap()
}

#[test]
fn max_pool_routes_ties_like_the_fused_op() {
    for dtype in [DType::F32, DType::F64] {
        for (k, s, p) in [(3, 2, 1), (2, 2, 0), (3, 1, 1)] {
            let x = with_ties(&[2, 3, 9, 7], 7, dtype);
            let cmp = compare_modes(&with_input(&x, Vec::new()), || {
                weighted_sum(&max_pool2d(x.as_tensor(), k, s, p).unwrap(), 8)
            })
            .unwrap();
            // Ties are routed to the same element (a different one would be an O(1) error); overlapping
            // windows add their gradients in another order, hence the rounding tolerance.
            assert_agree(&cmp, tol(dtype), &format!("max pool {k}/{s} pad {p} {dtype:?}"));
        }
    }
}

#[test]
fn segment_max_routes_ties_like_the_fused_op() {
    let offsets = [0usize, 3, 4, 9, 25, 26, 40];
    let x = with_ties(&[40, 5], 9, DType::F32);
    let cmp = compare_modes(&with_input(&x, Vec::new()), || {
        weighted_sum(&segment_max(x.as_tensor(), &offsets).unwrap(), 10)
    })
    .unwrap();
    // Segments are disjoint: every input row gets at most one gradient, the same one, exactly.
    assert_agree(&cmp, 0.0, "segment max");
    // The generic twin also runs on f64 (the fused kernel is f32 only) and matches a plain loop.
    let x64 = seeded(&[40, 5], 9, DType::F64);
    let y = with_ops_mode(OpsMode::Generic, || segment_max(&x64, &offsets)).unwrap();
    let (v, y) = (x64.to_vec2::<f64>().unwrap(), y.to_vec2::<f64>().unwrap());
    for (w, got) in offsets.windows(2).zip(&y) {
        for (c, &g) in got.iter().enumerate() {
            let m = v[w[0]..w[1]].iter().map(|row| row[c]).fold(f64::MIN, f64::max);
            assert_eq!(g, m);
        }
    }
    assert_eq!(y.len(), offsets.len() - 1);
}

#[test]
fn grid_resample_focal_losses_softmax_layer_norm() {
    let r = GridResample::from_fn(
        (13, 11),
        (17, 15),
        |ox, oy| (ox as f32 * 0.8 - 0.7, oy as f32 * 0.75 - 0.4),
        &Device::Cpu,
    )
    .unwrap();
    let x = var(&[2, 3, 13, 11], 1, DType::F32);
    let cmp = compare_modes(&with_input(&x, Vec::new()), || {
        weighted_sum(&r.forward(x.as_tensor()).unwrap(), 2)
    })
    .unwrap();
    assert_agree(&cmp, F32_TOL, "grid resample");

    let logits = Var::from_tensor(&(seeded(&[2, 4, 6, 7], 3, DType::F32) * 4.0).unwrap()).unwrap();
    let soft = seeded(&[2, 4, 6, 7], 4, DType::F32).affine(0.5, 0.5).unwrap();
    let heat = soft
        .maximum(&soft.ge(0.9).unwrap().to_dtype(DType::F32).unwrap())
        .unwrap(); // some peaks = 1
    let class_w = Tensor::new(&[1.0f32, 0.5, 2.0, 0.25], &Device::Cpu).unwrap();
    let losses: [(&str, LossFn); 4] = [
        (
            "gaussian focal",
            Box::new(|x| gaussian_focal_loss_sum(x, &heat).unwrap()),
        ),
        (
            "sigmoid focal α",
            Box::new(|x| sigmoid_focal_loss_sum(x, &soft, 2.0, Some(0.25)).unwrap()),
        ),
        (
            "sigmoid focal",
            Box::new(|x| sigmoid_focal_loss_sum(x, &soft, 2.0, None).unwrap()),
        ),
        (
            "sigmoid focal per class",
            Box::new(|x| {
                let per = sigmoid_focal_loss_per_class(x, &soft, 2.0, None).unwrap();
                (per * &class_w).unwrap().sum_all().unwrap()
            }),
        ),
    ];
    for (what, f) in &losses {
        let cmp = compare_modes(&with_input(&logits, Vec::new()), || {
            Ok::<_, candle_core::Error>(f(logits.as_tensor()))
        })
        .unwrap();
        assert_agree(&cmp, F32_TOL, what);
    }

    let s = var(&[6, 5, 9], 5, DType::F32);
    for dim in [2, 1] {
        let cmp = compare_modes(&with_input(&s, Vec::new()), || {
            weighted_sum(&softmax(&(s.as_tensor() * 3.0)?, dim).unwrap(), 6)
        })
        .unwrap();
        assert_agree(&cmp, F32_TOL, &format!("softmax dim {dim}"));
    }

    let vm = VarMap::new();
    let ln = LayerNorm::new(9, 1e-5, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    for (name, v) in trainable(&vm) {
        v.set(
            &seeded(v.dims(), name.len() as u64, DType::F32)
                .affine(0.5, 1.0)
                .unwrap(),
        )
        .unwrap();
    }
    let cmp = compare_modes(&with_input(&s, trainable(&vm)), || {
        weighted_sum(&ln.forward(&s.as_tensor().affine(2.0, 0.5)?).unwrap(), 7)
    })
    .unwrap();
    assert_agree(&cmp, F32_TOL, "layer norm");
}

#[test]
fn lss_lift_and_bev_pool() {
    let mut cfg = LssConfig::tiny();
    cfg.downsample = 1;
    let vm = VarMap::new();
    let lss = LssTransform::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let d = lss.frustum().depth_bins();
    let [fh, fw] = cfg.feature_size_hw;
    let [nx, ny, nz] = cfg.grid.dims().unwrap();
    let (b, cams) = (1, 2);
    let n_voxels = b * nx * ny * nz;
    let points = b * cams * d * fh * fw;
    // Seeded voxel indices, clustered so that many points share a voxel, with some dropped points.
    let voxel: Vec<u32> = (0..points as u64)
        .map(|i| {
            let h = (i + 1)
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407)
                >> 33;
            if h % 11 == 0 {
                n_voxels as u32
            } else {
                (h % 4096) as u32 * 3
            }
        })
        .collect();
    let kept = voxel.iter().filter(|&&v| (v as usize) < n_voxels).count();
    let idx = FrustumIndices {
        voxel,
        n_voxels,
        kept,
    };
    let depth = Var::from_tensor(
        &candle_nn::ops::softmax(&seeded(&[b * cams, d, fh, fw], 1, DType::F32), 1).unwrap(),
    )
    .unwrap();
    let ctx = var(&[b * cams, cfg.out_channels, fh, fw], 2, DType::F32);
    let vars = vec![
        ("depth".to_string(), depth.clone()),
        ("context".to_string(), ctx.clone()),
    ];
    let cmp = compare_modes(&vars, || {
        weighted_sum(
            &lss.pool_indexed(depth.as_tensor(), ctx.as_tensor(), &idx, b)
                .unwrap(),
            3,
        )
    })
    .unwrap();
    assert_agree(&cmp, F32_TOL, "lss lift + bev pool");
}
