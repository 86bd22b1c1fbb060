//! The road network of one location: a Manhattan grid of two-way roads, with an analytic ground classifier.
//!
//! Layout (global frame, metres, right-hand traffic): north-south roads at `x = xs[i]`, east-west roads at
//! `y = ys[j]`, each `2 * half_width_m` wide, with sidewalks of `sidewalk_m` on both sides. Around every
//! node (road crossing) each of the four arms carries a zebra crossing (`a` in `[hw + 0.25, hw + 0.25 + cw]`
//! from the node) and, on the incoming half, a stop line 0.75 m before it. Between crossings the arms carry
//! a double yellow centre line (the road divider), dashed white lane dividers and solid white edge lines.
//! Blocks between sidewalks hold buildings, trees and, with some probability, a car park.

use rand::Rng;

use crate::config::WorldConfig;

/// Distance from the node to the near edge of a zebra crossing, beyond the intersection square (m).
pub const CROSSING_GAP_M: f32 = 0.25;
/// Gap between the far edge of a crossing and its stop line (m).
pub const STOP_LINE_GAP_M: f32 = 0.75;
/// Depth of a stop line (m).
pub const STOP_LINE_DEPTH_M: f32 = 0.5;
/// Car-park bay width and depth, aisle width (m).
pub const BAY_W_M: f32 = 2.7;
/// Car-park bay depth (m).
pub const BAY_L_M: f32 = 5.5;
/// Car-park aisle width between the two rows of bays (m).
pub const AISLE_M: f32 = 6.0;

/// An axis-aligned rectangle in the global xy plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Lower-left corner.
    pub min: [f32; 2],
    /// Upper-right corner.
    pub max: [f32; 2],
}

impl Rect {
    /// Whether `(x, y)` lies inside (inclusive).
    pub fn contains(&self, x: f32, y: f32) -> bool {
        x >= self.min[0] && x <= self.max[0] && y >= self.min[1] && y <= self.max[1]
    }

    /// Corners counter-clockwise from the lower-left one.
    pub fn corners(&self) -> [[f32; 2]; 4] {
        [
            self.min,
            [self.max[0], self.min[1]],
            self.max,
            [self.min[0], self.max[1]],
        ]
    }

    /// Width along x and y.
    pub fn size(&self) -> [f32; 2] {
        [self.max[0] - self.min[0], self.max[1] - self.min[1]]
    }

    /// Centre point.
    pub fn center(&self) -> [f32; 2] {
        [
            0.5 * (self.min[0] + self.max[0]),
            0.5 * (self.min[1] + self.max[1]),
        ]
    }

    /// Shrinks by `d` on every side.
    pub fn inset(&self, d: f32) -> Rect {
        Rect {
            min: [self.min[0] + d, self.min[1] + d],
            max: [self.max[0] - d, self.max[1] - d],
        }
    }

    /// Distance from `(x, y)` to the rectangle (0 inside).
    pub fn distance(&self, x: f32, y: f32) -> f32 {
        let dx = (self.min[0] - x).max(x - self.max[0]).max(0.0);
        let dy = (self.min[1] - y).max(y - self.max[1]).max(0.0);
        dx.hypot(dy)
    }
}

/// A car park: two rows of bays along its long axis with an aisle between them.
#[derive(Debug, Clone, PartialEq)]
pub struct Carpark {
    /// Footprint.
    pub rect: Rect,
    /// Whether the rows run along global x (otherwise along y).
    pub rows_along_x: bool,
}

impl Carpark {
    /// Centre `(x, y)` and heading (rad) of every bay: vehicles park nose-in, perpendicular to the rows.
    pub fn bays(&self) -> Vec<([f32; 2], f32)> {
        let (along_lo, along_hi, across_lo) = if self.rows_along_x {
            (self.rect.min[0], self.rect.max[0], self.rect.min[1])
        } else {
            (self.rect.min[1], self.rect.max[1], self.rect.min[0])
        };
        let n = ((along_hi - along_lo - 1.0) / BAY_W_M).floor().max(0.0) as usize;
        let mut out = Vec::with_capacity(2 * n);
        for row in 0..2 {
            let across = across_lo
                + if row == 0 {
                    0.5 * BAY_L_M
                } else {
                    1.5 * BAY_L_M + AISLE_M
                };
            let heading_across = if row == 0 { -1.0f32 } else { 1.0 };
            for k in 0..n {
                let along = along_lo + 0.5 + (k as f32 + 0.5) * BAY_W_M;
                let (xy, yaw) = if self.rows_along_x {
                    ([along, across], heading_across * std::f32::consts::FRAC_PI_2)
                } else {
                    ([across, along], if row == 0 { std::f32::consts::PI } else { 0.0 })
                };
                out.push((xy, yaw));
            }
        }
        out
    }

