//! Seeded inputs and a counting allocator shared by the model benches.

#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use calico_geometry::camera::{ImageAugmentation, PinholeCamera};
use calico_geometry::{BevAugmentation, Box3d};
use calico_models::camera::{CameraGeometry, CameraView, SampleGeometry};
use calico_models::heads::GtBox;
use candle_core::{Device, Tensor};
use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A global allocator that counts live heap bytes and their peak.
pub struct Counting;

pub static LIVE: AtomicUsize = AtomicUsize::new(0);
pub static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: defers to the system allocator and only counts bytes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

/// Resets the peak to the current live bytes and returns them.
pub fn reset_peak() -> usize {
    let live = LIVE.load(Ordering::Relaxed);
    PEAK.store(live, Ordering::Relaxed);
    live
}

/// Peak live bytes since the last [`reset_peak`], above `base`, in MiB.
pub fn peak_mib_above(base: usize) -> f64 {
    PEAK.load(Ordering::Relaxed).saturating_sub(base) as f64 / (1024.0 * 1024.0)
}

/// Live heap bytes in MiB.
pub fn live_mib() -> f64 {
    LIVE.load(Ordering::Relaxed) as f64 / (1024.0 * 1024.0)
}

/// Uniform `[-1, 1)` values from a hash of the index and `seed`.
pub fn randn(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|i| {
            let h = (i as u64 ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            ((h >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
}

/// A sweep-sized cloud: 32 rings of ground returns out to 51 m plus points on 20 boxes (the same
/// cloud as `lidar_profile`'s `synthetic_sweep(seed)`).
pub fn synthetic_sweep(seed: u64) -> (Vec<[f32; 5]>, Vec<GtBox>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pts = Vec::with_capacity(40_000);
    for ring in 0..32 {
        let r = 3.0 + 1.5 * ring as f32;
        for k in 0..900 {
            let a = (k as f32 + rng.random::<f32>()) / 900.0 * std::f32::consts::TAU;
            pts.push([
                r * a.cos(),
                r * a.sin(),
                -1.8 + 0.05 * rng.random::<f32>(),
                rng.random(),
                0.0,
            ]);
        }
    }
    let mut gts = Vec::new();
    for i in 0..20 {
        let c = Point3::new(rng.random_range(-45.0..45.0), rng.random_range(-45.0..45.0), -1.0);
        let b = Box3d::new(c, [1.9, 4.5, 1.6], rng.random_range(-3.0..3.0));
        for _ in 0..300 {
            let (u, v, w) = (
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
            );
            let (s, co) = b.yaw_rad.sin_cos();
            let (lx, ly) = (u * 4.5, v * 1.9);
            pts.push([
                c.x + co * lx - s * ly,
                c.y + s * lx + co * ly,
                c.z + w * 1.6,
                0.5,
                0.0,
            ]);
        }
        gts.push(GtBox {
            bbox: b,
            label: i % 10,
        });
    }
    (pts, gts)
}

/// A six-camera nuScenes-like rig (yaws 0, ±0.95, ±1.9, π rad), images resized from 1600x900 to
/// `w` wide and bottom-cropped to `h` (the rig of `camera_profile` and `reference/camera_torch.py`).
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
    let cams: Vec<CameraView> = [0.0f64, 0.95, -0.95, 1.9, -1.9, std::f64::consts::PI]
        .iter()
        .cycle()
        .take(n)
        .map(|&yaw| {
            let (s, c) = yaw.sin_cos();
            let r = Matrix3::from_columns(&[
                Vector3::new(c, s, 0.0),
                Vector3::new(0.0, 0.0, -1.0),
                Vector3::new(-s, c, 0.0),
            ]);
            let iso =
                Isometry3::from_parts(Translation3::new(0.0, 0.5, 1.5), UnitQuaternion::from_matrix(&r));
            let k = [[1260.0, 0.0, 800.0], [0.0, 1260.0, 450.0], [0.0, 0.0, 1.0]];
            let cam = PinholeCamera::from_rows(k, 1600, 900, iso.inverse()).expect("camera");
            CameraView::new(&cam, &aug)
        })
        .collect();
    CameraGeometry {
        samples: (0..b)
            .map(|_| SampleGeometry::new(cams.clone(), &BevAugmentation::identity()))
            .collect(),
    }
}
