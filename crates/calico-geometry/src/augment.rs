//! Global BEV augmentation (rotation, scale, flips, translation) as one 4x4 matrix for points and boxes.

use nalgebra::{Matrix3, Matrix4, Point3, Vector3};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::boxes::Box3d;
use crate::error::{Error, Result};
use crate::frames::{check_stride, wrap_angle};

/// One sampled global augmentation of a LiDAR sweep, as BEVFusion's `GlobalRotScaleTrans` then `RandomFlip3D`.
///
/// Applied to a point `p`: `p_aug = F * (scale * (R_z(rotation_rad) * p + translation_m))`, where `F` negates x
/// when `flip_x` (BEVFusion's "vertical" flip) and y when `flip_y` (its "horizontal" flip). The matrix
/// [`BevAugmentation::lidar_aug_from_lidar`] is BEVFusion's `lidar_aug_matrix`; the LSS view transform applies
/// it to frustum points so the camera BEV lands in the same augmented frame as the LiDAR BEV.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevAugmentation {
    /// Rotation about +z (counter-clockwise seen from above), applied first.
    pub rotation_rad: f32,
    /// Uniform scale, applied after the rotation and translation (so the translation is scaled too).
    pub scale: f32,
    /// Negate x (mirror across the y axis), applied last.
    pub flip_x: bool,
    /// Negate y (mirror across the x axis), applied last.
    pub flip_y: bool,
    /// Translation in metres added after the rotation, before the scale.
    pub translation_m: [f32; 3],
}

impl Default for BevAugmentation {
    fn default() -> Self {
        Self::identity()
    }
}

impl BevAugmentation {
    /// The augmentation that changes nothing.
    pub fn identity() -> Self {
        BevAugmentation {
            rotation_rad: 0.0,
            scale: 1.0,
            flip_x: false,
            flip_y: false,
            translation_m: [0.0; 3],
        }
    }

    fn flip_diag(&self) -> Vector3<f64> {
        Vector3::new(
            if self.flip_x { -1.0 } else { 1.0 },
            if self.flip_y { -1.0 } else { 1.0 },
            1.0,
        )
    }

    /// The linear part `F * scale * R_z` in `f64`.
    fn linear_f64(&self) -> Matrix3<f64> {
        let (s, c) = (self.rotation_rad as f64).sin_cos();
        let r = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        Matrix3::from_diagonal(&self.flip_diag()) * r * self.scale as f64
    }

    /// The homogeneous 4x4 `lidar_aug_from_lidar` matrix (BEVFusion's `lidar_aug_matrix`).
    pub fn lidar_aug_from_lidar(&self) -> Matrix4<f32> {
        self.lidar_aug_from_lidar_f64().cast::<f32>()
    }

    /// [`BevAugmentation::lidar_aug_from_lidar`] in `f64`.
    pub fn lidar_aug_from_lidar_f64(&self) -> Matrix4<f64> {
        let lin = self.linear_f64();
        let t = Vector3::from(self.translation_m.map(|v| v as f64));
        let t = Matrix3::from_diagonal(&self.flip_diag()) * t * self.scale as f64;
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        m
    }

