//! Oriented 3-D boxes in the nuScenes convention, point-in-box tests, and rotated BEV / 3-D IoU.

use nalgebra::{Isometry3, Point2, Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::frames::{check_stride, rotation_from_yaw, wrap_angle, yaw_from_rotation};
use crate::polygon::{convex_intersection, signed_area};

/// An oriented 3-D box with yaw only (nuScenes convention).
///
/// `center` is the box centre (not the bottom centre used by mmdet3d). In the box frame x runs along the length
/// `l`, y along the width `w`, z up along the height `h`; `yaw_rad` rotates the box frame about +z
/// (counter-clockwise seen from above; 0 means the length points along +x of the frame the box lives in).
/// `velocity_mps` is `[vx, vy]` in that same frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Box3d {
    /// Box centre in metres.
    pub center: Point3<f32>,
    /// `[w, l, h]` in metres (nuScenes order: width, length, height).
    pub size_wlh_m: [f32; 3],
    /// Heading about +z in radians.
    pub yaw_rad: f32,
    /// Ground-plane velocity `[vx, vy]` in metres per second.
    pub velocity_mps: [f32; 2],
}

impl Box3d {
    /// A box at rest.
    pub fn new(center: Point3<f32>, size_wlh_m: [f32; 3], yaw_rad: f32) -> Self {
        Box3d {
            center,
            size_wlh_m,
            yaw_rad,
            velocity_mps: [0.0, 0.0],
        }
    }

    /// A box at rest whose heading is the yaw of a full rotation (nuScenes `quaternion_yaw`; pitch and roll are
    /// dropped). To move an annotation between frames exactly as nuscenes-devkit does, compose the quaternions
    /// first (`lidar_from_global.rotation * rotation`) and build the box in the target frame.
    pub fn from_rotation(center: Point3<f32>, size_wlh_m: [f32; 3], rotation: &UnitQuaternion<f64>) -> Self {
        Self::new(center, size_wlh_m, yaw_from_rotation(rotation) as f32)
    }

    /// The same box with velocity `[vx, vy]`.
    pub fn with_velocity(self, velocity_mps: [f32; 2]) -> Self {
        Box3d { velocity_mps, ..self }
    }

    /// Width (extent along the box y axis) in metres.
    pub fn width_m(&self) -> f32 {
        self.size_wlh_m[0]
    }

    /// Length (extent along the box x axis) in metres.
    pub fn length_m(&self) -> f32 {
        self.size_wlh_m[1]
    }

    /// Height in metres.
    pub fn height_m(&self) -> f32 {
        self.size_wlh_m[2]
    }

    /// Volume in cubic metres.
    pub fn volume_m3(&self) -> f32 {
        self.size_wlh_m.iter().product()
    }

