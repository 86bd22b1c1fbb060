//! Rotated BEV and 3-D IoU against closed forms and a brute-force grid estimate.

use calico_geometry::{Box3d, bev_intersection_area, bev_iou, iou_3d};
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::{FRAC_PI_2, FRAC_PI_4, PI};

fn bx(x: f32, y: f32, z: f32, wlh: [f32; 3], yaw: f32) -> Box3d {
    Box3d::new(Point3::new(x, y, z), wlh, yaw)
}

/// Intersection area of two footprints estimated by counting the centres of an `n x n` grid of sample cells over
/// the bounding square of both boxes.
fn grid_intersection_area(a: &Box3d, b: &Box3d, n: usize) -> f64 {
    let ra = 0.5 * a.size_wlh_m[0].hypot(a.size_wlh_m[1]);
    let rb = 0.5 * b.size_wlh_m[0].hypot(b.size_wlh_m[1]);
    let x0 = (a.center.x - ra).min(b.center.x - rb);
    let x1 = (a.center.x + ra).max(b.center.x + rb);
    let y0 = (a.center.y - ra).min(b.center.y - rb);
    let y1 = (a.center.y + ra).max(b.center.y + rb);
    let (dx, dy) = ((x1 - x0) / n as f32, (y1 - y0) / n as f32);
    let mut hits = 0usize;
    for i in 0..n {
        for j in 0..n {
            let x = x0 + (i as f32 + 0.5) * dx;
            let y = y0 + (j as f32 + 0.5) * dy;
            if a.contains(&Point3::new(x, y, a.center.z)) && b.contains(&Point3::new(x, y, b.center.z)) {
                hits += 1;
            }
        }
    }
    hits as f64 * dx as f64 * dy as f64
}

#[test]
fn identical_boxes_give_exactly_one() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..2000 {
        let a = bx(
            rng.random_range(-60.0..60.0),
            rng.random_range(-60.0..60.0),
            rng.random_range(-3.0..3.0),
            [
                rng.random_range(0.2..4.0),
                rng.random_range(0.2..15.0),
                rng.random_range(0.5..4.0),
            ],
            rng.random_range(-PI..PI),
        );
        assert!((bev_iou(&a, &a) - 1.0).abs() < 1e-6, "{a:?}");
        assert!((iou_3d(&a, &a) - 1.0).abs() < 1e-6, "{a:?}");
    }
}

#[test]
fn touching_boxes_give_zero() {
    let unit = [1.0, 2.0, 1.5];
    let a = bx(0.0, 0.0, 0.0, unit, 0.0);
    // Side by side along the width, end to end along the length, stacked, corner to corner.
    for b in [
        bx(0.0, 1.0, 0.0, unit, 0.0),
        bx(2.0, 0.0, 0.0, unit, 0.0),
        bx(2.0, 1.0, 0.0, unit, 0.0),
    ] {
        assert_eq!(bev_iou(&a, &b), 0.0, "{b:?}");
        assert_eq!(iou_3d(&a, &b), 0.0, "{b:?}");
    }
    assert_eq!(iou_3d(&a, &bx(0.0, 0.0, 1.5, unit, 0.0)), 0.0);
    // Rotated boxes touching along a shared edge (up to f32 rounding of the centres).
    let yaw = 0.6f32;
    let r = bx(3.0, -2.0, 0.0, unit, yaw);
    let across = bx(3.0 - yaw.sin(), -2.0 + yaw.cos(), 0.0, unit, yaw);
    assert!(bev_iou(&r, &across) < 1e-6);
    // A box rotated by 45 degrees whose corner touches the edge of another.
    let diamond = bx(
        0.5 + 0.5f32.hypot(0.5) + 1.0,
        0.0,
        0.0,
        [1.0, 1.0, 1.0],
        FRAC_PI_4,
    );
    assert!(bev_iou(&bx(0.0, 0.0, 0.0, [1.0, 2.0, 1.0], 0.0), &diamond) < 1e-6);
}

