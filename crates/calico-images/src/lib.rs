//! Camera images as network input, the one path that pre-training (RAD, BEVDistill, SimIPU) and fine-tuning
//! share: one image augmentation per camera drawn from a seeded generator, the affine warp that applies it to
//! the pixels, ImageNet normalisation, and batches that carry, with the pixels, the geometry LSS needs to undo
//! the augmentation.
//!
//! # Overview
//! - [`augment_images`]: a sample's cameras → [`SampleImages`] (pixels `(n, 3, h, w)`, each camera's
//!   calibration with its [`calico_geometry::camera::ImageAugmentation`] and the sample's BEV augmentation).
//! - [`ImageBatch::stack`]: the samples of a batch → one [`ImageBatch`] (pixels `(b, n, 3, h, w)` and a
//!   [`calico_models::camera::CameraGeometry`]).
//! - [`warp_image`]: the warp alone, with [`IMAGENET_MEAN`] / [`IMAGENET_STD`].
//!
//! A key design decision: the pixels and the LSS geometry use the same augmentation matrix, so a scene point
//! projected into the original image and mapped by the matrix lands on the output pixel that shows it; that
//! is what lets the view transform undo any resize, crop, flip or rotation.
//!
//! # Example
//! ```
//! use calico_geometry::camera::ImageAugmentation;
//! use calico_images::{IMAGENET_MEAN, IMAGENET_STD, warp_image};
//! let mut src = image::RgbImage::new(8, 6);
//! src.put_pixel(2, 1, image::Rgb([255, 255, 255]));
//! let mut out = vec![0f32; 3 * 8 * 6];
//! warp_image(&src, &ImageAugmentation::identity(8, 6), [8, 6], IMAGENET_MEAN, IMAGENET_STD, &mut out)?;
//! let red_at = |u: usize, v: usize| out[v * 8 + u];
//! assert!((red_at(2, 1) - (1.0 - 0.485) / 0.229).abs() < 1e-5);
//! assert!((red_at(0, 0) + 0.485 / 0.229).abs() < 1e-5);
//! # Ok::<(), calico_images::Error>(())
//! ```
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod error;

pub use error::{Error, Result};

mod warp;

pub use warp::{IMAGENET_MEAN, IMAGENET_STD, ImageBatch, SampleImages, augment_images, warp_image};