    /// The box's rotation as a quaternion (yaw about +z).
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        rotation_from_yaw(self.yaw_rad as f64)
    }

    /// `frame_from_box`: maps box-frame coordinates into the frame the box lives in.
    pub fn frame_from_box(&self) -> Isometry3<f64> {
        Isometry3::from_parts(self.center.cast::<f64>().coords.into(), self.rotation())
    }

    /// A point in the box frame (x along length, y along width, z up; origin at the centre).
    #[inline]
    pub fn to_local(&self, p: &Point3<f32>) -> Point3<f32> {
        let (s, c) = self.yaw_rad.sin_cos();
        let d = p - self.center;
        Point3::new(c * d.x + s * d.y, -s * d.x + c * d.y, d.z)
    }

    /// Whether `p` is inside the box or on its surface (inclusive).
    #[inline]
    pub fn contains(&self, p: &Point3<f32>) -> bool {
        self.contains_with_margin(p, 0.0)
    }

    /// Whether `p` is inside the box grown by `margin_m` on every face (a negative margin shrinks it).
    #[inline]
    pub fn contains_with_margin(&self, p: &Point3<f32>, margin_m: f32) -> bool {
        let q = self.to_local(p);
        let [w, l, h] = self.size_wlh_m;
        q.x.abs() <= 0.5 * l + margin_m && q.y.abs() <= 0.5 * w + margin_m && q.z.abs() <= 0.5 * h + margin_m
    }

    /// How many points of a flat buffer (`stride` floats per point, x y z first) lie in the box grown by
    /// `margin_m`, as nuScenes `num_lidar_pts`. Fails when the buffer does not hold whole points.
    pub fn count_points(&self, points: &[f32], stride: usize, margin_m: f32) -> Result<usize> {
        check_stride(points.len(), stride)?;
        let (s, c) = self.yaw_rad.sin_cos();
        let [w, l, h] = self.size_wlh_m;
        let (hl, hw, hh) = (0.5 * l + margin_m, 0.5 * w + margin_m, 0.5 * h + margin_m);
        let (cx, cy, cz) = (self.center.x, self.center.y, self.center.z);
        let n = points
            .chunks_exact(stride)
            .filter(|p| {
                let (dx, dy, dz) = (p[0] - cx, p[1] - cy, p[2] - cz);
                (c * dx + s * dy).abs() <= hl && (-s * dx + c * dy).abs() <= hw && dz.abs() <= hh
            })
            .count();
        Ok(n)
    }

    /// The eight corners in nuScenes `Box.corners()` order: first the four front corners (+x of the box, along its
    /// length), then the four rear ones; within each face (left-top, right-top, right-bottom, left-bottom), with
    /// left = +y and top = +z of the box.
    pub fn corners(&self) -> [Point3<f32>; 8] {
        let [w, l, h] = self.size_wlh_m.map(|v| 0.5 * v);
        let xs = [l, l, l, l, -l, -l, -l, -l];
        let ys = [w, -w, -w, w, w, -w, -w, w];
        let zs = [h, h, -h, -h, h, h, -h, -h];
        let (s, c) = self.yaw_rad.sin_cos();
        std::array::from_fn(|i| {
            Point3::new(
                self.center.x + c * xs[i] - s * ys[i],
                self.center.y + s * xs[i] + c * ys[i],
                self.center.z + zs[i],
            )
        })
    }

    /// The ground-plane footprint as 4 counter-clockwise corners in `f64`.
    pub fn bev_corners(&self) -> [Point2<f64>; 4] {
        let hl = 0.5 * self.size_wlh_m[1] as f64;
        let hw = 0.5 * self.size_wlh_m[0] as f64;
        let (s, c) = (self.yaw_rad as f64).sin_cos();
        let (cx, cy) = (self.center.x as f64, self.center.y as f64);
        let local = [(hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw)];
        local.map(|(x, y)| Point2::new(cx + c * x - s * y, cy + s * x + c * y))
    }

    /// The box expressed in another frame: `target_from_source * self`.
    ///
    /// The centre is transformed, the yaw is that of `target_from_source.rotation * rotation_from_yaw(yaw)` (as
    /// nuScenes `quaternion_yaw` after `Box.rotate`), wrapped into `(-pi, pi]`, and the velocity `[vx, vy, 0]`
    /// is rotated (its xy part kept). Exact for rotations about z; small pitch and roll are dropped.
    pub fn transformed(&self, target_from_source: &Isometry3<f64>) -> Box3d {
        let center = (target_from_source * self.center.cast::<f64>()).cast::<f32>();
        let yaw = yaw_from_rotation(&(target_from_source.rotation * self.rotation()));
        let v = Vector3::new(self.velocity_mps[0] as f64, self.velocity_mps[1] as f64, 0.0);
        let v = target_from_source.rotation * v;
        Box3d {
            center,
            size_wlh_m: self.size_wlh_m,
            yaw_rad: wrap_angle(yaw) as f32,
            velocity_mps: [v.x as f32, v.y as f32],
        }
    }

    /// Radius of the circle around the centre that holds the footprint.
    fn bev_radius(&self) -> f64 {
        0.5 * (self.size_wlh_m[0] as f64).hypot(self.size_wlh_m[1] as f64)
    }
}

/// Area of the intersection of the two boxes' ground-plane footprints, in square metres.
pub fn bev_intersection_area(a: &Box3d, b: &Box3d) -> f64 {
    let d = ((a.center.x - b.center.x) as f64).hypot((a.center.y - b.center.y) as f64);
    if d > a.bev_radius() + b.bev_radius() {
        return 0.0;
    }
    let inter = convex_intersection(&a.bev_corners(), &b.bev_corners());
    signed_area(inter.points()).max(0.0)
}

/// Rotated bird's-eye-view IoU of two boxes (footprints only, heights ignored), in `[0, 1]`.
///
/// Exactly 1 for identical boxes, 0 for touching or disjoint ones; 0 when both footprints are degenerate.
pub fn bev_iou(a: &Box3d, b: &Box3d) -> f32 {
    let inter = bev_intersection_area(a, b);
    let area_a = a.size_wlh_m[0] as f64 * a.size_wlh_m[1] as f64;
    let area_b = b.size_wlh_m[0] as f64 * b.size_wlh_m[1] as f64;
    ratio(inter, area_a + area_b - inter)
}

/// 3-D IoU of two yaw-only boxes: BEV intersection area times z overlap over the union volume, in `[0, 1]`.
pub fn iou_3d(a: &Box3d, b: &Box3d) -> f32 {
    let (az, bz) = (a.center.z as f64, b.center.z as f64);
    let (ah, bh) = (0.5 * a.size_wlh_m[2] as f64, 0.5 * b.size_wlh_m[2] as f64);
    let z_overlap = ((az + ah).min(bz + bh) - (az - ah).max(bz - bh)).max(0.0);
    if z_overlap <= 0.0 {
        return 0.0;
    }
    let inter = bev_intersection_area(a, b) * z_overlap;
    let vol_a = a.size_wlh_m.iter().map(|v| *v as f64).product::<f64>();
    let vol_b = b.size_wlh_m.iter().map(|v| *v as f64).product::<f64>();
    ratio(inter, vol_a + vol_b - inter)
}