#[test]
fn nested_boxes_give_volume_ratio() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..500 {
        let outer = bx(
            rng.random_range(-30.0..30.0),
            rng.random_range(-30.0..30.0),
            0.0,
            [3.0, 6.0, 2.0],
            rng.random_range(-PI..PI),
        );
        // An inner box inside the inscribed circle of the outer footprint (radius 1.5) and within its height.
        let (w, l, h) = (
            rng.random_range(0.1..1.2),
            rng.random_range(0.1..1.2),
            rng.random_range(0.1..1.0),
        );
        let r_inner = 0.5 * f32::hypot(w, l);
        let max_off = 1.5 - r_inner;
        let (ox, oy) = (
            rng.random_range(-1.0..1.0) * max_off * 0.7,
            rng.random_range(-1.0..1.0) * max_off * 0.7,
        );
        let inner = bx(
            outer.center.x + ox,
            outer.center.y + oy,
            rng.random_range(-0.4..0.4) * (1.0 - h),
            [w, l, h],
            rng.random_range(-PI..PI),
        );
        let area_ratio = (w * l) as f64 / 18.0;
        let vol_ratio = (w * l * h) as f64 / 36.0;
        assert!(
            (bev_iou(&outer, &inner) as f64 - area_ratio).abs() < 1e-5,
            "{inner:?}"
        );
        assert!(
            (iou_3d(&inner, &outer) as f64 - vol_ratio).abs() < 1e-5,
            "{inner:?}"
        );
    }
}

#[test]
fn rotated_45_degree_cases_match_closed_form() {
    // Square vs the same square at 45 degrees: a regular octagon of area 2 (sqrt 2 - 1) s^2.
    for s in [0.5f32, 1.0, 4.0] {
        let a = bx(7.0, -3.0, 0.0, [s, s, 1.0], 0.3);
        let b = bx(7.0, -3.0, 0.0, [s, s, 1.0], 0.3 + FRAC_PI_4);
        let octagon = 2.0 * (2.0f64.sqrt() - 1.0) * (s as f64).powi(2);
        assert!((bev_intersection_area(&a, &b) - octagon).abs() < 1e-5 * (s as f64).powi(2));
    }
    // A 1 x 4 bar and a copy turned by 90 degrees about the same centre: a 1 x 1 cross centre.
    let bar = bx(0.0, 0.0, 0.0, [1.0, 4.0, 1.0], 0.0);
    let cross = bx(0.0, 0.0, 0.0, [1.0, 4.0, 1.0], FRAC_PI_2);
    assert!((bev_iou(&bar, &cross) - 1.0 / 7.0).abs() < 1e-6);
}

#[test]
fn random_rotated_pairs_match_grid_estimate() {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let n = 400;
    let mut checked = 0;
    for k in 0..150 {
        let a = bx(
            0.0,
            0.0,
            0.0,
            [rng.random_range(0.5..3.0), rng.random_range(0.5..6.0), 1.0],
            rng.random_range(-PI..PI),
        );
        // Every third pair is turned by exactly 45 degrees against the first.
        let yaw_b = if k % 3 == 0 {
            a.yaw_rad + FRAC_PI_4
        } else {
            rng.random_range(-PI..PI)
        };
        let b = bx(
            rng.random_range(-2.0..2.0),
            rng.random_range(-2.0..2.0),
            0.0,
            [rng.random_range(0.5..3.0), rng.random_range(0.5..6.0), 1.0],
            yaw_b,
        );
        let exact = bev_intersection_area(&a, &b);
        let estimate = grid_intersection_area(&a, &b, n);
        // The grid error scales with the perimeter of the intersection times the sample cell size; on these seeds
        // it stays below 0.02 of perimeter(a) x cell diagonal, so 0.05 leaves a margin while a wrong polygon
        // (for example an axis-aligned footprint) fails by far.
        let side = (a.size_wlh_m[1].max(b.size_wlh_m[1]) + 2.0 * 2.0f32.sqrt() * 2.0) as f64;
        let cell_diag = 2.0f64.sqrt() * side / n as f64;
        let perimeter = 2.0 * (a.size_wlh_m[0] + a.size_wlh_m[1]) as f64;
        assert!(
            (exact - estimate).abs() <= 0.05 * perimeter * cell_diag,
            "pair {k}: exact {exact} grid {estimate}"
        );
        if exact > 0.0 {
            checked += 1;
        }
    }
    assert!(checked > 60, "too few overlapping pairs: {checked}");
}
