//! Tiny-shape forward and backward of every camera module: output shapes, BEVFusion parameter names,
//! and a non-zero gradient for **every** trainable variable (candle has ops that silently drop them).

use calico_geometry::BevAugmentation;
use calico_geometry::camera::{ImageAugmentation, PinholeCamera};
use calico_models::camera::{
    CameraEncoder, CameraEncoderConfig, CameraGeometry, CameraView, GeneralizedLssFpn, ImageBackbone,
    LssFpnConfig, ResNet, ResNetConfig, SampleGeometry, Swin, SwinConfig,
};
use calico_models::nn::vars_without_gradient;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};

fn randn(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|i| {
            let h = (i as u64 ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            ((h >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Backpropagates `sum(y_i * r_i)` and asserts every trainable variable got a non-zero gradient.
fn assert_all_vars_trained(vm: &VarMap, outs: &[Tensor]) {
    let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
    for (i, y) in outs.iter().enumerate() {
        loss = (loss + (y * randn(y.dims(), 100 + i as u64)).unwrap().sum_all().unwrap()).unwrap();
    }
    let grads = loss.backward().unwrap();
    let missing = vars_without_gradient(vm, &grads).unwrap();
    assert!(missing.is_empty(), "variables without gradient: {missing:?}");
    assert!(!vm.all_vars().is_empty());
}

fn varmap() -> (VarMap, VarBuilder<'static>) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    (vm, vb)
}

fn has_keys(vm: &VarMap, keys: &[&str]) {
    let data = vm.data().lock().unwrap();
    for k in keys {
        assert!(
            data.contains_key(*k),
            "missing parameter {k}; have e.g. {:?}",
            data.keys().take(5).collect::<Vec<_>>()
        );
    }
}

#[test]
fn resnet_tiny_forward_backward_trains_every_variable() {
    let (vm, vb) = varmap();
    let cfg = ResNetConfig::tiny();
    let net = ResNet::new(&cfg, vb).unwrap();
    let outs = net.forward_t(&randn(&[2, 3, 32, 64], 1), true).unwrap();
    let dims: Vec<Vec<usize>> = outs.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(
        dims,
        vec![vec![2, 32, 4, 8], vec![2, 64, 2, 4], vec![2, 128, 1, 2]]
    );
    assert_all_vars_trained(&vm, &outs);
}

#[test]
fn resnet18_and_50_have_torchvision_names_and_channels() {
    for (cfg, chans, keys) in [
        (
            ResNetConfig::resnet18(),
            [128, 256, 512],
            vec![
                "conv1.weight",
                "bn1.running_var",
                "layer2.0.downsample.0.weight",
                "layer4.1.bn2.bias",
            ],
        ),
        (
            ResNetConfig::resnet50(),
            [512, 1024, 2048],
            vec![
                "layer1.0.downsample.1.weight",
                "layer3.5.conv3.weight",
                "layer4.2.bn3.weight",
            ],
        ),
    ] {
        let (vm, vb) = varmap();
        let net = ResNet::new(&cfg, vb).unwrap();
        has_keys(&vm, &keys);
        let outs = net.forward_t(&randn(&[1, 3, 32, 32], 2), false).unwrap();
        let got: Vec<usize> = outs.iter().map(|t| t.dim(1).unwrap()).collect();
        assert_eq!(got, chans);
        assert_eq!(outs[0].dims()[2..], [4, 4]);
    }
    // torchvision ResNet-18 without `fc`: 11,176,512 parameters (BN running stats excluded).
    let (vm, vb) = varmap();
    ResNet::new(&ResNetConfig::resnet18(), vb).unwrap();
    let data = vm.data().lock().unwrap();
    let n: usize = data
        .iter()
        .filter(|(k, _)| !calico_models::nn::is_running_stat(k))
        .map(|(_, v)| v.elem_count())
        .sum();
    assert_eq!(n, 11_176_512);
}

#[test]
fn resnet18_small_input_trains_every_variable() {
    let (vm, vb) = varmap();
    let net = ResNet::new(&ResNetConfig::resnet18(), vb).unwrap();
    let outs = net.forward_t(&randn(&[2, 3, 32, 32], 3), true).unwrap();
    assert_all_vars_trained(&vm, &outs);
}

#[test]
fn swin_tiny_forward_backward_trains_every_variable() {
    let (vm, vb) = varmap();
    let cfg = SwinConfig {
        drop_path_rate: 0.0,
        ..SwinConfig::tiny()
    };
    let net = Swin::new(&cfg, vb).unwrap();
    // 40x72 -> 10x18 tokens: padding to the window (4) and odd-sized patch merging are exercised.
    let outs = net.forward_t(&randn(&[2, 3, 40, 72], 4), true).unwrap();
    let dims: Vec<Vec<usize>> = outs.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(
        dims,
        vec![vec![2, 32, 5, 9], vec![2, 64, 3, 5], vec![2, 128, 2, 3]]
    );
    assert_all_vars_trained(&vm, &outs);
}

#[test]
fn swin_t_has_mmdet_names_and_channels() {
    let (vm, vb) = varmap();
    let cfg = SwinConfig::swin_t();
    let net = Swin::new(&cfg, vb).unwrap();
    has_keys(
        &vm,
        &[
            "patch_embed.projection.weight",
            "patch_embed.norm.bias",
            "stages.0.blocks.1.attn.w_msa.relative_position_bias_table",
            "stages.2.blocks.5.attn.w_msa.qkv.weight",
            "stages.1.blocks.0.ffn.layers.0.0.weight",
            "stages.3.blocks.1.ffn.layers.1.bias",
            "stages.2.downsample.reduction.weight",
            "stages.0.downsample.norm.weight",
            "norm1.weight",
            "norm3.bias",
        ],
    );
    assert_eq!(cfg.out_channels(), vec![192, 384, 768]);
    let outs = net.forward_t(&randn(&[1, 3, 64, 64], 5), false).unwrap();
    let dims: Vec<Vec<usize>> = outs.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(
        dims,
        vec![vec![1, 192, 8, 8], vec![1, 384, 4, 4], vec![1, 768, 2, 2]]
    );
    // torchvision's swin_t has 28,288,354 parameters; without its head (768*1000 + 1000) and final norm
    // (2*768), plus mmdet's output norms norm1..norm3 (2*(192+384+768)): 27,520,506.
    let data = vm.data().lock().unwrap();
    let n: usize = data.values().map(|v| v.elem_count()).sum();
    assert_eq!(n, 28_288_354 - 769_000 - 1536 + 2688);
}

#[test]
fn generalized_lss_fpn_fuses_top_down_and_trains_every_variable() {
    let (vm, vb) = varmap();
    let cfg = LssFpnConfig {
        in_channels: vec![8, 12, 16],
        out_channels: 6,
        ..LssFpnConfig::tiny()
    };
    let fpn = GeneralizedLssFpn::new(&cfg, vb).unwrap();
    has_keys(
        &vm,
        &[
            "lateral_convs.0.conv.weight",
            "lateral_convs.1.bn.weight",
            "fpn_convs.1.conv.weight",
        ],
    );
    {
        let data = vm.data().lock().unwrap();
        assert_eq!(data["lateral_convs.1.conv.weight"].dims(), &[6, 12 + 16, 1, 1]);
        assert_eq!(data["lateral_convs.0.conv.weight"].dims(), &[6, 8 + 6, 1, 1]);
    }
    let xs = [
        randn(&[2, 8, 8, 12], 6),
        randn(&[2, 12, 4, 6], 7),
        randn(&[2, 16, 2, 3], 8),
    ];
    let outs = fpn.forward_t(&xs, true).unwrap();
    let dims: Vec<Vec<usize>> = outs.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(dims, vec![vec![2, 6, 8, 12], vec![2, 6, 4, 6]]);
    assert_all_vars_trained(&vm, &outs);
}

/// A 6-camera rig around the LiDAR (nuScenes-like yaws) for 1600x900 images.
pub fn rig() -> Vec<PinholeCamera> {
    [0.0f64, 0.95, -0.95, 1.9, -1.9, std::f64::consts::PI]
        .iter()
        .map(|&yaw| {
            let (s, c) = yaw.sin_cos();
            let r = Matrix3::from_columns(&[
                Vector3::new(c, s, 0.0),
                Vector3::new(0.0, 0.0, -1.0),
                Vector3::new(-s, c, 0.0),
            ]);
            let iso =
                Isometry3::from_parts(Translation3::new(0.0, 0.5, 1.5), UnitQuaternion::from_matrix(&r));
            PinholeCamera::from_rows(
                [[1260.0, 0.0, 800.0], [0.0, 1260.0, 450.0], [0.0, 0.0, 1.0]],
                1600,
                900,
                iso.inverse(),
            )
            .unwrap()
        })
        .collect()
}

/// Geometry of `b` samples of the first `n` rig cameras, resized onto an `h x w` input.
pub fn geometry(b: usize, n: usize, h: usize, w: usize) -> CameraGeometry {
    let resize = w as f64 / 1600.0;
    let rh = (900.0 * resize) as i32;
    let aug = ImageAugmentation {
        resize,
        resize_dims_wh_px: [w as u32, rh as u32],
        crop_px: [0, rh - h as i32, w as i32, rh],
        flip: false,
        rotate_deg: 0.0,
    };
    let cams = rig();
    let samples = (0..b)
        .map(|i| {
            let views = cams.iter().take(n).map(|c| CameraView::new(c, &aug)).collect();
            let bev = BevAugmentation {
                rotation_rad: 0.2 * i as f32,
                ..BevAugmentation::identity()
            };
            SampleGeometry::new(views, &bev)
        })
        .collect();
    CameraGeometry { samples }
}

#[test]
fn tiny_camera_encoder_forward_backward_trains_every_variable() {
    let (vm, vb) = varmap();
    let cfg = CameraEncoderConfig::tiny();
    let enc = CameraEncoder::new(&cfg, vb.pp("encoders").pp("camera")).unwrap();
    has_keys(
        &vm,
        &[
            "encoders.camera.backbone.layer1.0.conv1.weight",
            "encoders.camera.neck.lateral_convs.0.conv.weight",
            "encoders.camera.vtransform.depthnet.weight",
            "encoders.camera.vtransform.downsample.7.running_mean",
        ],
    );
    let [h, w] = cfg.vtransform.image_size_hw_px;
    let (b, n) = (2, 3);
    let bev = enc
        .forward_t(&randn(&[b, n, 3, h, w], 9), &geometry(b, n, h, w), true)
        .unwrap();
    let (c, [x, y]) = cfg.output_dims().unwrap();
    assert_eq!(bev.dims(), &[b, c, x, y]);
    assert_eq!((c, x, y), (16, 64, 64));
    assert_all_vars_trained(&vm, &[bev]);
}

#[test]
fn swin_camera_encoder_forward_backward_trains_every_variable() {
    let (vm, vb) = varmap();
    let mut cfg = CameraEncoderConfig::tiny();
    cfg.backbone = ImageBackbone::Swin(SwinConfig {
        drop_path_rate: 0.0,
        ..SwinConfig::tiny()
    });
    cfg.neck.in_channels = vec![32, 64, 128];
    let enc = CameraEncoder::new(&cfg, vb).unwrap();
    let [h, w] = cfg.vtransform.image_size_hw_px;
    let bev = enc
        .forward_t(&randn(&[1, 2, 3, h, w], 10), &geometry(1, 2, h, w), true)
        .unwrap();
    assert_eq!(bev.dims(), &[1, 16, 64, 64]);
    assert_all_vars_trained(&vm, &[bev]);
}

#[test]
fn configs_round_trip_and_reject_unknown_fields() {
    for cfg in [CameraEncoderConfig::tiny(), CameraEncoderConfig::nuscenes()] {
        cfg.validate().unwrap();
        let json = serde_json::to_string(&cfg).unwrap();
        let back: CameraEncoderConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, cfg);
    }
    let json = serde_json::to_string(&CameraEncoderConfig::tiny()).unwrap();
    let typo = json.replacen("\"downsample\"", "\"down_sample\"", 1);
    assert!(serde_json::from_str::<CameraEncoderConfig>(&typo).is_err());
    let nus = CameraEncoderConfig::nuscenes();
    assert_eq!(nus.output_dims().unwrap(), (80, [128, 128]));
    assert_eq!(nus.vtransform.feature_size_hw, [32, 88]);
    let lss = calico_models::camera::LssTransform::new(&nus.vtransform, varmap().1).unwrap();
    assert_eq!(lss.frustum().depth_bins(), 118);
    let mut bad = CameraEncoderConfig::tiny();
    bad.neck.out_channels = 48;
    assert!(bad.validate().is_err());
}
