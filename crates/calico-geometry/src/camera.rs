//! Pinhole cameras (intrinsics, image size, `camera_from_lidar`) and BEVFusion's image augmentation matrix.
//!
//! Camera frame: x right, y down, z forward along the optical axis (nuScenes, OpenCV). Pixel `(u, v)` has u along
//! the image width (right) and v along the height (down); `[u, v, 1]^T ~ K * p_camera`.

use nalgebra::{Isometry3, Matrix2, Matrix3, Matrix4, Point3, Vector2, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A LiDAR point projected into an image: pixel coordinates and depth along the optical axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Column coordinate in pixels (right).
    pub u_px: f32,
    /// Row coordinate in pixels (down).
    pub v_px: f32,
    /// Depth (camera z) in metres, always > 0.
    pub depth_m: f32,
}

/// A calibrated pinhole camera looking at the LiDAR frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    intrinsics: Matrix3<f64>,
    width_px: u32,
    height_px: u32,
    camera_from_lidar: Isometry3<f64>,
}

impl PinholeCamera {
    /// A camera with intrinsics `K` (`[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`), image size and extrinsics.
    ///
    /// Fails unless `fx, fy > 0`, the last row is `0 0 1`, all entries are finite and the image is non-empty.
    pub fn new(
        intrinsics: Matrix3<f64>,
        width_px: u32,
        height_px: u32,
        camera_from_lidar: Isometry3<f64>,
    ) -> Result<Self> {
        if let Some(v) = intrinsics.iter().find(|v| !v.is_finite()) {
            return Err(Error::InvalidCamera {
                what: "intrinsics entry",
                value: *v,
            });
        }
        for (what, v) in [("fx", intrinsics[(0, 0)]), ("fy", intrinsics[(1, 1)])] {
            if v <= 0.0 {
                return Err(Error::InvalidCamera { what, value: v });
            }
        }
        let dev = intrinsics[(2, 0)].abs() + intrinsics[(2, 1)].abs() + (intrinsics[(2, 2)] - 1.0).abs();
        if dev > 1e-9 {
            return Err(Error::InvalidCamera {
                what: "intrinsics last row deviation from 0 0 1",
                value: dev,
            });
        }
        if width_px == 0 || height_px == 0 {
            return Err(Error::InvalidCamera {
                what: "image size",
                value: width_px.min(height_px) as f64,
            });
        }
        Ok(PinholeCamera {
            intrinsics,
            width_px,
            height_px,
            camera_from_lidar,
        })
    }

    /// Like [`PinholeCamera::new`] with the intrinsics as rows (nuScenes `camera_intrinsic`).
    pub fn from_rows(
        intrinsics: [[f64; 3]; 3],
        width_px: u32,
        height_px: u32,
        camera_from_lidar: Isometry3<f64>,
    ) -> Result<Self> {
        let k = Matrix3::from_fn(|r, c| intrinsics[r][c]);
        Self::new(k, width_px, height_px, camera_from_lidar)
    }

    /// The 3x3 intrinsics `K`.
    pub fn intrinsics(&self) -> &Matrix3<f64> {
        &self.intrinsics
    }

    /// Image width in pixels.
    pub fn width_px(&self) -> u32 {
        self.width_px
    }

    /// Image height in pixels.
    pub fn height_px(&self) -> u32 {
        self.height_px
    }

    /// The extrinsics: LiDAR frame to camera frame.
    pub fn camera_from_lidar(&self) -> &Isometry3<f64> {
        &self.camera_from_lidar
    }

    /// The inverse extrinsics: camera frame to LiDAR frame (BEVFusion's `camera2lidar`).
    pub fn lidar_from_camera(&self) -> Isometry3<f64> {
        self.camera_from_lidar.inverse()
    }

    /// The same camera with other extrinsics (for example after a change of LiDAR frame).
    pub fn with_camera_from_lidar(self, camera_from_lidar: Isometry3<f64>) -> Self {
        PinholeCamera {
            camera_from_lidar,
            ..self
        }
    }