fn ratio(inter: f64, union: f64) -> f32 {
    if union.is_nan() || union <= 0.0 || !inter.is_finite() {
        return 0.0;
    }
    (inter / union).clamp(0.0, 1.0) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::FRAC_PI_4;

    fn b(x: f32, y: f32, z: f32, w: f32, l: f32, h: f32, yaw: f32) -> Box3d {
        Box3d::new(Point3::new(x, y, z), [w, l, h], yaw)
    }

    #[test]
    fn corners_follow_nuscenes_order() {
        let bx = b(1.0, 2.0, 3.0, 2.0, 4.0, 1.0, 0.0);
        let c = bx.corners();
        assert_eq!(c[0], Point3::new(3.0, 3.0, 3.5));
        assert_eq!(c[1], Point3::new(3.0, 1.0, 3.5));
        assert_eq!(c[6], Point3::new(-1.0, 1.0, 2.5));
        for p in c {
            assert!(bx.contains(&p));
            assert!(!bx.contains_with_margin(&p, -1e-3));
        }
    }

    #[test]
    fn contains_respects_yaw() {
        let bx = b(0.0, 0.0, 0.0, 1.0, 4.0, 2.0, std::f32::consts::FRAC_PI_2);
        // Length now runs along y.
        assert!(bx.contains(&Point3::new(0.0, 1.9, 0.0)));
        assert!(!bx.contains(&Point3::new(1.9, 0.0, 0.0)));
        assert!(bx.contains_with_margin(&Point3::new(0.55, 0.0, 0.0), 0.1));
        let pts = [0.0f32, 1.9, 0.0, 1.0, 1.9, 0.0, 0.0, 1.0];
        assert_eq!(bx.count_points(&pts, 4, 0.0).unwrap(), 1);
        assert!(bx.count_points(&pts, 3, 0.0).is_err());
    }

    #[test]
    fn iou_identical_touching_nested_disjoint() {
        let a = b(10.0, -3.0, 1.0, 1.9, 4.6, 1.7, 0.7);
        assert!((bev_iou(&a, &a) - 1.0).abs() < 1e-6);
        assert!((iou_3d(&a, &a) - 1.0).abs() < 1e-6);
        let unit = b(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0);
        assert_eq!(bev_iou(&unit, &b(1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0)), 0.0);
        assert_eq!(iou_3d(&unit, &b(0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0)), 0.0);
        assert_eq!(bev_iou(&unit, &b(5.0, 5.0, 0.0, 1.0, 1.0, 1.0, 0.3)), 0.0);
        let inner = b(0.1, -0.1, 0.05, 0.5, 0.4, 0.5, FRAC_PI_4);
        assert!((bev_iou(&unit, &inner) - 0.2).abs() < 1e-6);
        assert!((iou_3d(&unit, &inner) - 0.1).abs() < 1e-6);
        // Same footprint rotated by 180 degrees is the same box.
        let flipped = Box3d {
            yaw_rad: a.yaw_rad + std::f32::consts::PI,
            ..a
        };
        assert!((bev_iou(&a, &flipped) - 1.0).abs() < 1e-5);
        let zero = b(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        assert_eq!(bev_iou(&zero, &zero), 0.0);
    }

    #[test]
    fn square_rotated_45_degrees_against_closed_form() {
        // Unit square and the same square rotated by 45 degrees: the intersection is a regular octagon of area
        // 2 (sqrt 2 - 1) ~ 0.828427, so IoU = 0.828427 / (2 - 0.828427).
        let a = b(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0);
        let r = b(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, FRAC_PI_4);
        let octagon = 2.0 * (2.0f64.sqrt() - 1.0);
        assert!((bev_intersection_area(&a, &r) - octagon).abs() < 1e-6);
        assert!((bev_iou(&a, &r) as f64 - octagon / (2.0 - octagon)).abs() < 1e-6);
    }

    #[test]
    fn from_rotation_takes_the_yaw() {
        let q = crate::frames::isometry_from_wxyz([0.0; 3], [0.9238795, 0.0, 0.0, 0.3826834]).rotation;
        let bx = Box3d::from_rotation(Point3::origin(), [1.0, 2.0, 1.0], &q);
        assert!((bx.yaw_rad - FRAC_PI_4).abs() < 1e-6);
    }

    #[test]
    fn transformed_rotates_yaw_and_velocity() {
        let bx = b(1.0, 0.0, 0.5, 2.0, 4.0, 1.5, 0.25).with_velocity([3.0, 0.0]);
        let rot = Isometry3::from_parts(
            Vector3::new(0.0, 0.0, 1.0).into(),
            rotation_from_yaw(std::f64::consts::FRAC_PI_2),
        );
        let t = bx.transformed(&rot);
        assert!((t.center - Point3::new(0.0, 1.0, 1.5)).norm() < 1e-6);
        assert!((t.yaw_rad - (0.25 + std::f32::consts::FRAC_PI_2)).abs() < 1e-6);
        assert!((t.velocity_mps[0]).abs() < 1e-6 && (t.velocity_mps[1] - 3.0).abs() < 1e-6);
        let back = t.transformed(&rot.inverse());
        assert!((back.center - bx.center).norm() < 1e-6 && (back.yaw_rad - bx.yaw_rad).abs() < 1e-6);
    }
}