    /// Depth of a car park across its rows (m).
    pub fn depth_m() -> f32 {
        2.0 * BAY_L_M + AISLE_M
    }
}

/// Ground surface classes, each with its own colour and LiDAR reflectivity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ground {
    /// Off-road grass and soil.
    Grass,
    /// Road asphalt.
    Asphalt,
    /// White road paint (lane lines, edge lines, crossings, stop lines, bays).
    WhitePaint,
    /// Yellow road paint (centre divider).
    YellowPaint,
    /// Sidewalk paving.
    Sidewalk,
    /// Car-park asphalt.
    CarparkAsphalt,
}

/// A road axis: roads along x (east-west, constant y) or along y.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    /// Road runs along global x, at `y = ys[j]`.
    AlongX,
    /// Road runs along global y, at `x = xs[i]`.
    AlongY,
}

/// The road network of one location.
#[derive(Debug, Clone)]
pub struct RoadGrid {
    /// Centre-line x of the north-south roads.
    pub xs: Vec<f32>,
    /// Centre-line y of the east-west roads.
    pub ys: Vec<f32>,
    /// World extent `[x_max, y_max]`; the world spans `[0, x_max] x [0, y_max]`.
    pub extent_m: [f32; 2],
    /// Half the carriageway width (m).
    pub half_width_m: f32,
    /// Lane width (m).
    pub lane_width_m: f32,
    /// Lanes each way.
    pub lanes: usize,
    /// Sidewalk width (m).
    pub sidewalk_m: f32,
    /// Zebra-crossing width (m).
    pub crossing_m: f32,
    /// Car parks.
    pub carparks: Vec<Carpark>,
}

impl RoadGrid {
    /// Builds the grid; car parks are drawn from `rng`.
    pub fn new(cfg: &WorldConfig, rng: &mut impl Rng) -> Self {
        let pitch = cfg.block_pitch_m;
        let xs: Vec<f32> = (0..=cfg.blocks_x).map(|i| pitch * (0.5 + i as f32)).collect();
        let ys: Vec<f32> = (0..=cfg.blocks_y).map(|j| pitch * (0.5 + j as f32)).collect();
        let extent_m = [
            pitch * (cfg.blocks_x as f32 + 1.0),
            pitch * (cfg.blocks_y as f32 + 1.0),
        ];
        let mut grid = RoadGrid {
            xs,
            ys,
            extent_m,
            half_width_m: cfg.lanes_per_direction as f32 * cfg.lane_width_m,
            lane_width_m: cfg.lane_width_m,
            lanes: cfg.lanes_per_direction,
            sidewalk_m: cfg.sidewalk_width_m,
            crossing_m: cfg.crossing_width_m,
            carparks: Vec::new(),
        };
        for cell in grid.interior_cells() {
            if rng.random::<f32>() < cfg.carpark_probability {
                grid.carparks.push(carpark_in(&cell, rng));
            }
        }
        grid
    }

    /// Distance from a road centre line to the outer edge of its sidewalk.
    pub fn curb_to_block_m(&self) -> f32 {
        self.half_width_m + self.sidewalk_m
    }

    /// Block cells: the rectangles between sidewalks, including the boundary strips at the world edge.
    pub fn cells(&self) -> Vec<Rect> {
        let xi = intervals(&self.xs, self.extent_m[0], self.curb_to_block_m());
        let yi = intervals(&self.ys, self.extent_m[1], self.curb_to_block_m());
        let mut out = Vec::with_capacity(xi.len() * yi.len());
        for &(x0, x1) in &xi {
            for &(y0, y1) in &yi {
                out.push(Rect {
                    min: [x0, y0],
                    max: [x1, y1],
                });
            }
        }
        out
    }

    /// Cells surrounded by roads on all four sides.
    pub fn interior_cells(&self) -> Vec<Rect> {
        let e = self.extent_m;
        self.cells()
            .into_iter()
            .filter(|c| c.min[0] > 0.0 && c.min[1] > 0.0 && c.max[0] < e[0] && c.max[1] < e[1])
            .collect()
    }

    /// Index and signed offset of the nearest road line in `lines`.
    fn nearest(lines: &[f32], v: f32) -> (usize, f32) {
        let mut best = (0, f32::INFINITY);
        for (i, &l) in lines.iter().enumerate() {
            if (v - l).abs() < best.1.abs() {
                best = (i, v - l);
            }
        }
        best
    }

    /// Signed offset of `x` from the nearest north-south road centre line.
    pub fn offset_from_x_road(&self, x: f32) -> (usize, f32) {
        Self::nearest(&self.xs, x)
    }

    /// Signed offset of `y` from the nearest east-west road centre line.
    pub fn offset_from_y_road(&self, y: f32) -> (usize, f32) {
        Self::nearest(&self.ys, y)
    }