    /// The 4x4 `image_from_lidar` matrix `[K 0; 0 1] * camera_from_lidar` (BEVFusion's `lidar2image`): maps
    /// `[x, y, z, 1]` to `[u d, v d, d, 1]`.
    pub fn image_from_lidar_matrix(&self) -> Matrix4<f64> {
        let mut k4 = Matrix4::identity();
        k4.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.intrinsics);
        k4 * self.camera_from_lidar.to_homogeneous()
    }

    /// Projects a LiDAR-frame point to pixel coordinates with depth; `None` when it is not in front of the camera
    /// (depth <= 1e-6 m). The pixel may lie outside the image: check with [`PinholeCamera::contains_pixel`].
    pub fn image_from_lidar(&self, p_lidar: &Point3<f32>) -> Option<Projection> {
        let pc = self.camera_from_lidar * p_lidar.cast::<f64>();
        if pc.z.is_nan() || pc.z <= 1e-6 {
            return None;
        }
        let uvw = self.intrinsics * pc.coords;
        Some(Projection {
            u_px: (uvw.x / uvw.z) as f32,
            v_px: (uvw.y / uvw.z) as f32,
            depth_m: pc.z as f32,
        })
    }

    /// Whether a pixel lies in the image: `0 <= u < width` and `0 <= v < height`.
    pub fn contains_pixel(&self, u_px: f32, v_px: f32) -> bool {
        u_px >= 0.0 && v_px >= 0.0 && u_px < self.width_px as f32 && v_px < self.height_px as f32
    }

    /// The LiDAR-frame point seen at pixel `(u, v)` at depth `depth_m` (the inverse of
    /// [`PinholeCamera::image_from_lidar`]); fails when `K` is singular.
    pub fn lidar_from_image(&self, u_px: f32, v_px: f32, depth_m: f32) -> Result<Point3<f32>> {
        let k_inv = self.intrinsics.try_inverse().ok_or(Error::Singular {
            what: "camera intrinsics",
        })?;
        let d = depth_m as f64;
        let pc = k_inv * Vector3::new(u_px as f64 * d, v_px as f64 * d, d);
        Ok((self.camera_from_lidar.inverse() * Point3::from(pc)).cast::<f32>())
    }
}

/// One sampled image augmentation, exactly BEVFusion's `ImageAug3D`: resize, crop, optional horizontal flip, then
/// rotation about the centre of the cropped image.
///
/// [`ImageAugmentation::matrix3`] maps a pixel of the original image to the augmented image (BEVFusion's
/// `post_rot`, `post_tran`); LSS undoes it on frustum points, and an image resampler maps each output pixel back
/// through its inverse.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageAugmentation {
    /// Resize factor applied to both axes.
    pub resize: f64,
    /// Image size after resizing, `[w, h] = [int(W * resize), int(H * resize)]`.
    pub resize_dims_wh_px: [u32; 2],
    /// Crop box `[x0, y0, x1, y1]` in the resized image (may extend beyond it; PIL pads with zeros).
    pub crop_px: [i32; 4],
    /// Mirror left-right after cropping.
    pub flip: bool,
    /// Counter-clockwise rotation in degrees about the centre of the cropped image (PIL `Image.rotate`).
    pub rotate_deg: f64,
}

impl ImageAugmentation {
    /// The augmentation that keeps a `width x height` image as it is.
    pub fn identity(width_px: u32, height_px: u32) -> Self {
        ImageAugmentation {
            resize: 1.0,
            resize_dims_wh_px: [width_px, height_px],
            crop_px: [0, 0, width_px as i32, height_px as i32],
            flip: false,
            rotate_deg: 0.0,
        }
    }

    /// Size `[w, h]` of the augmented image (the crop size).
    pub fn output_size_wh_px(&self) -> [u32; 2] {
        let [x0, y0, x1, y1] = self.crop_px;
        [(x1 - x0).max(0) as u32, (y1 - y0).max(0) as u32]
    }

    /// BEVFusion's `(post_rot, post_tran)`: `pixel_aug = post_rot * pixel + post_tran`.
    pub fn post_rotation_translation(&self) -> (Matrix2<f64>, Vector2<f64>) {
        let [x0, y0, x1, y1] = self.crop_px.map(|v| v as f64);
        let mut rot = Matrix2::identity() * self.resize;
        let mut tran = -Vector2::new(x0, y0);
        if self.flip {
            let a = Matrix2::new(-1.0, 0.0, 0.0, 1.0);
            rot = a * rot;
            tran = a * tran + Vector2::new(x1 - x0, 0.0);
        }
        let theta = self.rotate_deg.to_radians();
        let (s, c) = theta.sin_cos();
        let a = Matrix2::new(c, s, -s, c);
        let half = Vector2::new(x1 - x0, y1 - y0) / 2.0;
        let b = a * (-half) + half;
        (a * rot, a * tran + b)
    }

