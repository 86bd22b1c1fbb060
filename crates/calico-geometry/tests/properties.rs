//! Property tests for the invariants listed in the crate docs.

use calico_geometry::camera::ImageAugmentation;
use calico_geometry::frames::{
    isometry_from_matrix4, isometry_from_wxyz, matrix4_from_isometry, rotation_from_yaw,
    transform_points_in_place, wrap_angle, yaw_from_rotation,
};
use calico_geometry::{BevAugmentation, BevGrid, Box3d, CellIdx, bev_iou, iou_3d};
use nalgebra::{Point3, Vector2};
use proptest::prelude::*;
use std::f32::consts::PI;

fn isometry() -> impl Strategy<Value = nalgebra::Isometry3<f64>> {
    (
        prop::array::uniform3(-200.0f64..200.0),
        prop::array::uniform4(-1.0f64..1.0),
    )
        .prop_filter("quaternion away from zero", |(_, q)| {
            q.iter().map(|v| v * v).sum::<f64>() > 1e-2
        })
        .prop_map(|(t, q)| isometry_from_wxyz(t, q))
}

fn box3d() -> impl Strategy<Value = Box3d> {
    (
        prop::array::uniform3(-50.0f32..50.0),
        prop::array::uniform3(0.3f32..12.0),
        -PI..PI,
        prop::array::uniform2(-20.0f32..20.0),
    )
        .prop_map(|(c, s, yaw, v)| Box3d::new(Point3::new(c[0], c[1], c[2] * 0.05), s, yaw).with_velocity(v))
}

