//! Criterion benches of the tiny camera encoder (forward, forward+backward) and of LSS BEV pooling.
//!
//! Run: `cargo bench -p calico-models --bench camera`. Inputs are seeded; one frame = 6 cameras.

use calico_geometry::BevAugmentation;
use calico_geometry::camera::{ImageAugmentation, PinholeCamera};
use calico_models::camera::{
    CameraEncoder, CameraEncoderConfig, CameraGeometry, CameraView, SampleGeometry, bev_pool,
};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};

fn randn(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|i| {
            let h = (i as u64 ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            ((h >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
}

fn geometry(n: usize, h: usize, w: usize) -> CameraGeometry {
    let resize = w as f64 / 1600.0;
    let rh = (900.0 * resize) as i32;
    let aug = ImageAugmentation {
        resize,
        resize_dims_wh_px: [w as u32, rh as u32],
        crop_px: [0, rh - h as i32, w as i32, rh],
        flip: false,
        rotate_deg: 0.0,
    };
    let cams = (0..n)
        .map(|i| {
            let yaw = i as f64 * std::f64::consts::TAU / n as f64;
            let (s, c) = yaw.sin_cos();
            let r = Matrix3::from_columns(&[
                Vector3::new(c, s, 0.0),
                Vector3::new(0.0, 0.0, -1.0),
                Vector3::new(-s, c, 0.0),
            ]);
            let iso =
                Isometry3::from_parts(Translation3::new(0.0, 0.5, 1.5), UnitQuaternion::from_matrix(&r));
            let k = [[1260.0, 0.0, 800.0], [0.0, 1260.0, 450.0], [0.0, 0.0, 1.0]];
            CameraView::new(
                &PinholeCamera::from_rows(k, 1600, 900, iso.inverse()).expect("camera"),
                &aug,
            )
        })
        .collect();
    CameraGeometry {
        samples: vec![SampleGeometry::new(cams, &BevAugmentation::identity())],
    }
}

fn bench_tiny_encoder(c: &mut Criterion) {
    let cfg = CameraEncoderConfig::tiny();
    let vm = VarMap::new();
    let enc =
        CameraEncoder::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).expect("encoder");
    let [h, w] = cfg.vtransform.image_size_hw_px;
    let images = randn(&[1, 6, 3, h, w], 1);
    let geo = geometry(6, h, w);
    let mut g = c.benchmark_group("camera_encoder_tiny");
    g.sample_size(10);
    g.throughput(Throughput::Elements(1));
    g.bench_function("forward_eval", |bch| {
        bch.iter(|| enc.forward_t(&images, &geo, false).expect("fwd"))
    });
    g.bench_function("forward_backward", |bch| {
        bch.iter(|| {
            let y = enc.forward_t(&images, &geo, true).expect("fwd");
            y.sum_all().expect("sum").backward().expect("bwd")
        })
    });
    g.finish();
}

fn bench_bev_pool(c: &mut Criterion) {
    // nuScenes-sized pooling of one camera: 118 x 32 x 88 = 332k frustum points x 80 channels.
    let (ch, p, cells) = (80usize, 118 * 32 * 88, 256 * 256);
    let feats = Var::from_tensor(&randn(&[p, ch], 2)).expect("var");
    let idx: Vec<u32> = (0..p)
        .map(|i| ((i as u64 * 2_654_435_761) % (cells as u64 + 1)) as u32)
        .collect();
    let idx = Tensor::from_vec(idx, p, &Device::Cpu).expect("idx");
    let mut g = c.benchmark_group("bev_pool_index_add");
    g.sample_size(10);
    g.throughput(Throughput::Elements(p as u64));
    g.bench_function("forward", |bch| {
        bch.iter(|| bev_pool(feats.as_tensor(), &idx, cells).expect("pool"))
    });
    g.bench_function("forward_backward", |bch| {
        bch.iter(|| {
            bev_pool(feats.as_tensor(), &idx, cells)
                .expect("pool")
                .sum_all()
                .expect("s")
                .backward()
                .expect("b")
        })
    });
    g.finish();
}

criterion_group!(benches, bench_tiny_encoder, bench_bev_pool);
criterion_main!(benches);