    /// The 3x3 homogeneous 2-D matrix `[post_rot post_tran; 0 0 1]` (original pixel to augmented pixel).
    pub fn matrix3(&self) -> Matrix3<f64> {
        let (r, t) = self.post_rotation_translation();
        Matrix3::new(
            r[(0, 0)],
            r[(0, 1)],
            t.x,
            r[(1, 0)],
            r[(1, 1)],
            t.y,
            0.0,
            0.0,
            1.0,
        )
    }

    /// BEVFusion's 4x4 `img_aug_matrix`: `post_rot` in the upper-left 2x2, `post_tran` in `[0..2, 3]`, identity
    /// elsewhere, acting on `[u, v, depth, 1]` (depth passes through).
    pub fn matrix4(&self) -> Matrix4<f64> {
        let (r, t) = self.post_rotation_translation();
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<2, 2>(0, 0).copy_from(&r);
        m.fixed_view_mut::<2, 1>(0, 3).copy_from(&t);
        m
    }

    /// Maps a pixel of the original image to the augmented image.
    pub fn apply_to_pixel(&self, uv_px: [f32; 2]) -> [f32; 2] {
        let (r, t) = self.post_rotation_translation();
        let out = r * Vector2::new(uv_px[0] as f64, uv_px[1] as f64) + t;
        [out.x as f32, out.y as f32]
    }

    /// Maps a pixel of the augmented image back to the original image; fails when `resize` is zero.
    pub fn unapply_to_pixel(&self, uv_px: [f32; 2]) -> Result<[f32; 2]> {
        let (r, t) = self.post_rotation_translation();
        let r_inv = r.try_inverse().ok_or(Error::Singular {
            what: "image augmentation post_rot",
        })?;
        let out = r_inv * (Vector2::new(uv_px[0] as f64, uv_px[1] as f64) - t);
        Ok([out.x as f32, out.y as f32])
    }
}

/// How [`ImageAugmentationConfig`] picks its augmentation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageAugMode {
    /// Training: resize, bottom-crop fraction, crop x, flip and rotation drawn at random (BEVFusion `is_train`).
    Random,
    /// Testing: mean resize and bottom-crop fraction, centred crop in x, no flip, no rotation.
    Deterministic,
}

/// The distribution of image augmentations, BEVFusion's `ImageAug3D` parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageAugmentationConfig {
    /// Size `[w, h]` of the augmented image (BEVFusion `final_dim` is `[h, w] = [256, 704]`).
    pub final_size_wh_px: [u32; 2],
    /// Resize factor range `[min, max]` (`resize_lim`).
    pub resize_range: [f64; 2],
    /// Fraction of the resized height cut from the bottom, range `[min, max]` (`bot_pct_lim`).
    pub bottom_crop_range: [f64; 2],
    /// Rotation range in degrees (`rot_lim`).
    pub rotate_range_deg: [f64; 2],
    /// Probability of a horizontal flip (`rand_flip` uses 0.5).
    pub flip_prob: f64,
    /// Random (train) or deterministic (test).
    pub mode: ImageAugMode,
}

impl ImageAugmentationConfig {
    /// BEVFusion nuScenes training: 704 x 256 output, resize [0.38, 0.55], rotate ±5.4 deg, flip p 0.5, no
    /// bottom crop.
    pub fn bevfusion_train() -> Self {
        ImageAugmentationConfig {
            final_size_wh_px: [704, 256],
            resize_range: [0.38, 0.55],
            bottom_crop_range: [0.0, 0.0],
            rotate_range_deg: [-5.4, 5.4],
            flip_prob: 0.5,
            mode: ImageAugMode::Random,
        }
    }

    /// BEVFusion nuScenes testing: 704 x 256 output, resize 0.48, centred crop, no flip, no rotation.
    pub fn bevfusion_test() -> Self {
        ImageAugmentationConfig {
            final_size_wh_px: [704, 256],
            resize_range: [0.48, 0.48],
            bottom_crop_range: [0.0, 0.0],
            rotate_range_deg: [0.0, 0.0],
            flip_prob: 0.0,
            mode: ImageAugMode::Deterministic,
        }
    }