fn augmentation() -> impl Strategy<Value = BevAugmentation> {
    (
        -PI..PI,
        0.8f32..1.2,
        any::<bool>(),
        any::<bool>(),
        prop::array::uniform3(-2.0f32..2.0),
    )
        .prop_map(
            |(rotation_rad, scale, flip_x, flip_y, translation_m)| BevAugmentation {
                rotation_rad,
                scale,
                flip_x,
                flip_y,
                translation_m,
            },
        )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn inverse_after_transform_is_identity(iso in isometry(), p in prop::array::uniform3(-100.0f64..100.0)) {
        let p = Point3::from(p);
        let back = iso.inverse() * (iso * p);
        prop_assert!((back - p).norm() < 1e-9);
        let m = matrix4_from_isometry(&iso);
        prop_assert!((iso.inverse().to_homogeneous() * m - nalgebra::Matrix4::identity()).abs().max() < 1e-12);
        let round = isometry_from_matrix4(&m).unwrap();
        prop_assert!((round * p - iso * p).norm() < 1e-9);
        // The same on a strided f32 buffer, in place.
        let mut buf = [p.x as f32, p.y as f32, p.z as f32, 0.5, 0.25];
        transform_points_in_place(&iso, &mut buf, 5).unwrap();
        transform_points_in_place(&iso.inverse(), &mut buf, 5).unwrap();
        prop_assert!((Point3::new(buf[0], buf[1], buf[2]).cast::<f64>() - p).norm() < 1e-3);
        prop_assert_eq!(&buf[3..], &[0.5f32, 0.25][..]);
    }

    #[test]
    fn yaw_survives_rotation_round_trip(yaw in -3.1f64..3.1, other in -3.1f64..3.1) {
        let composed = rotation_from_yaw(other) * rotation_from_yaw(yaw);
        prop_assert!(wrap_angle(yaw_from_rotation(&composed) - (yaw + other)).abs() < 1e-9);
    }

    #[test]
    fn cell_of_center_of_is_identity(
        x_min in -80.0f32..10.0,
        y_min in -80.0f32..10.0,
        cell_i in 0usize..10,
        nx in 1usize..400,
        ny in 1usize..400,
        fx in 0.0f64..1.0,
        fy in 0.0f64..1.0,
    ) {
        let cell = [0.075f32, 0.1, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0][cell_i];
        let grid = BevGrid::new([x_min, x_min + nx as f32 * cell], [y_min, y_min + ny as f32 * cell], cell).unwrap();
        prop_assert_eq!(grid.dims(), [nx, ny]);
        let c = CellIdx { ix: (fx * nx as f64) as usize % nx, iy: (fy * ny as f64) as usize % ny };
        let [x, y] = grid.center_of(c);
        prop_assert_eq!(grid.cell_of(x, y), Some(c));
        let flat = grid.flat_index(c).unwrap();
        prop_assert_eq!(grid.cell_from_flat(flat), Some(c));
        let [u, v] = grid.continuous_coords(x, y);
        prop_assert!((u - c.ix as f32).abs() < 1e-3 && (v - c.iy as f32).abs() < 1e-3);
    }

    #[test]
    fn augmenting_points_and_boxes_keeps_points_inside(
        b in box3d(),
        aug in augmentation(),
        local in prop::collection::vec(prop::array::uniform3(-0.99f32..0.99), 1..24),
    ) {
        let frame = b.frame_from_box();
        let [w, l, h] = b.size_wlh_m;
        let mut points: Vec<f32> = Vec::new();
        for f in &local {
            let q = frame * Point3::new((f[0] * 0.5 * l) as f64, (f[1] * 0.5 * w) as f64, (f[2] * 0.5 * h) as f64);
            points.extend_from_slice(&[q.x as f32, q.y as f32, q.z as f32, 0.3, 0.05]);
        }
        prop_assert_eq!(b.count_points(&points, 5, 0.0).unwrap(), local.len());
        aug.apply_to_points(&mut points, 5).unwrap();
        let ab = aug.apply_to_box(&b);
        for p in points.chunks(5) {
            prop_assert!(ab.contains(&Point3::new(p[0], p[1], p[2])), "{:?} left {:?}", p, ab);
            prop_assert_eq!(&p[3..], &[0.3f32, 0.05][..]);
        }
    }

    #[test]
    fn augmentation_preserves_iou(a in box3d(), offset in prop::array::uniform3(-3.0f32..3.0), size in prop::array::uniform3(0.3f32..8.0), yaw in -PI..PI, aug in augmentation()) {
        let b = Box3d::new(a.center + nalgebra::Vector3::from(offset).component_mul(&nalgebra::Vector3::new(1.0, 1.0, 0.2)), size, yaw);
        let (aa, ab) = (aug.apply_to_box(&a), aug.apply_to_box(&b));
        prop_assert!((bev_iou(&a, &b) - bev_iou(&aa, &ab)).abs() < 1e-4);
        prop_assert!((iou_3d(&a, &b) - iou_3d(&aa, &ab)).abs() < 1e-4);
        prop_assert!((bev_iou(&a, &b) - bev_iou(&b, &a)).abs() < 1e-6);
        prop_assert!((0.0..=1.0).contains(&bev_iou(&a, &b)));
        prop_assert!(iou_3d(&a, &b) <= bev_iou(&a, &b) + 1e-6 || a.size_wlh_m[2] != b.size_wlh_m[2]);
        prop_assert!((bev_iou(&aa, &aa) - 1.0).abs() < 1e-6);
        prop_assert!((iou_3d(&a, &a) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn box_frame_change_round_trips(b in box3d(), iso in isometry()) {
        // Only yaw-only rotations keep a Box3d exact; use the yaw part of the random isometry.
        let yaw_only = nalgebra::Isometry3::from_parts(iso.translation, rotation_from_yaw(yaw_from_rotation(&iso.rotation)));
        let back = b.transformed(&yaw_only).transformed(&yaw_only.inverse());
        prop_assert!((back.center - b.center).norm() < 1e-3);
        prop_assert!(wrap_angle((back.yaw_rad - b.yaw_rad) as f64).abs() < 1e-4);
        prop_assert!((Vector2::from(back.velocity_mps) - Vector2::from(b.velocity_mps)).norm() < 1e-3);
        prop_assert!((bev_iou(&back, &b) - 1.0).abs() < 1e-3);
    }

    #[test]
    fn image_aug_inverse_maps_back(
        resize in 0.2f64..2.0,
        crop in prop::array::uniform2(-50i32..300),
        size in prop::array::uniform2(16i32..800),
        flip in any::<bool>(),
        rotate_deg in -30.0f64..30.0,
        uv in prop::array::uniform2(-100.0f32..1700.0),
    ) {
        let aug = ImageAugmentation {
            resize,
            resize_dims_wh_px: [(1600.0 * resize) as u32, (900.0 * resize) as u32],
            crop_px: [crop[0], crop[1], crop[0] + size[0], crop[1] + size[1]],
            flip,
            rotate_deg,
        };
        let out = aug.apply_to_pixel(uv);
        let back = aug.unapply_to_pixel(out).unwrap();
        prop_assert!((back[0] - uv[0]).abs() < 1e-2 && (back[1] - uv[1]).abs() < 1e-2);
        // Independent step-by-step pipeline: resize, crop, flip (mirror in the crop), rotate about the crop centre
        // by PIL's counter-clockwise angle (y points down, so the matrix is [[c, s], [-s, c]]).
        let (mut x, y) = (uv[0] as f64 * resize - crop[0] as f64, uv[1] as f64 * resize - crop[1] as f64);
        if flip {
            x = size[0] as f64 - x;
        }
        let (cx, cy) = (size[0] as f64 / 2.0, size[1] as f64 / 2.0);
        let (s, c) = rotate_deg.to_radians().sin_cos();
        let (rx, ry) = (c * (x - cx) + s * (y - cy) + cx, -s * (x - cx) + c * (y - cy) + cy);
        prop_assert!((out[0] as f64 - rx).abs() < 1e-2 && (out[1] as f64 - ry).abs() < 1e-2);
        let m3 = aug.matrix3() * nalgebra::Vector3::new(uv[0] as f64, uv[1] as f64, 1.0);
        prop_assert!((m3.x - rx).abs() < 1e-2 && (m3.y - ry).abs() < 1e-2);
    }
}

#[test]
fn every_cell_of_the_preset_grids_round_trips() {
    let fine = BevGrid::new([-54.0, 54.0], [-54.0, 54.0], 0.075).unwrap();
    for grid in [
        BevGrid::bevfusion_map(),
        BevGrid::bevfusion_voxel0075(),
        BevGrid::bevfusion_camera(),
        fine,
    ] {
        for ix in 0..grid.nx() {
            for iy in 0..grid.ny() {
                let c = CellIdx { ix, iy };
                let [x, y] = grid.center_of(c);
                assert_eq!(grid.cell_of(x, y), Some(c), "{grid:?}");
            }
        }
    }
}
