//! `FuserInit::PassThrough`: the fused map starts as `ReLU(BN(lidar))` whatever the camera says, the camera
//! weights still get gradients, and the rest of the model is the random model of the same seed.

mod lidar_common;

use calico_models::config::BevFusionConfig;
use calico_models::fuser::{ConvFuser, ConvFuserConfig, FuserInit};
use calico_models::model::{BevFusion, FUSER_WEIGHT, seeded_var_builder};
use candle_core::{DType, Tensor};
use candle_nn::VarMap;
use lidar_common::{cpu, randn_seeded};

fn fuser(cfg: &ConvFuserConfig, seed: u64) -> (VarMap, ConvFuser) {
    let vm = VarMap::new();
    let f = ConvFuser::new(cfg, seeded_var_builder(&vm, seed, DType::F32, &cpu()).pp("fuser")).unwrap();
    cfg.apply_init(&vm, FUSER_WEIGHT).unwrap();
    (vm, f)
}

fn var(vm: &VarMap, name: &str) -> Vec<f32> {
    let data = vm.data().lock().unwrap();
    data[name].as_tensor().flatten_all().unwrap().to_vec1().unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

/// The mean over batch and plane of `x (b, c, h, w)`, shape `(1, c, 1, 1)`.
fn channel_mean(x: &Tensor) -> Tensor {
    let m = x.mean_keepdim(3).and_then(|m| m.mean_keepdim(2));
    m.and_then(|m| m.mean_keepdim(0)).unwrap()
}

/// Train-mode BN with γ = 1, β = 0, eps 1e-3 (the fuser's initial BN), then ReLU, per channel of `x (b, c, h, w)`.
fn relu_bn(x: &Tensor) -> Tensor {
    let xc = x.broadcast_sub(&channel_mean(x)).unwrap();
    let var = channel_mean(&xc.sqr().unwrap());
    let y = xc.broadcast_div(&(var + 1e-3).unwrap().sqrt().unwrap()).unwrap();
    y.relu().unwrap()
}

#[test]
fn pass_through_fuser_ignores_the_camera_at_first_and_still_learns_it() {
    let cfg = ConvFuserConfig {
        in_channels: vec![3, 4],
        out_channels: 6,
        init: FuserInit::PassThrough,
    };
    let (vm, f) = fuser(&cfg, 7);
    let lid = randn_seeded(&[2, 4, 5, 5], 1).relu().unwrap();
    let (cam_a, cam_b) = (randn_seeded(&[2, 3, 5, 5], 2), randn_seeded(&[2, 3, 5, 5], 3));
    let ya = f.forward_t(&[&cam_a, &lid], true).unwrap();
    let yb = f.forward_t(&[&cam_b, &lid], true).unwrap();
    // The first 4 output channels are ReLU(BN(lidar)) exactly whatever the camera input.
    let want = relu_bn(&lid);
    for y in [&ya, &yb] {
        let err = max_abs_diff(&y.narrow(1, 0, 4).unwrap(), &want);
        assert!(
            err < 1e-4,
            "pass-through channels differ from ReLU(BN(lidar)) by {err}"
        );
    }
    // Channels 4 and 5 (past the LiDAR width) keep their random weights, so they see the camera.
    let d = max_abs_diff(&ya.narrow(1, 4, 2).unwrap(), &yb.narrow(1, 4, 2).unwrap());
    assert!(d > 1e-3, "the random channels do not depend on the camera");
    // The camera weights of the pass-through rows start at zero and get a non-zero gradient at once.
    let cam_var = vm.data().lock().unwrap()[FUSER_WEIGHT].clone();
    let loss = (ya * randn_seeded(&[2, 6, 5, 5], 4)).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let g: Vec<f32> = grads
        .get(cam_var.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let w = var(&vm, FUSER_WEIGHT);
    let row = 7 * 9;
    for o in 0..4 {
        let cam_part = &w[o * row..o * row + 3 * 9];
        assert!(
            cam_part.iter().all(|&v| v == 0.0),
            "row {o}: camera weights not zero"
        );
        let lid_part = &w[o * row + 3 * 9..(o + 1) * row];
        for (j, &v) in lid_part.iter().enumerate() {
            let want = if j == o * 9 + 4 { 1.0 } else { 0.0 };
            assert_eq!(v, want, "row {o}, LiDAR weight {j}");
        }
        let gc = &g[o * row..o * row + 3 * 9];
        assert!(
            gc.iter().any(|&v| v.abs() > 1e-6),
            "row {o}: no gradient to the camera weights"
        );
    }
}

#[test]
fn pass_through_changes_only_the_fuser_rows_it_names() {
    let mut cfg = BevFusionConfig::tiny(10);
    let seeded = |cfg: &BevFusionConfig| {
        let vm = VarMap::new();
        BevFusion::new_seeded(cfg, &vm, 3, DType::F32, &cpu()).unwrap();
        vm
    };
    let random = seeded(&cfg);
    let f = cfg.fuser.as_mut().unwrap();
    f.out_channels = 100; // 4 rows past the LiDAR width (96) stay random
    cfg.decoder.as_mut().unwrap().backbone.in_channels = 100;
    let random_wide = seeded(&cfg);
    cfg.fuser.as_mut().unwrap().init = FuserInit::PassThrough;
    let pass = seeded(&cfg);
    let (c_in, row) = (16 + 96, (16 + 96) * 9);
    let w = var(&pass, FUSER_WEIGHT);
    let w_random = var(&random_wide, FUSER_WEIGHT);
    assert_eq!(w.len(), 100 * row);
    for o in 0..96 {
        let nonzero: Vec<usize> = (0..row).filter(|&j| w[o * row + j] != 0.0).collect();
        assert_eq!(nonzero, vec![(16 + o) * 9 + 4], "row {o} of {c_in} inputs");
    }
    assert_eq!(
        w[96 * row..],
        w_random[96 * row..],
        "rows past the LiDAR width must stay random"
    );
    // Every other variable is the random model's of the same seed.
    let (a, b) = (pass.data().lock().unwrap(), random_wide.data().lock().unwrap());
    assert_eq!(a.len(), b.len());
    for (name, v) in a.iter().filter(|(n, _)| n.as_str() != FUSER_WEIGHT) {
        let x: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = b[name].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(x, y, "{name} differs from the random model's");
    }
    // A random-init config is untouched by new_seeded and serialises without the key.
    assert!(random.data().lock().unwrap().contains_key(FUSER_WEIGHT));
    let text = serde_json::to_string(&BevFusionConfig::tiny(10)).unwrap();
    assert!(!text.contains("\"init\""), "{text}");
    let back: BevFusionConfig = serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
    assert_eq!(back.fuser.unwrap().init, FuserInit::PassThrough);
    // BevFusion::new cannot set the variables, so it refuses the config rather than ignore its init.
    let vm = VarMap::new();
    let err = BevFusion::new(&cfg, seeded_var_builder(&vm, 3, DType::F32, &cpu())).unwrap_err();
    assert!(err.to_string().contains("new_seeded"), "{err}");
}

#[test]
fn pass_through_weight_rejects_a_wrong_size() {
    let cfg = ConvFuserConfig {
        in_channels: vec![2, 3],
        out_channels: 2,
        init: FuserInit::PassThrough,
    };
    assert!(cfg.pass_through_weight(&[0.0; 5]).is_err());
    let w = cfg.pass_through_weight(&vec![0.5; 2 * 5 * 9]).unwrap();
    // Fewer outputs than LiDAR channels: the first two LiDAR channels pass, the third is mixed in later.
    assert_eq!(w[2 * 9 + 4], 1.0);
    assert_eq!(w[5 * 9 + 3 * 9 + 4], 1.0);
    assert_eq!(w.iter().filter(|&&v| v != 0.0).count(), 2);
}
