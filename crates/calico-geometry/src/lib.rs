//! Frames, BEV grids, augmentations, pinhole cameras and oriented boxes for camera-LiDAR BEV perception.
//!
//! # Overview
//!
//! - [`frames`]: rigid transforms on `nalgebra::Isometry3<f64>` ([`frames::isometry_from_wxyz`] reads nuScenes
//!   `translation` + `[w, x, y, z]` rotation, [`frames::yaw_from_rotation`] is nuScenes `quaternion_yaw`),
//!   4x4 matrix conversions, in-place transforms of strided `f32` point buffers.
//! - [`BevGrid`]: a validated metric grid (range, cell size, `nx x ny` cells) with [`BevGrid::cell_of`],
//!   [`BevGrid::center_of`], the flat index of the `[C, X, Y]` layout and cell-centre coordinates for bilinear
//!   sampling.
//! - [`BevAugmentation`]: rotation about z, uniform scale, flips of each BEV axis and translation, as one 4x4
//!   `lidar_aug_from_lidar` matrix applied to points (in place, strided) and to [`Box3d`]s; sampled from a seeded
//!   RNG by [`BevAugmentationConfig`].
//! - [`camera`]: [`camera::PinholeCamera`] (intrinsics, image size, `camera_from_lidar`) projecting LiDAR points
//!   to pixels with depth, and [`camera::ImageAugmentation`] (resize, crop, flip, rotate) as BEVFusion's
//!   post-augmentation matrix.
//! - [`Box3d`]: oriented boxes (centre, `[w, l, h]`, yaw, velocity) with point-in-box, corners, frame changes,
//!   and the rotated [`bev_iou`] and [`iou_3d`].
//!
//! Key design decision: nalgebra is the only math type in the public API and every transform is named
//! `target_from_source`, composed in `f64` and applied to `f32` points at the end. Box IoU uses this crate's own
//! Sutherland-Hodgman clipping in `f64` rather than parry3d, whose convex intersection doubles the vertices of
//! coincident boxes and whose types are glam; so `bev_iou(a, a)` is exactly 1 and the crate has no
//! dependency heavier than nalgebra. The crate depends on no ML crate and does no file IO.
//!
//! # Conventions (one for the whole workspace; loaders convert into it on load)
//!
//! ```text
//!  ego frame (nuScenes)            LIDAR_TOP frame (nuScenes)          BEV tensor [C, X, Y] of a BevGrid
//!  on the ground, at the rear      about -90 deg yaw from ego: x to    in the (augmented) LiDAR frame
//!  axle                            the right, y forward (always read
//!                                  it from the calibration)
//!        x (forward)                      y (forward)                    iy = 0 1 2 ... ny-1   (y ->)
//!        ^                                ^                          ix=0  +--+--+--+
//!        |                                |                          ix=1  +--+--+--+    flat = ix*ny + iy
//!  y <---o z (up, out of page)            o---> x (right)             ...   (x grows down the first axis)
//!   (left)                              z up                        cell (ix,iy) = [x_min+ix*cell, +cell)
//!                                                                              x [y_min+iy*cell, +cell)
//!
//!  yaw: counter-clockwise about +z seen from above, 0 along +x, in (-pi, pi]; yaw = atan2 of the rotated +x axis
//!  box frame: x along the length l, y along the width w, z up; size = [w, l, h]; center = box centre
//! ```
//!
//! Frames chain as point_sensor -> ego (calibrated_sensor) -> global (ego_pose):
//! `global_from_lidar = global_from_ego * ego_from_lidar`.
//! Bilinear sampling of a BEV map uses cell-centre coordinates `u = (x - x_min)/cell - 0.5`.
//!
//! # Example
//!
//! ```
//! use calico_geometry::frames::{isometry_from_wxyz, yaw_from_rotation};
//! use calico_geometry::{bev_iou, BevAugmentation, BevGrid, Box3d};
//! use nalgebra::Point3;
//!
//! // A nuScenes LIDAR_TOP calibration: lidar +y (forward) becomes ego +x.
//! let h = std::f64::consts::FRAC_1_SQRT_2;
//! let ego_from_lidar = isometry_from_wxyz([0.94, 0.0, 1.84], [h, 0.0, 0.0, -h]);
//! assert!((yaw_from_rotation(&ego_from_lidar.rotation) + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
//!
//! let grid = BevGrid::new([-54.0, 54.0], [-54.0, 54.0], 0.6)?;
//! let cell = grid.cell_of(1.0, -2.0).expect("inside");
//! assert_eq!(grid.cell_of(grid.center_of(cell)[0], grid.center_of(cell)[1]), Some(cell));
//!
//! let car = Box3d::new(Point3::new(10.0, 5.0, 0.8), [1.9, 4.6, 1.7], 0.3);
//! assert!((bev_iou(&car, &car) - 1.0).abs() < 1e-6);
//!
//! // Augment a point inside the car and the car itself: the point stays inside.
//! let aug = BevAugmentation { rotation_rad: 0.5, scale: 1.05, flip_x: true, flip_y: false, translation_m: [0.3, 0.0, 0.0] };
//! let mut point = [10.5f32, 5.2, 0.9, 0.4, 0.0]; // x, y, z, intensity, time lag
//! aug.apply_to_points(&mut point, 5)?;
//! assert!(aug.apply_to_box(&car).contains(&Point3::new(point[0], point[1], point[2])));
//! # Ok::<(), calico_geometry::Error>(())
//! ```
//!
//! # Invariants
//!
//! - `BevGrid::cell_of(center_of(c)) == Some(c)` for every cell; cells are half-open.
//! - `bev_iou(a, a) == 1` (to 1e-6), touching boxes give 0, and IoU is unchanged by any [`BevAugmentation`].
//! - A point inside a box stays inside after the same augmentation is applied to both.
//! - `ImageAugmentation::matrix3()` maps original pixels to augmented ones; its inverse maps them back.
//!
//! # Sibling crates
//!
//! calico-data (nuScenes reader), calico-sim (synthetic nuScenes world), calico-cluster (semantic pooling),
//! calico-models (camera and LiDAR BEV encoders) and calico-contrast (pre-training losses) all build on these types.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]
#![deny(missing_docs)]

mod augment;
mod boxes;
pub mod camera;
mod error;
pub mod frames;
mod grid;
pub mod polygon;

pub use augment::{BevAugmentation, BevAugmentationConfig};
pub use boxes::{Box3d, bev_intersection_area, bev_iou, iou_3d};
pub use error::{Error, Result};
pub use grid::{BevGrid, BevGridSpec, CellIdx};