    /// Whether `(x, y)` lies on the carriageway (roads and intersections, not car parks).
    pub fn on_road(&self, x: f32, y: f32) -> bool {
        let (_, dx) = self.offset_from_x_road(x);
        let (_, dy) = self.offset_from_y_road(y);
        dx.abs() <= self.half_width_m || dy.abs() <= self.half_width_m
    }

    /// The ground surface at a global point.
    pub fn ground_at(&self, x: f32, y: f32) -> Ground {
        if x < 0.0 || y < 0.0 || x > self.extent_m[0] || y > self.extent_m[1] {
            return Ground::Grass;
        }
        let hw = self.half_width_m;
        let (_, dx) = self.offset_from_x_road(x);
        let (_, dy) = self.offset_from_y_road(y);
        let on_v = dx.abs() <= hw;
        let on_h = dy.abs() <= hw;
        if on_v && on_h {
            return Ground::Asphalt;
        }
        if on_h {
            return self.arm_surface(dx.abs(), dy, dx * dy > 0.0, x);
        }
        if on_v {
            return self.arm_surface(dy.abs(), dx, dx * dy < 0.0, y);
        }
        let sw = self.curb_to_block_m();
        if dx.abs() <= sw || dy.abs() <= sw {
            return Ground::Sidewalk;
        }
        for cp in &self.carparks {
            if cp.rect.contains(x, y) {
                return carpark_surface(cp, x, y);
            }
        }
        Ground::Grass
    }

    /// Paint on a road arm: `a` = distance from the node along the road, `c` = signed offset across it,
    /// `incoming` = this half of the road drives towards the node, `g` = global coordinate along the road.
    fn arm_surface(&self, a: f32, c: f32, incoming: bool, g: f32) -> Ground {
        let hw = self.half_width_m;
        let c0 = hw + CROSSING_GAP_M;
        let c1 = c0 + self.crossing_m;
        if (c0..=c1).contains(&a) {
            let stripe = ((c + hw) / 0.6).floor() as i64;
            return if stripe.rem_euclid(2) == 0 && c.abs() < hw - 0.3 {
                Ground::WhitePaint
            } else {
                Ground::Asphalt
            };
        }
        let s0 = c1 + STOP_LINE_GAP_M;
        if incoming && (s0..=s0 + STOP_LINE_DEPTH_M).contains(&a) && c.abs() < hw - 0.2 {
            return Ground::WhitePaint;
        }
        if a > c1 {
            let ac = c.abs();
            if (0.08..=0.2).contains(&ac) {
                return Ground::YellowPaint;
            }
            if (hw - 0.35..=hw - 0.2).contains(&ac) {
                return Ground::WhitePaint;
            }
            for k in 1..self.lanes {
                if (ac - k as f32 * self.lane_width_m).abs() < 0.075 && g.rem_euclid(9.0) < 3.0 {
                    return Ground::WhitePaint;
                }
            }
        }
        Ground::Asphalt
    }

    /// Centre of a lane: a point on the lane centre line through the along-road coordinate `along`, and the
    /// unit driving direction. `dir` is +1 or -1 along the axis; lane 0 is next to the centre line.
    pub fn lane_point(
        &self,
        axis: Axis,
        road: usize,
        dir: f32,
        lane: usize,
        along: f32,
    ) -> ([f32; 2], [f32; 2]) {
        let off = (lane as f32 + 0.5) * self.lane_width_m;
        match axis {
            // Driving +x, the right-hand side is -y.
            Axis::AlongX => ([along, self.ys[road] - dir * off], [dir, 0.0]),
            Axis::AlongY => ([self.xs[road] + dir * off, along], [0.0, dir]),
        }
    }

    /// Global position of node `(i, j)`.
    pub fn node(&self, i: usize, j: usize) -> [f32; 2] {
        [self.xs[i], self.ys[j]]
    }

    /// Distance from `a` (along-road offset from a node) where the road divider and lane lines start.
    pub fn markings_start_m(&self) -> f32 {
        self.half_width_m + CROSSING_GAP_M + self.crossing_m
    }
}

/// Intervals between sidewalks along one axis, including the two boundary strips.
fn intervals(lines: &[f32], extent: f32, curb_to_block: f32) -> Vec<(f32, f32)> {
    let mut out = Vec::with_capacity(lines.len() + 1);
    let mut lo = 0.0;
    for &l in lines {
        out.push((lo, l - curb_to_block));
        lo = l + curb_to_block;
    }
    out.push((lo, extent));
    out
}

