//! The affine image warp that applies an [`ImageAugmentation`] (resize, crop, flip, rotate) to the pixels.
//!
//! Every output pixel `(u', v')` of the augmented image is mapped back through the inverse of the augmentation
//! matrix ([`ImageAugmentation::matrix3`], BEVFusion's `post_rot`/`post_tran`) and bilinearly sampled from the
//! original image; pixels that fall outside it are black (PIL pads crops and rotations with zeros). Because the
//! pixels and the LSS geometry use the same matrix, a scene point projected into the original image and
//! mapped by the matrix lands on the output pixel that shows it, which is what lets LSS undo the augmentation.
//! Integer coordinates are pixel centres on both sides.

use calico_data::CameraFrame;
use calico_geometry::BevAugmentation;
use calico_geometry::camera::{ImageAugmentation, ImageAugmentationConfig};
use calico_models::camera::{CameraGeometry, CameraView, SampleGeometry};
use image::RgbImage;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::{Error, Result};

/// Normalised, augmented camera images of a batch and their geometry.
#[derive(Debug, Clone)]
pub struct ImageBatch {
    /// `(b, n, 3, h, w)` row-major, ImageNet-normalised.
    pub pixels: Vec<f32>,
    /// Cameras per sample.
    pub cameras: usize,
    /// `[h, w]` of every image.
    pub size_hw: [usize; 2],
    /// Calibration, image augmentation and BEV augmentation of every image.
    pub geometry: CameraGeometry,
}

impl ImageBatch {
    /// Stacks the images of the samples of a batch (`None` for no samples); all must have as many cameras.
    pub fn stack(items: impl IntoIterator<Item = SampleImages>) -> Result<Option<Self>> {
        let mut batch: Option<ImageBatch> = None;
        for si in items {
            let b = batch.get_or_insert_with(|| ImageBatch {
                pixels: Vec::new(),
                cameras: si.cameras,
                size_hw: si.size_hw,
                geometry: CameraGeometry { samples: Vec::new() },
            });
            if b.cameras != si.cameras || b.size_hw != si.size_hw {
                return Err(Error::InvalidArgument(format!(
                    "samples of one batch have {} and {} cameras of {:?} and {:?} pixels",
                    b.cameras, si.cameras, b.size_hw, si.size_hw
                )));
            }
            b.pixels.extend_from_slice(&si.pixels);
            b.geometry.samples.push(si.geometry);
        }
        Ok(batch)
    }
}

/// The camera images of one sample, augmented and normalised, with the geometry LSS needs.
#[derive(Debug, Clone)]
pub struct SampleImages {
    /// `(n, 3, h, w)` row-major, ImageNet-normalised.
    pub pixels: Vec<f32>,
    /// Cameras.
    pub cameras: usize,
    /// `[h, w]` of every image.
    pub size_hw: [usize; 2],
    /// Calibration, image augmentation and BEV augmentation of every image.
    pub geometry: SampleGeometry,
}

/// Draws one image augmentation of `image` per camera (in camera order, from `rng`), warps and normalises every
/// image on the rayon pool, and records each camera's calibration with its augmentation and the sample's
/// BEV augmentation.
pub fn augment_images(
    cameras: &[CameraFrame],
    image: &ImageAugmentationConfig,
    bev_aug: &BevAugmentation,
    rng: &mut ChaCha8Rng,
) -> Result<SampleImages> {
    let [w, h] = image.final_size_wh_px.map(|v| v as usize);
    let augs = cameras
        .iter()
        .map(|c| image.sample([c.image.width(), c.image.height()], rng))
        .collect::<calico_geometry::Result<Vec<_>>>()?;
    let mut pixels = vec![0f32; cameras.len() * 3 * h * w];
    pixels
        .par_chunks_mut(3 * h * w)
        .zip(cameras.par_iter().zip(&augs))
        .try_for_each(|(out, (cam, aug))| {
            warp_image(&cam.image, aug, [w, h], IMAGENET_MEAN, IMAGENET_STD, out)
        })?;
    let views = cameras
        .iter()
        .zip(&augs)
        .map(|(c, aug)| CameraView {
            intrinsics: c.intrinsics,
            lidar_from_camera: c.lidar_from_camera,
            img_aug_from_image: aug.matrix4(),
        })
        .collect();
    Ok(SampleImages {
        pixels,
        cameras: cameras.len(),
        size_hw: [h, w],
        geometry: SampleGeometry::new(views, bev_aug),
    })
}