    /// Checks every field: finite ranges with `min <= max`, resize > 0, bottom crop in `[0, 1)`, probability in
    /// `[0, 1]`, non-empty output.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, value: f64, reason| Err(Error::InvalidConfig { field, value, reason });
        let ranges = [
            ("resize_range", self.resize_range),
            ("bottom_crop_range", self.bottom_crop_range),
            ("rotate_range_deg", self.rotate_range_deg),
        ];
        for (field, [lo, hi]) in ranges {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return bad(field, lo, "must be finite with min <= max");
            }
        }
        if self.resize_range[0] <= 0.0 {
            return bad("resize_range", self.resize_range[0], "must be > 0");
        }
        if self.bottom_crop_range[0] < 0.0 || self.bottom_crop_range[1] >= 1.0 {
            return bad(
                "bottom_crop_range",
                self.bottom_crop_range[1],
                "must lie in [0, 1)",
            );
        }
        if !(0.0..=1.0).contains(&self.flip_prob) {
            return bad("flip_prob", self.flip_prob, "must be in [0, 1]");
        }
        if self.final_size_wh_px.contains(&0) {
            return bad("final_size_wh_px", 0.0, "must be non-empty");
        }
        Ok(())
    }

    /// Draws the augmentation of an image of `original_wh_px = [W, H]`. In [`ImageAugMode::Random`] it consumes
    /// five random values (resize, bottom crop, crop x, flip, rotation, in BEVFusion's order); in
    /// [`ImageAugMode::Deterministic`] none.
    pub fn sample<R: Rng + ?Sized>(
        &self,
        original_wh_px: [u32; 2],
        rng: &mut R,
    ) -> Result<ImageAugmentation> {
        self.validate()?;
        let [fw, fh] = self.final_size_wh_px.map(|v| v as i64);
        let [w, h] = original_wh_px.map(|v| v as f64);
        let mean = |[lo, hi]: [f64; 2]| 0.5 * (lo + hi);
        let uniform = |rng: &mut R, [lo, hi]: [f64; 2]| lo + (hi - lo) * rng.random::<f64>();
        let (resize, bottom, crop_u, flip, rotate_deg) = match self.mode {
            ImageAugMode::Random => (
                uniform(rng, self.resize_range),
                uniform(rng, self.bottom_crop_range),
                Some(rng.random::<f64>()),
                rng.random::<f64>() < self.flip_prob,
                uniform(rng, self.rotate_range_deg),
            ),
            ImageAugMode::Deterministic => (
                mean(self.resize_range),
                mean(self.bottom_crop_range),
                None,
                false,
                0.0,
            ),
        };
        // Python `int()` truncates toward zero, as `as i64` does.
        let (new_w, new_h) = ((w * resize) as i64, (h * resize) as i64);
        let crop_h = ((1.0 - bottom) * new_h as f64) as i64 - fh;
        let slack = (new_w - fw).max(0) as f64;
        let crop_w = match crop_u {
            Some(u) => (u * slack) as i64,
            None => (slack / 2.0) as i64,
        };
        let to_i32 = |v: i64| v.clamp(i32::MIN as i64, i32::MAX as i64) as i32;
        Ok(ImageAugmentation {
            resize,
            resize_dims_wh_px: [
                new_w.clamp(0, u32::MAX as i64) as u32,
                new_h.clamp(0, u32::MAX as i64) as u32,
            ],
            crop_px: [
                to_i32(crop_w),
                to_i32(crop_h),
                to_i32(crop_w + fw),
                to_i32(crop_h + fh),
            ],
            flip,
            rotate_deg,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::isometry_from_wxyz;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn front_camera() -> PinholeCamera {
        // Camera looking along lidar +y (forward for nuScenes LIDAR_TOP): camera z = lidar y, camera x = lidar x,
        // camera y = -lidar z.
        let r = nalgebra::Rotation3::from_matrix_unchecked(Matrix3::new(
            1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0,
        ));
        let camera_from_lidar = Isometry3::from_parts(
            Vector3::zeros().into(),
            nalgebra::UnitQuaternion::from_rotation_matrix(&r),
        );
        PinholeCamera::from_rows(
            [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]],
            1600,
            900,
            camera_from_lidar,
        )
        .unwrap()
    }

    #[test]
    fn projection_and_back() {
        let cam = front_camera();
        let p = Point3::new(2.0f32, 20.0, -1.0);
        let proj = cam.image_from_lidar(&p).unwrap();
        assert!((proj.depth_m - 20.0).abs() < 1e-5);
        assert!((proj.u_px - (816.3 + 1266.4 * 0.1) as f32).abs() < 1e-3);
        assert!((proj.v_px - (491.5 + 1266.4 * 0.05) as f32).abs() < 1e-3);
        assert!(cam.contains_pixel(proj.u_px, proj.v_px));
        let back = cam.lidar_from_image(proj.u_px, proj.v_px, proj.depth_m).unwrap();
        assert!((back - p).norm() < 1e-3);
        assert!(cam.image_from_lidar(&Point3::new(0.0, -5.0, 0.0)).is_none());
        let m = cam.image_from_lidar_matrix() * nalgebra::Vector4::new(2.0, 20.0, -1.0, 1.0);
        assert!((m.x / m.z - proj.u_px as f64).abs() < 1e-3);
        let _ = isometry_from_wxyz([0.0; 3], [1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn refuses_bad_cameras() {
        let id = Isometry3::identity();
        assert!(
            PinholeCamera::from_rows([[0.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]], 10, 10, id)
                .is_err()
        );
        assert!(
            PinholeCamera::from_rows([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 2.0]], 10, 10, id)
                .is_err()
        );
        assert!(
            PinholeCamera::from_rows([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]], 0, 10, id).is_err()
        );
    }

    #[test]
    fn bevfusion_test_mode_on_nuscenes_images() {
        // 1600 x 900 at 0.48 -> 768 x 432; crop x centred (768 - 704) / 2 = 32, crop y 432 - 256 = 176.
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let aug = ImageAugmentationConfig::bevfusion_test()
            .sample([1600, 900], &mut rng)
            .unwrap();
        assert_eq!(aug.resize_dims_wh_px, [768, 432]);
        assert_eq!(aug.crop_px, [32, 176, 736, 432]);
        assert_eq!(aug.output_size_wh_px(), [704, 256]);
        let out = aug.apply_to_pixel([800.0, 450.0]);
        assert!(
            (out[0] - 352.0).abs() < 1e-4 && (out[1] - 40.0).abs() < 1e-4,
            "{out:?}"
        );
    }

    #[test]
    fn flip_and_rotation_match_bevfusion_formula() {
        // Resize 0.5, crop (10, 20, 110, 70) -> 100 x 50, flip, rotate 90 deg about (50, 25).
        let aug = ImageAugmentation {
            resize: 0.5,
            resize_dims_wh_px: [200, 100],
            crop_px: [10, 20, 110, 70],
            flip: true,
            rotate_deg: 90.0,
        };
        // Pixel (40, 60) -> resized (20, 30) -> cropped (10, 10) -> flipped (90, 10) -> rotated with
        // A = [[0, 1], [-1, 0]]: A (p - c) + c = (10 - 25 + 50, -(90 - 50) + 25) = (35, -15).
        let out = aug.apply_to_pixel([40.0, 60.0]);
        assert!(
            (out[0] - 35.0).abs() < 1e-4 && (out[1] + 15.0).abs() < 1e-4,
            "{out:?}"
        );
        let back = aug.unapply_to_pixel(out).unwrap();
        assert!((back[0] - 40.0).abs() < 1e-4 && (back[1] - 60.0).abs() < 1e-4);
        let m4 = aug.matrix4() * nalgebra::Vector4::new(40.0, 60.0, 7.0, 1.0);
        assert!((m4.x - 35.0).abs() < 1e-9 && (m4.z - 7.0).abs() < 1e-12);
        assert_eq!(aug.matrix3()[(2, 2)], 1.0);
    }

    #[test]
    fn train_sampling_is_seeded_and_bounded() {
        let cfg = ImageAugmentationConfig::bevfusion_train();
        let draw = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..100)
                .map(|_| cfg.sample([1600, 900], &mut rng).unwrap())
                .collect::<Vec<_>>()
        };
        let a = draw(3);
        assert_eq!(a, draw(3));
        for aug in &a {
            assert!((0.38..=0.55).contains(&aug.resize) && aug.rotate_deg.abs() <= 5.4);
            assert_eq!(aug.output_size_wh_px(), [704, 256]);
            assert!(aug.crop_px[0] >= 0 && aug.crop_px[2] <= aug.resize_dims_wh_px[0].max(704) as i32);
            assert_eq!(aug.crop_px[3], aug.resize_dims_wh_px[1] as i32);
        }
        assert!(a.iter().any(|x| x.flip) && a.iter().any(|x| !x.flip));
        let mut bad = cfg;
        bad.bottom_crop_range = [0.0, 1.0];
        assert!(bad.validate().is_err());
    }
}
