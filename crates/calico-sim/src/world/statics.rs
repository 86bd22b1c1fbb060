//! Semantic-less scenery of a location: buildings, walls, street trees, street lights and bushes.
//!
//! These are never annotated. They stay off the carriageway, the sidewalk walking lines and the car parks,
//! so annotated objects never share space with them.

use parry3d::math::{Pose, Rot3, Vec3};
use parry3d::shape::SharedShape;
use rand::Rng;

use crate::config::WorldConfig;
use crate::material::{Material, Pattern};
use crate::objects::Part;
use crate::world::layout::{CROSSING_GAP_M, Rect, RoadGrid};

const FACADES: [[f32; 3]; 6] = [
    [0.7, 0.68, 0.62],
    [0.55, 0.45, 0.4],
    [0.8, 0.8, 0.78],
    [0.45, 0.47, 0.5],
    [0.62, 0.55, 0.45],
    [0.35, 0.33, 0.32],
];

fn boxed(c: [f32; 3], half: [f32; 3], m: Material) -> Part {
    Part {
        pose: Pose::from_translation(Vec3::from(c)),
        shape: SharedShape::cuboid(half[0], half[1], half[2]),
        material: m,
    }
}

fn vertical_cylinder(c: [f32; 3], r: f32, half_h: f32, m: Material) -> Part {
    // parry cylinders are y-aligned; a +90 deg turn about x puts the axis on z.
    Part {
        pose: Pose::from_parts(Vec3::from(c), Rot3::from_rotation_x(std::f32::consts::FRAC_PI_2)),
        shape: SharedShape::cylinder(half_h, r),
        material: m,
    }
}

/// All static scenery parts of a location, in the global frame.
pub fn build_statics(grid: &RoadGrid, cfg: &WorldConfig, rng: &mut impl Rng) -> Vec<Part> {
    let mut parts = Vec::new();
    for cell in grid.cells() {
        buildings_in(grid, cfg, &cell, rng, &mut parts);
        trees_along(grid, cfg, &cell, rng, &mut parts);
    }
    poles(grid, cfg, rng, &mut parts);
    for cp in &grid.carparks {
        let r = cp.rect;
        let wall = Material::plain([0.6, 0.58, 0.55], 0.15);
        let h = rng.random_range(0.8f32..1.3);
        if cp.rows_along_x {
            for x in [r.min[0] - 0.3, r.max[0] + 0.3] {
                parts.push(boxed(
                    [x, r.center()[1], 0.5 * h],
                    [0.12, 0.5 * r.size()[1], 0.5 * h],
                    wall,
                ));
            }
        } else {
            for y in [r.min[1] - 0.3, r.max[1] + 0.3] {
                parts.push(boxed(
                    [r.center()[0], y, 0.5 * h],
                    [0.5 * r.size()[0], 0.12, 0.5 * h],
                    wall,
                ));
            }
        }
    }
    parts
}

fn buildings_in(grid: &RoadGrid, cfg: &WorldConfig, cell: &Rect, rng: &mut impl Rng, parts: &mut Vec<Part>) {
    let area = cell.inset(4.0);
    let [sx, sy] = area.size();
    if sx < 6.0 || sy < 6.0 {
        return;
    }
    let nx = (sx / 22.0).round().max(1.0) as usize;
    let ny = (sy / 22.0).round().max(1.0) as usize;
    let (lx, ly) = (sx / nx as f32, sy / ny as f32);
    for i in 0..nx {
        for j in 0..ny {
            let lot = Rect {
                min: [area.min[0] + i as f32 * lx, area.min[1] + j as f32 * ly],
                max: [
                    area.min[0] + (i + 1) as f32 * lx,
                    area.min[1] + (j + 1) as f32 * ly,
                ],
            };
            if grid.carparks.iter().any(|cp| overlaps(&cp.rect, &lot, 2.5)) {
                continue;
            }
            let roll: f32 = rng.random();
            let fp = lot.inset(rng.random_range(0.8f32..2.5));
            let [fx, fy] = fp.size();
            let c = fp.center();
            if roll < 0.78 && fx > 3.0 && fy > 3.0 {
                let [h0, h1] = cfg.building_height_m;
                let h = rng.random_range(h0..=h1);
                let facade = Material::plain(FACADES[rng.random_range(0..FACADES.len())], 0.2).with(
                    Pattern::Windows {
                        cell_m: rng.random_range(2.8f32..3.6),
                    },
                );
                parts.push(boxed(
                    [c[0], c[1], 0.5 * h],
                    [0.5 * fx, 0.5 * fy, 0.5 * h],
                    facade,
                ));
            } else if roll < 0.9 {
                // A garden wall along the lot front and a few bushes.
                let wall = Material::plain([0.5, 0.42, 0.38], 0.15);
                parts.push(boxed([c[0], fp.min[1], 0.6], [0.5 * fx, 0.15, 0.6], wall));
                bushes(&fp, rng, parts);
            } else {
                bushes(&fp, rng, parts);
            }
        }
    }
}

fn bushes(area: &Rect, rng: &mut impl Rng, parts: &mut Vec<Part>) {
    let leaf = Material::plain([0.16, 0.3, 0.1], 0.15).with(Pattern::Speckle { amount: 0.3 });
    for _ in 0..rng.random_range(2..6) {
        let r = rng.random_range(0.5f32..1.3);
        if area.size()[0] < 2.0 * r + 0.2 || area.size()[1] < 2.0 * r + 0.2 {
            continue;
        }
        let x = rng.random_range(area.min[0] + r..=area.max[0] - r);
        let y = rng.random_range(area.min[1] + r..=area.max[1] - r);
        parts.push(Part {
            pose: Pose::from_translation(Vec3::new(x, y, 0.7 * r)),
            shape: SharedShape::ball(r),
            material: leaf,
        });
    }
}