    /// The inverse matrix `lidar_from_lidar_aug`; fails when `scale` is zero or not finite.
    pub fn lidar_from_lidar_aug(&self) -> Result<Matrix4<f32>> {
        if !(self.scale.is_finite() && self.scale != 0.0) {
            return Err(Error::Singular {
                what: "bev augmentation with zero scale",
            });
        }
        let m = self.lidar_aug_from_lidar_f64();
        let lin_inv = self.linear_f64().transpose() / (self.scale as f64 * self.scale as f64);
        let t_inv = -(lin_inv * m.fixed_view::<3, 1>(0, 3));
        let mut inv = Matrix4::identity();
        inv.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin_inv);
        inv.fixed_view_mut::<3, 1>(0, 3).copy_from(&t_inv);
        Ok(inv.cast::<f32>())
    }

    /// Augments one point.
    pub fn apply_to_point(&self, p: &Point3<f32>) -> Point3<f32> {
        self.lidar_aug_from_lidar().transform_point(p)
    }

    /// Augments in place the x, y, z (first three floats) of every point of a flat buffer with `stride` floats
    /// per point; other channels (intensity, time lag, ...) are untouched. Allocation-free.
    /// Fails when `stride < 3` or the length is not a multiple of `stride`.
    pub fn apply_to_points(&self, points: &mut [f32], stride: usize) -> Result<()> {
        check_stride(points.len(), stride)?;
        let m = self.lidar_aug_from_lidar();
        let (r, t) = (
            m.fixed_view::<3, 3>(0, 0).into_owned(),
            m.fixed_view::<3, 1>(0, 3).into_owned(),
        );
        for p in points.chunks_exact_mut(stride) {
            let out = r * Vector3::new(p[0], p[1], p[2]) + t;
            p[0] = out.x;
            p[1] = out.y;
            p[2] = out.z;
        }
        Ok(())
    }

    /// The yaw of a box after augmentation: rotated, then mirrored by the flips, wrapped into `(-pi, pi]`.
    pub fn apply_to_yaw(&self, yaw_rad: f32) -> f32 {
        let mut yaw = yaw_rad as f64 + self.rotation_rad as f64;
        if self.flip_y {
            yaw = -yaw;
        }
        if self.flip_x {
            yaw = std::f64::consts::PI - yaw;
        }
        wrap_angle(yaw) as f32
    }

    /// Augments a box: centre by the matrix, size times `scale`, yaw rotated and mirrored, velocity by the
    /// linear part (rotated, scaled and flipped; not translated), as mmdet3d's `LiDARInstance3DBoxes`.
    pub fn apply_to_box(&self, b: &Box3d) -> Box3d {
        let lin = self.linear_f64();
        let center = self
            .lidar_aug_from_lidar_f64()
            .transform_point(&b.center.cast::<f64>())
            .cast::<f32>();
        let v = lin * Vector3::new(b.velocity_mps[0] as f64, b.velocity_mps[1] as f64, 0.0);
        let s = self.scale.abs();
        Box3d {
            center,
            size_wlh_m: b.size_wlh_m.map(|v| v * s),
            yaw_rad: self.apply_to_yaw(b.yaw_rad),
            velocity_mps: [v.x as f32, v.y as f32],
        }
    }

    /// Augments boxes in place.
    pub fn apply_to_boxes(&self, boxes: &mut [Box3d]) {
        for b in boxes {
            *b = self.apply_to_box(b);
        }
    }
}

/// The distribution global BEV augmentations are drawn from; see the presets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevAugmentationConfig {
    /// Rotation drawn uniformly from `[min, max]` radians.
    pub rotation_range_rad: [f32; 2],
    /// Scale drawn uniformly from `[min, max]` (both > 0).
    pub scale_range: [f32; 2],
    /// Standard deviation of the zero-mean normal translation along x, y, z, in metres.
    pub translation_std_m: [f32; 3],
    /// Probability of negating x.
    pub flip_x_prob: f32,
    /// Probability of negating y.
    pub flip_y_prob: f32,
}

impl BevAugmentationConfig {
    /// BEVFusion fine-tuning (docs/method.md §2.1): rotation ±0.785 rad, scale [0.9, 1.1], translation std
    /// 0.5 m per axis, flips of both BEV axes with p = 0.5 each.
    pub fn bevfusion_finetune() -> Self {
        BevAugmentationConfig {
            rotation_range_rad: [-0.785, 0.785],
            scale_range: [0.9, 1.1],
            translation_std_m: [0.5; 3],
            flip_x_prob: 0.5,
            flip_y_prob: 0.5,
        }
    }

