//! Shared helpers of the LiDAR / heads / model tests: the every-variable-gets-a-gradient guard and
//! a synthetic LiDAR frame (ground plane + box-shaped point clusters).
#![allow(dead_code, missing_docs)]

use calico_geometry::camera::{ImageAugmentation, PinholeCamera};
use calico_geometry::{BevAugmentation, Box3d};
use calico_models::camera::{CameraGeometry, CameraView, SampleGeometry};
use calico_models::heads::GtBox;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Runs `loss.backward()` and asserts that every trainable variable of `varmap` (all but the BN
/// running statistics) received a gradient that is not identically zero. Returns the grads.
pub fn assert_all_vars_get_grad(varmap: &VarMap, loss: &Tensor) -> candle_core::backprop::GradStore {
    let grads = loss.backward().unwrap();
    let missing = calico_models::nn::vars_without_gradient(varmap, &grads).unwrap();
    let total = varmap.all_vars().len();
    assert!(total > 0, "the var map is empty");
    assert!(
        missing.is_empty(),
        "{} of {total} variables got no (or a zero) gradient: {missing:?}",
        missing.len()
    );
    grads
}

pub fn cpu() -> Device {
    Device::Cpu
}

/// A seeded standard-normal tensor (candle's CPU `randn` cannot be seeded).
pub fn randn_seeded(shape: &[usize], seed: u64) -> Tensor {
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// The tiny LiDAR-only config with its range shrunk to `±half_range_m` (same cell sizes).
pub fn tiny_lidar_small(num_classes: usize, half_range_m: f32) -> calico_models::config::BevFusionConfig {
    let mut cfg = calico_models::config::BevFusionConfig::tiny_lidar(num_classes);
    if let Some(l) = cfg.lidar.as_mut() {
        l.voxelize.x_range_m = [-half_range_m, half_range_m];
        l.voxelize.y_range_m = [-half_range_m, half_range_m];
    }
    cfg
}

/// Points on the surface of a box (sides and top), uniformly by area, plus tiny noise.
fn box_surface_points(b: &Box3d, n: usize, rng: &mut ChaCha8Rng, out: &mut Vec<[f32; 5]>) {
    let [w, l, h] = b.size_wlh_m;
    let (s, c) = b.yaw_rad.sin_cos();
    let faces = [(l * h, 0), (l * h, 1), (w * h, 2), (w * h, 3), (w * l, 4)];
    let total: f32 = faces.iter().map(|f| f.0).sum();
    for _ in 0..n {
        let mut r = rng.random::<f32>() * total;
        let mut face = 4;
        for &(a, k) in &faces {
            if r < a {
                face = k;
                break;
            }
            r -= a;
        }
        let (u, v) = (rng.random::<f32>() - 0.5, rng.random::<f32>() - 0.5);
        // Local frame: x along l, y along w, z up.
        let (lx, ly, lz) = match face {
            0 => (u * l, 0.5 * w, v * h),
            1 => (u * l, -0.5 * w, v * h),
            2 => (0.5 * l, u * w, v * h),
            3 => (-0.5 * l, u * w, v * h),
            _ => (u * l, v * w, 0.5 * h),
        };
        let x = b.center.x + c * lx - s * ly;
        let y = b.center.y + s * lx + c * ly;
        out.push([x, y, b.center.z + lz, 0.5 + 0.5 * rng.random::<f32>(), 0.0]);
    }
}

/// One synthetic frame: a noisy ground plane at z = −1.8 m on `±half_range_m` and a few boxes
/// (class 0 = car 1.9×4.5×1.6 m, class 1 = pedestrian 0.7×0.8×1.7 m) with points on their surfaces.
pub fn synthetic_frame(seed: u64, half_range_m: f32) -> (Vec<[f32; 5]>, Vec<GtBox>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let ground_z = -1.8f32;
    let mut points = Vec::new();
    let step = 0.6f32;
    let n = (2.0 * half_range_m / step) as usize;
    for i in 0..n {
        for j in 0..n {
            let x = -half_range_m + (i as f32 + rng.random::<f32>()) * step;
            let y = -half_range_m + (j as f32 + rng.random::<f32>()) * step;
            points.push([x, y, ground_z + 0.02 * (rng.random::<f32>() - 0.5), 0.1, 0.0]);
        }
    }
    let r = half_range_m * 0.7;
    let specs: [(f32, f32, f32, usize); 5] = [
        (0.3, 0.2, 0.4, 0),
        (-0.5, 0.6, 1.9, 0),
        (0.7, -0.6, -1.0, 0),
        (-0.2, -0.4, 0.0, 1),
        (0.1, 0.8, 0.0, 1),
    ];
    let mut gts = Vec::new();
    for (fx, fy, yaw, label) in specs {
        let (size, n_pts) = if label == 0 {
            ([1.9, 4.5, 1.6], 400)
        } else {
            ([0.7, 0.8, 1.7], 120)
        };
        let center = Point3::new(fx * r, fy * r, ground_z + size[2] / 2.0);
        let b = Box3d::new(center, size, yaw).with_velocity([0.5 * fx, -0.5 * fy]);
        box_surface_points(&b, n_pts, &mut rng, &mut points);
        gts.push(GtBox { bbox: b, label });
    }
    (points, gts)
}

/// `b` samples of `n` (≤ 2) cameras looking forward and backward from 1.5 m, with nuScenes intrinsics
/// resized to `w` pixels wide and cropped to `h` rows.
pub fn rig_geometry(b: usize, n: usize, h: usize, w: usize) -> CameraGeometry {
    let resize = w as f64 / 1600.0;
    let rh = (900.0 * resize) as i32;
    let aug = ImageAugmentation {
        resize,
        resize_dims_wh_px: [w as u32, rh as u32],
        crop_px: [0, rh - h as i32, w as i32, rh],
        flip: false,
        rotate_deg: 0.0,
    };
    let samples = (0..b)
        .map(|_| {
            let views = [0.0f64, std::f64::consts::PI]
                .iter()
                .take(n)
                .map(|&yaw| {
                    let (s, c) = yaw.sin_cos();
                    let r = Matrix3::from_columns(&[
                        Vector3::new(c, s, 0.0),
                        Vector3::new(0.0, 0.0, -1.0),
                        Vector3::new(-s, c, 0.0),
                    ]);
                    let iso = Isometry3::from_parts(
                        Translation3::new(0.0, 0.5, 1.5),
                        UnitQuaternion::from_matrix(&r),
                    );
                    let k = [[1260.0, 0.0, 800.0], [0.0, 1260.0, 450.0], [0.0, 0.0, 1.0]];
                    let cam = PinholeCamera::from_rows(k, 1600, 900, iso.inverse()).unwrap();
                    CameraView::new(&cam, &aug)
                })
                .collect();
            SampleGeometry::new(views, &BevAugmentation::identity())
        })
        .collect();
    CameraGeometry { samples }
}