/// ImageNet mean of the RGB channels (0..1 scale), BEVFusion's normalisation.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation of the RGB channels.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Warps `src` by `aug` into `out` (`3 x h x w`, channel-first), normalised as `(v / 255 - mean) / std`.
pub fn warp_image(
    src: &RgbImage,
    aug: &ImageAugmentation,
    out_wh: [usize; 2],
    mean: [f32; 3],
    std: [f32; 3],
    out: &mut [f32],
) -> Result<()> {
    let [w, h] = out_wh;
    if out.len() != 3 * w * h {
        return Err(Error::InvalidArgument(format!(
            "warp output holds {} values, need 3 x {h} x {w}",
            out.len()
        )));
    }
    let inv = aug
        .matrix3()
        .try_inverse()
        .ok_or_else(|| Error::InvalidArgument(format!("image augmentation is singular: {aug:?}")))?;
    let (sw, sh) = (src.width() as i64, src.height() as i64);
    let raw = src.as_raw();
    let texel = |x: i64, y: i64, c: usize| -> f32 {
        if x < 0 || y < 0 || x >= sw || y >= sh {
            0.0
        } else {
            f32::from(raw[((y * sw + x) * 3) as usize + c])
        }
    };
    let plane = w * h;
    for v in 0..h {
        for u in 0..w {
            let (uf, vf) = (u as f64, v as f64);
            let x = inv[(0, 0)] * uf + inv[(0, 1)] * vf + inv[(0, 2)];
            let y = inv[(1, 0)] * uf + inv[(1, 1)] * vf + inv[(1, 2)];
            let (x0, y0) = (x.floor(), y.floor());
            let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
            let (x0, y0) = (x0 as i64, y0 as i64);
            for (c, (m, s)) in mean.iter().zip(std).enumerate() {
                let top = texel(x0, y0, c) * (1.0 - fx) + texel(x0 + 1, y0, c) * fx;
                let bottom = texel(x0, y0 + 1, c) * (1.0 - fx) + texel(x0 + 1, y0 + 1, c) * fx;
                let value = top * (1.0 - fy) + bottom * fy;
                out[c * plane + v * w + u] = (value / 255.0 - m) / s;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dot_image(w: u32, h: u32, at: (u32, u32)) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        img.put_pixel(at.0, at.1, image::Rgb([255, 255, 255]));
        img
    }

    fn brightest(out: &[f32], w: usize, h: usize) -> (usize, usize) {
        let i = (0..w * h).max_by(|&a, &b| out[a].total_cmp(&out[b])).unwrap_or(0);
        (i % w, i / w)
    }

    #[test]
    fn a_dot_lands_where_the_augmentation_matrix_maps_it() {
        let src = dot_image(200, 120, (130, 80));
        for (flip, rotate_deg) in [(false, 0.0), (true, 0.0), (false, 4.0), (true, -5.0)] {
            let aug = ImageAugmentation {
                resize: 0.5,
                resize_dims_wh_px: [100, 60],
                crop_px: [10, 8, 90, 58],
                flip,
                rotate_deg,
            };
            let mut out = vec![0f32; 3 * 80 * 50];
            warp_image(&src, &aug, [80, 50], [0.0; 3], [1.0; 3], &mut out).unwrap();
            let expected = aug.apply_to_pixel([130.0, 80.0]);
            let (u, v) = brightest(&out, 80, 50);
            assert!(
                (u as f32 - expected[0]).abs() <= 1.0 && (v as f32 - expected[1]).abs() <= 1.0,
                "flip {flip} rot {rotate_deg}: dot at ({u}, {v}), matrix says {expected:?}"
            );
        }
    }

    #[test]
    fn identity_keeps_pixels_and_normalises() {
        let mut src = RgbImage::new(4, 3);
        src.put_pixel(2, 1, image::Rgb([255, 0, 51]));
        let mut out = vec![0f32; 3 * 12];
        warp_image(
            &src,
            &ImageAugmentation::identity(4, 3),
            [4, 3],
            IMAGENET_MEAN,
            IMAGENET_STD,
            &mut out,
        )
        .unwrap();
        let at = |c: usize| out[c * 12 + 4 + 2];
        assert!((at(0) - (1.0 - 0.485) / 0.229).abs() < 1e-5);
        assert!((at(1) + 0.456 / 0.224).abs() < 1e-5);
        assert!((at(2) - (0.2 - 0.406) / 0.225).abs() < 1e-5);
        assert!(
            warp_image(
                &src,
                &ImageAugmentation::identity(4, 3),
                [4, 3],
                IMAGENET_MEAN,
                IMAGENET_STD,
                &mut out[1..]
            )
            .is_err()
        );
    }
}