    /// CALICO pre-training views (docs/method.md §4.1): rotation U(-pi/2, pi/2), scale U(0.9, 1.1), flips p =
    /// 0.5 per axis, no translation (so point i of both views is the same physical point).
    pub fn calico_pretrain() -> Self {
        BevAugmentationConfig {
            rotation_range_rad: [-std::f32::consts::FRAC_PI_2, std::f32::consts::FRAC_PI_2],
            scale_range: [0.9, 1.1],
            translation_std_m: [0.0; 3],
            flip_x_prob: 0.5,
            flip_y_prob: 0.5,
        }
    }

    /// No augmentation (every sample is the identity).
    pub fn none() -> Self {
        BevAugmentationConfig {
            rotation_range_rad: [0.0, 0.0],
            scale_range: [1.0, 1.0],
            translation_std_m: [0.0; 3],
            flip_x_prob: 0.0,
            flip_y_prob: 0.0,
        }
    }

    /// Checks every field: finite, `min <= max`, scales > 0, std >= 0, probabilities in `[0, 1]`.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, value: f32, reason| {
            Err(Error::InvalidConfig {
                field,
                value: value as f64,
                reason,
            })
        };
        let [r0, r1] = self.rotation_range_rad;
        if !(r0.is_finite() && r1.is_finite() && r0 <= r1) {
            return bad("rotation_range_rad", r0, "must be finite with min <= max");
        }
        let [s0, s1] = self.scale_range;
        if !(s0.is_finite() && s1.is_finite() && s0 > 0.0 && s0 <= s1) {
            return bad("scale_range", s0, "must be finite with 0 < min <= max");
        }
        if let Some(s) = self
            .translation_std_m
            .iter()
            .find(|s| !(s.is_finite() && **s >= 0.0))
        {
            return bad("translation_std_m", *s, "must be finite and >= 0");
        }
        for (field, p) in [
            ("flip_x_prob", self.flip_x_prob),
            ("flip_y_prob", self.flip_y_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return bad(field, p, "must be in [0, 1]");
            }
        }
        Ok(())
    }

    /// Draws one augmentation. Always consumes the same number of random values (rotation, scale, three normals,
    /// two flips, in that order), so a seeded RNG gives the same stream whatever the config.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<BevAugmentation> {
        self.validate()?;
        let uniform = |rng: &mut R, [lo, hi]: [f32; 2]| lo + (hi - lo) * rng.random::<f32>();
        let rotation_rad = uniform(rng, self.rotation_range_rad);
        let scale = uniform(rng, self.scale_range);
        let mut translation_m = [0.0f32; 3];
        for (t, std) in translation_m.iter_mut().zip(self.translation_std_m) {
            *t = std * rng.sample::<f32, _>(StandardNormal);
        }
        let flip_x = rng.random::<f32>() < self.flip_x_prob;
        let flip_y = rng.random::<f32>() < self.flip_y_prob;
        Ok(BevAugmentation {
            rotation_rad,
            scale,
            flip_x,
            flip_y,
            translation_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn matrix_matches_formula_and_inverse() {
        let aug = BevAugmentation {
            rotation_rad: 0.3,
            scale: 1.1,
            flip_x: true,
            flip_y: true,
            translation_m: [1.0, -2.0, 0.5],
        };
        let p = Point3::new(3.0f32, 4.0, -1.0);
        let (s, c) = 0.3f32.sin_cos();
        let rp = Point3::new(c * 3.0 - s * 4.0 + 1.0, s * 3.0 + c * 4.0 - 2.0, -0.5);
        let expect = Point3::new(-1.1 * rp.x, -1.1 * rp.y, 1.1 * rp.z);
        assert!((aug.apply_to_point(&p) - expect).norm() < 1e-5);
        let inv = aug.lidar_from_lidar_aug().unwrap();
        assert!(
            (inv * aug.lidar_aug_from_lidar() - Matrix4::identity())
                .abs()
                .max()
                < 1e-6
        );
        assert!(
            BevAugmentation { scale: 0.0, ..aug }
                .lidar_from_lidar_aug()
                .is_err()
        );
    }

    #[test]
    fn box_yaw_follows_its_heading_point() {
        // The point one metre ahead of the box centre along its heading must stay ahead after augmentation.
        let b = Box3d::new(Point3::new(5.0, 2.0, 0.5), [2.0, 4.0, 1.5], 0.4).with_velocity([2.0, 1.0]);
        for (fx, fy) in [(false, false), (true, false), (false, true), (true, true)] {
            let aug = BevAugmentation {
                rotation_rad: -0.7,
                scale: 0.9,
                flip_x: fx,
                flip_y: fy,
                translation_m: [0.5, 0.1, 0.0],
            };
            let ahead = b.center + Vector3::new(b.yaw_rad.cos(), b.yaw_rad.sin(), 0.0);
            let ab = aug.apply_to_box(&b);
            let d = aug.apply_to_point(&ahead) - ab.center;
            let diff = wrap_angle((d.y.atan2(d.x) - ab.yaw_rad) as f64);
            assert!(diff.abs() < 1e-5, "{diff}");
            // Velocity is the image of the velocity vector under the linear part.
            let tip = aug.apply_to_point(&(b.center + Vector3::new(2.0, 1.0, 0.0))) - ab.center;
            assert!((tip.x - ab.velocity_mps[0]).abs() < 1e-5 && (tip.y - ab.velocity_mps[1]).abs() < 1e-5);
            assert!((ab.size_wlh_m[1] - 3.6).abs() < 1e-6);
        }
    }

    #[test]
    fn points_in_place_with_stride() {
        let aug = BevAugmentation {
            rotation_rad: 1.0,
            scale: 1.05,
            flip_x: false,
            flip_y: true,
            translation_m: [0.2; 3],
        };
        let mut pts = vec![1.0f32, 2.0, 3.0, 0.7, 0.05, -4.0, 0.5, 1.0, 0.1, 0.0];
        let orig = pts.clone();
        aug.apply_to_points(&mut pts, 5).unwrap();
        for (a, o) in pts.chunks(5).zip(orig.chunks(5)) {
            let expect = aug.apply_to_point(&Point3::new(o[0], o[1], o[2]));
            assert!((Point3::new(a[0], a[1], a[2]) - expect).norm() < 1e-5);
            assert_eq!(&a[3..], &o[3..]);
        }
        assert!(aug.apply_to_points(&mut pts[..9], 5).is_err());
    }

    #[test]
    fn sampling_is_seeded_and_in_range() {
        let cfg = BevAugmentationConfig::bevfusion_finetune();
        let draw = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..200)
                .map(|_| cfg.sample(&mut rng).unwrap())
                .collect::<Vec<_>>()
        };
        let (a, b) = (draw(7), draw(7));
        assert_eq!(a, b);
        assert_ne!(a, draw(8));
        assert!(
            a.iter()
                .all(|x| x.rotation_rad.abs() <= 0.785 && (0.9..=1.1).contains(&x.scale))
        );
        let flips = a.iter().filter(|x| x.flip_x).count();
        assert!((60..140).contains(&flips), "{flips}");
        let pre = BevAugmentationConfig::calico_pretrain();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert!((0..50).all(|_| pre.sample(&mut rng).unwrap().translation_m == [0.0; 3]));
        let mut none_rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(
            BevAugmentationConfig::none().sample(&mut none_rng).unwrap(),
            BevAugmentation::identity()
        );
    }

    #[test]
    fn config_validation_and_serde() {
        let mut cfg = BevAugmentationConfig::calico_pretrain();
        cfg.scale_range = [0.0, 1.0];
        assert!(matches!(
            cfg.validate(),
            Err(Error::InvalidConfig {
                field: "scale_range",
                ..
            })
        ));
        cfg = BevAugmentationConfig::calico_pretrain();
        cfg.flip_y_prob = 1.5;
        assert!(cfg.validate().is_err());
        let json = serde_json::to_string(&BevAugmentationConfig::bevfusion_finetune()).unwrap();
        let back: BevAugmentationConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, BevAugmentationConfig::bevfusion_finetune());
        assert!(
            serde_json::from_str::<BevAugmentationConfig>(&json.replace("flip_x_prob", "flipx")).is_err()
        );
    }
}