fn carpark_in(cell: &Rect, rng: &mut impl Rng) -> Carpark {
    let inner = cell.inset(4.5);
    let [sx, sy] = inner.size();
    let rows_along_x = sx >= sy;
    let depth = Carpark::depth_m();
    let (long, short) = if rows_along_x { (sx, sy) } else { (sy, sx) };
    let len = (long * rng.random_range(0.5f32..0.9))
        .max(3.0 * BAY_W_M + 1.0)
        .min(long);
    let start = rng.random_range(0.0..=(long - len).max(0.0));
    // The car park hugs one side of the block (the low or high side, at random).
    let at_low = rng.random::<bool>() || short < depth;
    let across0 = if at_low { 0.0 } else { short - depth };
    let rect = if rows_along_x {
        Rect {
            min: [inner.min[0] + start, inner.min[1] + across0],
            max: [
                inner.min[0] + start + len,
                inner.min[1] + across0 + depth.min(short),
            ],
        }
    } else {
        Rect {
            min: [inner.min[0] + across0, inner.min[1] + start],
            max: [
                inner.min[0] + across0 + depth.min(short),
                inner.min[1] + start + len,
            ],
        }
    };
    Carpark { rect, rows_along_x }
}

fn carpark_surface(cp: &Carpark, x: f32, y: f32) -> Ground {
    let (along, across) = if cp.rows_along_x {
        (x - cp.rect.min[0], y - cp.rect.min[1])
    } else {
        (y - cp.rect.min[1], x - cp.rect.min[0])
    };
    let in_row = across <= BAY_L_M || across >= BAY_L_M + AISLE_M;
    let m = (along - 0.5).rem_euclid(BAY_W_M);
    if in_row && !(0.06..=BAY_W_M - 0.06).contains(&m) {
        return Ground::WhitePaint;
    }
    Ground::CarparkAsphalt
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use rand::SeedableRng;

    fn grid() -> RoadGrid {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        RoadGrid::new(&SimConfig::tiny().world, &mut rng)
    }

    #[test]
    fn ground_classes_follow_the_layout() {
        let g = grid();
        let [x0, y0] = g.node(1, 1);
        let hw = g.half_width_m;
        assert_eq!(g.ground_at(x0, y0), Ground::Asphalt, "intersection centre");
        // Road divider on an east-west arm well past the crossing.
        assert_eq!(g.ground_at(x0 + 20.0, y0 + 0.15), Ground::YellowPaint);
        assert_eq!(g.ground_at(x0 + 20.0, y0 - 1.5), Ground::Asphalt);
        assert_eq!(g.ground_at(x0 + 20.0, y0 - hw - 1.0), Ground::Sidewalk);
        assert_ne!(
            g.ground_at(x0 + 20.0, y0 - hw - g.sidewalk_m - 1.0),
            Ground::Sidewalk
        );
        assert_eq!(g.ground_at(-1.0, 5.0), Ground::Grass);
        // The crossing has white stripes and asphalt gaps.
        let a = hw + CROSSING_GAP_M + 0.5 * g.crossing_m;
        let kinds: Vec<Ground> = (0..20)
            .map(|k| g.ground_at(x0 + a, y0 - hw + 0.1 * k as f32 + 0.35))
            .collect();
        assert!(kinds.contains(&Ground::WhitePaint) && kinds.contains(&Ground::Asphalt));
        assert!(g.on_road(x0 + 30.0, y0) && !g.on_road(x0 + 30.0, y0 + hw + 0.5));
    }

    #[test]
    fn stop_lines_only_on_incoming_halves() {
        let g = grid();
        let [x0, y0] = g.node(1, 1);
        let a = g.markings_start_m() + STOP_LINE_GAP_M + 0.25;
        // West arm, south half drives +x towards the node: incoming.
        assert_eq!(g.ground_at(x0 - a, y0 - 1.0), Ground::WhitePaint);
        assert_eq!(g.ground_at(x0 - a, y0 + 1.0), Ground::Asphalt);
        // North arm, west half drives -y towards the node: incoming.
        assert_eq!(g.ground_at(x0 - 1.0, y0 + a), Ground::WhitePaint);
        assert_eq!(g.ground_at(x0 + 1.0, y0 + a), Ground::Asphalt);
    }

    #[test]
    fn cells_are_between_sidewalks_and_bays_fit_their_carpark() {
        let g = grid();
        let cells = g.cells();
        assert_eq!(cells.len(), (g.xs.len() + 1) * (g.ys.len() + 1));
        assert_eq!(g.interior_cells().len(), (g.xs.len() - 1) * (g.ys.len() - 1));
        for c in &cells {
            let [cx, cy] = c.center();
            assert_ne!(g.ground_at(cx, cy), Ground::Sidewalk);
            assert!(!g.on_road(cx, cy));
        }
        for cp in &g.carparks {
            for (xy, _) in cp.bays() {
                assert!(cp.rect.contains(xy[0], xy[1]));
            }
        }
    }
}
