//! The camera corruptions: motion blur, brightness, darkness and camera dropout, on every image of a sample.

use calico_data::Sample;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Motion-blur kernel length as a fraction of the image width.
pub(super) const BLUR_FRACTION: [f64; 6] = [0.0, 0.006, 0.012, 0.02, 0.03, 0.045];
/// Intensity added to every channel, as a fraction of 255.
pub(super) const BRIGHTNESS: [f64; 6] = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5];
/// Intensity factor of low light.
pub(super) const DARK_FACTOR: [f64; 6] = [1.0, 0.6, 0.45, 0.32, 0.22, 0.12];
/// Sensor noise std of low light (8-bit levels).
const DARK_NOISE: [f32; 6] = [0.0, 2.0, 4.0, 6.0, 8.0, 10.0];

/// Odd kernel length of severity `s` for an image `width` pixels wide: at least `1 + 2s`, so it grows with
/// every severity even on small images.
pub(super) fn blur_kernel(width: u32, s: usize) -> usize {
    let half = (BLUR_FRACTION[s] * f64::from(width) / 2.0).round() as usize;
    (1 + 2 * half).max(1 + 2 * s)
}

pub(super) fn motion_blur(sample: &mut Sample, s: usize) {
    for cam in &mut sample.cameras {
        let (w, h) = cam.image.dimensions();
        let k = blur_kernel(w, s);
        let half = (k / 2) as i64;
        let (w, h) = (w as usize, h as usize);
        let src = cam.image.as_raw().clone();
        let dst: &mut [u8] = &mut cam.image;
        let mut acc = [0u32; 3];
        for y in 0..h {
            let row = &src[y * w * 3..(y + 1) * w * 3];
            let px = |x: i64, c: usize| u32::from(row[(x.clamp(0, w as i64 - 1) as usize) * 3 + c]);
            for (c, a) in acc.iter_mut().enumerate() {
                *a = (-half..=half).map(|x| px(x, c)).sum();
            }
            for x in 0..w {
                for (c, a) in acc.iter_mut().enumerate() {
                    dst[(y * w + x) * 3 + c] = ((*a + k as u32 / 2) / k as u32) as u8;
                    let xi = x as i64;
                    *a = *a + px(xi + half + 1, c) - px(xi - half, c);
                }
            }
        }
    }
}

pub(super) fn brightness(sample: &mut Sample, s: usize) {
    let add = (BRIGHTNESS[s] * 255.0) as f32;
    for cam in &mut sample.cameras {
        for v in cam.image.iter_mut() {
            *v = (f32::from(*v) + add).round().min(255.0) as u8;
        }
    }
}

pub(super) fn darkness(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    let (f, sigma) = (DARK_FACTOR[s] as f32, DARK_NOISE[s]);
    for cam in &mut sample.cameras {
        for v in cam.image.iter_mut() {
            let n: f32 = StandardNormal.sample(rng);
            *v = (f32::from(*v) * f + sigma * n).round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Number of black cameras at severity `s` among `cameras` (s of 6 on the nuScenes rig).
pub(super) fn dropped_cameras(cameras: usize, s: usize) -> usize {
    ((s * cameras).div_ceil(6)).min(cameras)
}

pub(super) fn dropout(sample: &mut Sample, s: usize, rng: &mut ChaCha8Rng) {
    let n = sample.cameras.len();
    let mut order: Vec<usize> = (0..n).collect();
    for i in 0..n {
        let j = rng.random_range(i..n);
        order.swap(i, j);
    }
    for &i in order.iter().take(dropped_cameras(n, s)) {
        for v in sample.cameras[i].image.iter_mut() {
            *v = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_grow_and_are_odd() {
        for w in [64, 400, 1600] {
            let ks: Vec<usize> = (0..6).map(|s| blur_kernel(w, s)).collect();
            assert_eq!(ks[0], 1);
            assert!(ks.windows(2).all(|p| p[1] > p[0]), "{ks:?}");
            assert!(ks.iter().all(|k| k % 2 == 1));
        }
        assert_eq!(
            (0..6).map(|s| dropped_cameras(6, s)).collect::<Vec<_>>(),
            [0, 1, 2, 3, 4, 5]
        );
    }
}