fn overlaps(a: &Rect, b: &Rect, margin: f32) -> bool {
    a.min[0] - margin < b.max[0]
        && b.min[0] < a.max[0] + margin
        && a.min[1] - margin < b.max[1]
        && b.min[1] < a.max[1] + margin
}

fn tree(x: f32, y: f32, rng: &mut impl Rng, parts: &mut Vec<Part>) {
    let trunk_h = rng.random_range(2.2f32..3.5);
    let crown = rng.random_range(1.2f32..2.0);
    let bark = Material::plain([0.3, 0.22, 0.15], 0.2).with(Pattern::Speckle { amount: 0.2 });
    let leaf = Material::plain([0.13, 0.33, 0.1], 0.18).with(Pattern::Speckle { amount: 0.35 });
    parts.push(vertical_cylinder(
        [x, y, 0.5 * trunk_h],
        rng.random_range(0.12f32..0.22),
        0.5 * trunk_h,
        bark,
    ));
    parts.push(Part {
        pose: Pose::from_translation(Vec3::new(x, y, trunk_h + 0.8 * crown)),
        shape: SharedShape::ball(crown),
        material: leaf,
    });
}

/// Street trees on the verge 1.2 m inside every block edge that faces a road.
fn trees_along(grid: &RoadGrid, cfg: &WorldConfig, cell: &Rect, rng: &mut impl Rng, parts: &mut Vec<Part>) {
    let e = grid.extent_m;
    let sides = [
        (cell.min[1] > 0.0, true, cell.min[1] + 1.2),
        (cell.max[1] < e[1], true, cell.max[1] - 1.2),
        (cell.min[0] > 0.0, false, cell.min[0] + 1.2),
        (cell.max[0] < e[0], false, cell.max[0] - 1.2),
    ];
    for (faces_road, along_x, fixed) in sides {
        if !faces_road {
            continue;
        }
        let (lo, hi) = if along_x {
            (cell.min[0], cell.max[0])
        } else {
            (cell.min[1], cell.max[1])
        };
        let mut t = lo + 3.0 + rng.random_range(0.0..cfg.tree_spacing_m);
        while t < hi - 3.0 {
            let (x, y) = if along_x { (t, fixed) } else { (fixed, t) };
            let near_carpark = grid.carparks.iter().any(|cp| cp.rect.distance(x, y) < 3.0);
            if !near_carpark && rng.random::<f32>() < 0.85 {
                tree(x, y, rng, parts);
            }
            t += cfg.tree_spacing_m * rng.random_range(0.7f32..1.3);
        }
    }
}

/// Street lights on the sidewalk 0.4 m from the curb, away from the crossings.
fn poles(grid: &RoadGrid, cfg: &WorldConfig, rng: &mut impl Rng, parts: &mut Vec<Part>) {
    let hw = grid.half_width_m;
    let off = hw + 0.4;
    let keep_clear = hw + CROSSING_GAP_M + grid.crossing_m + 2.0;
    let steel = Material::plain([0.45, 0.47, 0.5], 0.35);
    let mut emit = |x: f32, y: f32, arm_dir: [f32; 2], rng: &mut dyn rand::RngCore| {
        let h = 6.5 + 1.5 * (rng.next_u32() as f32 / u32::MAX as f32);
        parts.push(vertical_cylinder([x, y, 0.5 * h], 0.12, 0.5 * h, steel));
        let half = [0.8 * arm_dir[0].abs() + 0.05, 0.8 * arm_dir[1].abs() + 0.05, 0.08];
        parts.push(boxed(
            [x + 0.8 * arm_dir[0], y + 0.8 * arm_dir[1], h - 0.1],
            half,
            steel,
        ));
    };
    for (&yr, side) in grid.ys.iter().flat_map(|y| [(y, -1.0f32), (y, 1.0)]) {
        let mut x = rng.random_range(0.0..cfg.pole_spacing_m);
        while x < grid.extent_m[0] {
            let (_, dx) = grid.offset_from_x_road(x);
            if dx.abs() > keep_clear {
                emit(x, yr + side * off, [0.0, -side], rng);
            }
            x += cfg.pole_spacing_m;
        }
    }
    for (&xr, side) in grid.xs.iter().flat_map(|x| [(x, -1.0f32), (x, 1.0)]) {
        let mut y = rng.random_range(0.0..cfg.pole_spacing_m);
        while y < grid.extent_m[1] {
            let (_, dy) = grid.offset_from_y_road(y);
            if dy.abs() > keep_clear {
                emit(xr + side * off, y, [-side, 0.0], rng);
            }
            y += cfg.pole_spacing_m;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use rand::SeedableRng;

    #[test]
    fn scenery_stays_off_roads_and_carparks() {
        let cfg = SimConfig::tiny().world;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let grid = RoadGrid::new(&cfg, &mut rng);
        let parts = build_statics(&grid, &cfg, &mut rng);
        assert!(parts.len() > 50, "{}", parts.len());
        for p in &parts {
            let aabb = p.shape.compute_aabb(&p.pose);
            let c = aabb.center();
            // Lamp arms overhang the road by design; everything else stays off the carriageway.
            if aabb.mins.z > 5.0 {
                continue;
            }
            assert!(!grid.on_road(c.x, c.y), "part at {c:?} on the road");
            for cp in &grid.carparks {
                assert!(!cp.rect.contains(c.x, c.y), "part at {c:?} inside a car park");
            }
        }
    }
}
