//! Spawning a scene: the ego route through the grid, then road users and street furniture around it.
//!
//! Every candidate (or group, such as a truck with its trailer or a work zone) is accepted only if its
//! footprint stays clear of the ego and of all accepted objects over the whole scene (see [`Occupancy`]).

use std::f32::consts::{FRAC_PI_2, PI};
use std::sync::Arc;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::occupancy::Occupancy;
use super::{Actor, Behaviour, Ego, Motion, SceneActors};
use crate::config::TrafficConfig;
use crate::objects::{ObjectKind, PedestrianKind, build};
use crate::path::{Path, bezier};
use crate::world::layout::{Axis, CROSSING_GAP_M, RoadGrid, STOP_LINE_DEPTH_M, STOP_LINE_GAP_M};

/// Half length of the straight paths of road users (m).
const STRAIGHT_HALF_M: f32 = 3000.0;

fn right_normal(d: [f32; 2]) -> [f32; 2] {
    [d[1], -d[0]]
}

fn add(a: [f32; 2], b: [f32; 2], k: f32) -> [f32; 2] {
    [a[0] + k * b[0], a[1] + k * b[1]]
}

fn axis_dir(axis: Axis, dir: f32) -> [f32; 2] {
    match axis {
        Axis::AlongX => [dir, 0.0],
        Axis::AlongY => [0.0, dir],
    }
}

fn axis_xy(axis: Axis, center: f32, along: f32, across: f32) -> [f32; 2] {
    match axis {
        Axis::AlongX => [along, center + across],
        Axis::AlongY => [center + across, along],
    }
}

/// Generates the ego and all actors of one scene of `duration_s` seconds; `None` if the grid admits no ego
/// route (it always does for a grid with at least two nodes along some axis).
pub fn spawn_scene(
    grid: &RoadGrid,
    cfg: &TrafficConfig,
    duration_s: f32,
    rng: &mut ChaCha8Rng,
) -> Option<SceneActors> {
    let ego = ego_route(grid, cfg, duration_s, rng)?;
    let occ = Occupancy::new(duration_s, 0.1, &ego);
    let mut sp = Spawner {
        grid,
        cfg,
        duration_s,
        ego: &ego,
        occ,
        actors: Vec::new(),
        rng,
    };
    sp.run();
    let actors = sp.actors;
    Some(SceneActors { ego, actors })
}

/// A random walk over the grid nodes, in one lane, with Bézier turns through the intersections.
fn ego_route(grid: &RoadGrid, cfg: &TrafficConfig, duration_s: f32, rng: &mut ChaCha8Rng) -> Option<Ego> {
    let speed = rng.random_range(cfg.ego_speed_mps[0]..=cfg.ego_speed_mps[1]);
    let (nx, ny) = (grid.xs.len() as i64, grid.ys.len() as i64);
    let exists = |c: (i64, i64)| c.0 >= 0 && c.1 >= 0 && c.0 < nx && c.1 < ny;
    let hw = grid.half_width_m;
    let lane_off = (rng.random_range(0..grid.lanes) as f32 + 0.5) * grid.lane_width_m;
    let node = |c: (i64, i64)| grid.node(c.0 as usize, c.1 as usize);
    let off = |d: [f32; 2]| {
        let n = right_normal(d);
        [n[0] * lane_off, n[1] * lane_off]
    };
    let mut cur = (rng.random_range(0..nx), rng.random_range(0..ny));
    let dirs = [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)];
    let valid: Vec<(i64, i64)> = dirs
        .iter()
        .copied()
        .filter(|d| exists((cur.0 + d.0, cur.1 + d.1)))
        .collect();
    if valid.is_empty() {
        return None;
    }
    let mut d = valid[rng.random_range(0..valid.len())];
    let df = |d: (i64, i64)| [d.0 as f32, d.1 as f32];
    let start_s =
        rng.random_range(0.0..0.5 * (grid.xs.get(1).map_or(40.0, |x1| x1 - grid.xs[0]) - 2.0 * hw).max(1.0));
    let need = start_s + speed * duration_s + 80.0;
    let mut pts = vec![add(add(node(cur), df(d), hw), off(df(d)), 1.0)];
    let mut length = 0.0f32;
    for _ in 0..256 {
        let next = (cur.0 + d.0, cur.1 + d.1);
        let entry = add(add(node(next), df(d), -hw), off(df(d)), 1.0);
        length += dist(*pts.last().unwrap_or(&entry), entry);
        pts.push(entry);
        let left = (-d.1, d.0);
        let right = (d.1, -d.0);
        let mut options: Vec<((i64, i64), f32)> = Vec::new();
        for (cand, w) in [(d, 2.0f32), (left, 1.0), (right, 1.0)] {
            if exists((next.0 + cand.0, next.1 + cand.1)) {
                options.push((cand, w));
            }
        }
        let total: f32 = options.iter().map(|o| o.1).sum();
        let mut roll = rng.random_range(0.0..total.max(1e-6));
        let mut d2 = options.first().map_or((-d.0, -d.1), |o| o.0);
        for (cand, w) in &options {
            if roll < *w {
                d2 = *cand;
                break;
            }
            roll -= w;
        }
        let exit = add(add(node(next), df(d2), hw), off(df(d2)), 1.0);
        if d2 == d {
            length += dist(entry, exit);
            pts.push(exit);
        } else {
            let control = add(add(node(next), off(df(d)), 1.0), off(df(d2)), 1.0);
            let arc = if d2 == (-d.0, -d.1) {
                vec![entry, exit]
            } else {
                bezier(entry, control, exit, 10)
            };
            for w in arc.windows(2) {
                length += dist(w[0], w[1]);
            }
            pts.extend(arc.into_iter().skip(1));
        }
        cur = next;
        d = d2;
        if length > need {
            break;
        }
    }
    let path = Path::new(&pts)?;
    Some(Ego {
        path: Arc::new(path),
        s0_m: start_s,
        speed_mps: speed,
    })
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

struct Spawner<'a> {
    grid: &'a RoadGrid,
    cfg: &'a TrafficConfig,
    duration_s: f32,
    ego: &'a Ego,
    occ: Occupancy,
    actors: Vec<Actor>,
    rng: &'a mut ChaCha8Rng,
}

impl Spawner<'_> {
    fn run(&mut self) {
        let c = self.cfg.clone();
        for _ in 0..c.work_zones {
            self.work_zone();
        }
        for _ in 0..c.bicycle_racks {
            self.rack();
        }
        for _ in 0..c.stopped_cars {
            self.stopped_car();
        }
        self.parked();
        for i in 0..c.loose_cones_barriers {
            self.loose(i % 2 == 0);
        }
        for _ in 0..c.parked_motorcycles {
            self.sidewalk_fixed(ObjectKind::Motorcycle { rider: false }, Behaviour::Parked, None);
        }
        for _ in 0..c.standing_pedestrians {
            let kind = self.pedestrian_kind();
            self.sidewalk_fixed(kind, Behaviour::Standing, Some(0.0));
        }
        for _ in 0..c.moving_cars {
            self.moving_vehicle(ObjectKind::Car, [5.0, 13.0]);
        }
        for _ in 0..c.moving_trucks {
            self.moving_vehicle(ObjectKind::Truck, [4.0, 10.0]);
        }
        for _ in 0..c.moving_buses {
            let kind = if self.rng.random::<f32>() < 0.2 {
                ObjectKind::BusBendy
            } else {
                ObjectKind::BusRigid
            };
            self.moving_vehicle(kind, [4.0, 9.0]);
        }
        for _ in 0..c.cyclists {
            self.moving_vehicle(ObjectKind::Bicycle { rider: true }, [3.0, 6.0]);
        }
        for _ in 0..c.motorcyclists {
            self.moving_vehicle(ObjectKind::Motorcycle { rider: true }, [5.0, 12.0]);
        }
        for _ in 0..c.walking_pedestrians {
            self.walker(false);
        }
        for _ in 0..c.crossing_pedestrians {
            self.walker(true);
        }
    }

    fn pedestrian_kind(&mut self) -> ObjectKind {
        let r: f32 = self.rng.random();
        ObjectKind::Pedestrian(if r < 0.84 {
            PedestrianKind::Adult
        } else if r < 0.95 {
            PedestrianKind::Child
        } else {
            PedestrianKind::PoliceOfficer
        })
    }

    fn insert(&mut self, group: Vec<Actor>) -> bool {
        let ok = self.occ.try_insert(&group);
        if ok {
            self.actors.extend(group);
        }
        ok
    }

    fn fixed(&mut self, kind: ObjectKind, xy: [f32; 2], yaw_rad: f32, behaviour: Behaviour) -> Actor {
        Actor {
            kind,
            model: build(kind, self.cfg.car_paint, self.rng),
            motion: Motion::Fixed { xy, yaw_rad },
            behaviour,
        }
    }

    /// A random point within the spawn radius of the ego at a random scene time.
    fn near_route_point(&mut self) -> [f32; 2] {
        let t = self.rng.random_range(0.0..=self.duration_s);
        let e = self.ego.state_at(t).xy;
        let r = self.cfg.spawn_radius_m * self.rng.random::<f32>().sqrt();
        let a = self.rng.random_range(0.0..2.0 * PI);
        [e[0] + r * a.cos(), e[1] + r * a.sin()]
    }

    /// The nearest road to `p`: axis, road index, along-road coordinate, and the along-distance to the nearest
    /// node.
    fn snap_road(&self, p: [f32; 2]) -> (Axis, usize, f32, f32) {
        let (i, dx) = self.grid.offset_from_x_road(p[0]);
        let (j, dy) = self.grid.offset_from_y_road(p[1]);
        if dy.abs() <= dx.abs() {
            (Axis::AlongX, j, p[0], dx.abs())
        } else {
            (Axis::AlongY, i, p[1], dy.abs())
        }
    }

    fn road_center(&self, axis: Axis, road: usize) -> f32 {
        match axis {
            Axis::AlongX => self.grid.ys[road],
            Axis::AlongY => self.grid.xs[road],
        }
    }

    fn heading(axis: Axis, dir: f32) -> f32 {
        match axis {
            Axis::AlongX => {
                if dir > 0.0 {
                    0.0
                } else {
                    PI
                }
            }
            Axis::AlongY => dir * FRAC_PI_2,
        }
    }

    fn moving_vehicle(&mut self, kind: ObjectKind, speed_range: [f32; 2]) {
        let p = self.near_route_point();
        let (axis, road, along, _) = self.snap_road(p);
        let dir = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let g = self.grid;
        let (lane, lateral) = match kind {
            ObjectKind::Bicycle { .. } => (g.lanes - 1, 0.5 * g.lane_width_m - 0.7),
            _ => (self.rng.random_range(0..g.lanes), 0.0),
        };
        let (pt, d) = g.lane_point(axis, road, dir, lane, along);
        let pt = add(pt, right_normal(d), lateral);
        let speed = self.rng.random_range(speed_range[0]..=speed_range[1]);
        let t_r = self.rng.random_range(0.0..=self.duration_s);
        let Some(path) = Path::straight(pt, d, STRAIGHT_HALF_M) else {
            return;
        };
        let path = Arc::new(path);
        let s0 = STRAIGHT_HALF_M - speed * t_r;
        let lead = Actor {
            kind,
            model: build(kind, self.cfg.car_paint, self.rng),
            motion: Motion::Along {
                path: path.clone(),
                s0_m: s0,
                speed_mps: speed,
            },
            behaviour: Behaviour::Driving,
        };
        let mut group = vec![lead];
        if kind == ObjectKind::Truck && self.rng.random::<f32>() < 0.5 {
            let trailer = build(ObjectKind::Trailer, self.cfg.car_paint, self.rng);
            let gap = 0.5 * group[0].model.box_wlh_m()[1] + 0.9 + 0.5 * trailer.box_wlh_m()[1];
            group.push(Actor {
                kind: ObjectKind::Trailer,
                model: trailer,
                motion: Motion::Along {
                    path,
                    s0_m: s0 - gap,
                    speed_mps: speed,
                },
                behaviour: Behaviour::Driving,
            });
        }
        self.insert(group);
    }

    fn walker(&mut self, crossing: bool) {
        let g = self.grid;
        let hw = g.half_width_m;
        let line_off = hw + CROSSING_GAP_M + 0.5 * g.crossing_m + self.rng.random_range(-0.25f32..0.25);
        let p = self.near_route_point();
        let (axis, road, along, _) = self.snap_road(p);
        let side = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let (pt, walk_axis) = if crossing {
            // On a zebra crossing of the snapped road next to its nearest node; walk across the road.
            let nodes = match axis {
                Axis::AlongX => &g.xs,
                Axis::AlongY => &g.ys,
            };
            let (k, _) = match axis {
                Axis::AlongX => g.offset_from_x_road(along),
                Axis::AlongY => g.offset_from_y_road(along),
            };
            let a = nodes[k] + side * line_off;
            let across = self.rng.random_range(-hw..=hw);
            let other = match axis {
                Axis::AlongX => Axis::AlongY,
                Axis::AlongY => Axis::AlongX,
            };
            (axis_xy(axis, self.road_center(axis, road), a, across), other)
        } else {
            (
                axis_xy(axis, self.road_center(axis, road), along, side * line_off),
                axis,
            )
        };
        let dir = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let d = axis_dir(walk_axis, dir);
        let speed = self.rng.random_range(0.9f32..1.7);
        let t_r = self.rng.random_range(0.0..=self.duration_s);
        let Some(path) = Path::straight(pt, d, STRAIGHT_HALF_M) else {
            return;
        };
        let kind = self.pedestrian_kind();
        let actor = Actor {
            kind,
            model: build(kind, self.cfg.car_paint, self.rng),
            motion: Motion::Along {
                path: Arc::new(path),
                s0_m: STRAIGHT_HALF_M - speed * t_r,
                speed_mps: speed,
            },
            behaviour: Behaviour::Walking,
        };
        self.insert(vec![actor]);
    }

    /// A stationary object on a sidewalk: `offset_frac` picks the lateral spot (0 = near the curb side of the
    /// walking line, `None` = outer edge of the sidewalk, parallel to the road).
    fn sidewalk_fixed(&mut self, kind: ObjectKind, behaviour: Behaviour, offset_frac: Option<f32>) {
        let g = self.grid;
        let p = self.near_route_point();
        let (axis, road, along, node_dist) = self.snap_road(p);
        if node_dist < g.curb_to_block_m() + 2.0 {
            return;
        }
        let side = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let (off, yaw) = match offset_frac {
            Some(_) => (
                self.rng
                    .random_range(g.half_width_m + 1.0..=g.curb_to_block_m() - 0.5),
                self.rng.random_range(-PI..PI),
            ),
            None => (g.curb_to_block_m() - 0.75, Self::heading(axis, side)),
        };
        let xy = axis_xy(axis, self.road_center(axis, road), along, side * off);
        let a = self.fixed(kind, xy, yaw, behaviour);
        self.insert(vec![a]);
    }

    fn loose(&mut self, cone: bool) {
        let g = self.grid;
        let p = self.near_route_point();
        let (axis, road, along, node_dist) = self.snap_road(p);
        if node_dist < g.curb_to_block_m() + 2.0 {
            return;
        }
        let side = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let xy = axis_xy(
            axis,
            self.road_center(axis, road),
            along,
            side * (g.half_width_m + 1.0),
        );
        let (kind, yaw) = if cone {
            (ObjectKind::TrafficCone, self.rng.random_range(-PI..PI))
        } else {
            (ObjectKind::Barrier, Self::heading(axis, 1.0) + FRAC_PI_2)
        };
        let a = self.fixed(kind, xy, yaw, Behaviour::Placed);
        self.insert(vec![a]);
    }

    fn stopped_car(&mut self) {
        let g = self.grid;
        let p = self.near_route_point();
        let (i, _) = g.offset_from_x_road(p[0]);
        let (j, _) = g.offset_from_y_road(p[1]);
        let axis = if self.rng.random::<bool>() {
            Axis::AlongX
        } else {
            Axis::AlongY
        };
        let s = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let (road, node_along) = match axis {
            Axis::AlongX => (j, g.xs[i]),
            Axis::AlongY => (i, g.ys[j]),
        };
        let kind = if self.rng.random::<f32>() < 0.15 {
            ObjectKind::Truck
        } else {
            ObjectKind::Car
        };
        let model = build(kind, self.cfg.car_paint, self.rng);
        let stop_far = g.markings_start_m() + STOP_LINE_GAP_M + STOP_LINE_DEPTH_M;
        let along = node_along + s * (stop_far + 0.8 + 0.5 * model.box_wlh_m()[1]);
        let lane = self.rng.random_range(0..g.lanes);
        let (xy, d) = g.lane_point(axis, road, -s, lane, along);
        let actor = Actor {
            kind,
            model,
            motion: Motion::Fixed {
                xy,
                yaw_rad: d[1].atan2(d[0]),
            },
            behaviour: Behaviour::Stopped,
        };
        self.insert(vec![actor]);
    }

    fn parked(&mut self) {
        let mut route = Vec::new();
        let mut t = 0.0;
        while t <= self.duration_s {
            route.push(self.ego.state_at(t).xy);
            t += 1.0;
        }
        route.push(self.ego.state_at(self.duration_s).xy);
        let carparks = self.grid.carparks.clone();
        for cp in &carparks {
            let near = route
                .iter()
                .map(|p| cp.rect.distance(p[0], p[1]))
                .fold(f32::INFINITY, f32::min);
            if near > self.cfg.spawn_radius_m {
                continue;
            }
            for (xy, yaw) in cp.bays() {
                if self.rng.random::<f32>() >= self.cfg.parked_fill {
                    continue;
                }
                let r: f32 = self.rng.random();
                let kind = if r < 0.84 {
                    ObjectKind::Car
                } else if r < 0.9 {
                    ObjectKind::Truck
                } else if r < 0.95 {
                    ObjectKind::Motorcycle { rider: false }
                } else if r < 0.98 {
                    ObjectKind::ConstructionVehicle
                } else {
                    ObjectKind::Bicycle { rider: false }
                };
                let a = self.fixed(kind, xy, yaw, Behaviour::Parked);
                self.insert(vec![a]);
            }
        }
    }

    fn work_zone(&mut self) {
        let g = self.grid;
        let p = self.near_route_point();
        let (axis, road, along, node_dist) = self.snap_road(p);
        let zone_len = self.rng.random_range(12.0f32..20.0);
        if node_dist < g.markings_start_m() + 0.5 * zone_len + 8.0 {
            return;
        }
        let dir = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let lane = self.rng.random_range(0..g.lanes);
        let (c, d) = g.lane_point(axis, road, dir, lane, along);
        let yaw = d[1].atan2(d[0]);
        let n = right_normal(d);
        let mut group = vec![self.fixed(ObjectKind::ConstructionVehicle, c, yaw, Behaviour::Parked)];
        let veh_half = 0.5 * group[0].model.box_wlh_m()[1];
        for s in [-1.0, 1.0] {
            group.push(self.fixed(
                ObjectKind::Barrier,
                add(c, d, s * 0.5 * zone_len),
                yaw,
                Behaviour::Placed,
            ));
        }
        let mut a = -0.5 * zone_len + 1.5;
        while a < 0.5 * zone_len - 1.0 {
            // Cones on the lane line towards the centre of the road.
            let xy = add(add(c, d, a), n, -(0.5 * g.lane_width_m + 0.05));
            let yaw_c = self.rng.random_range(-PI..PI);
            group.push(self.fixed(ObjectKind::TrafficCone, xy, yaw_c, Behaviour::Placed));
            a += 2.5;
        }
        let workers = self.rng.random_range(1..=2);
        for k in 0..workers {
            let s = if k == 0 { 1.0 } else { -1.0 };
            let xy = add(c, d, s * (veh_half + 1.2));
            let yaw_w = self.rng.random_range(-PI..PI);
            group.push(self.fixed(
                ObjectKind::Pedestrian(PedestrianKind::ConstructionWorker),
                xy,
                yaw_w,
                Behaviour::Standing,
            ));
        }
        self.insert(group);
    }

    fn rack(&mut self) {
        let g = self.grid;
        let p = self.near_route_point();
        let (axis, road, along, node_dist) = self.snap_road(p);
        if node_dist < g.curb_to_block_m() + 6.0 {
            return;
        }
        let side = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        let xy = axis_xy(
            axis,
            self.road_center(axis, road),
            along,
            side * (g.curb_to_block_m() - 1.0),
        );
        let yaw = Self::heading(axis, 1.0);
        let rack = self.fixed(ObjectKind::BicycleRack, xy, yaw, Behaviour::Placed);
        let l = rack.model.shape_wlh_m[1];
        let loops = (l / 0.9).floor().max(2.0) as usize;
        let pitch = (l - 0.1) / (loops as f32 - 1.0);
        let mut group = vec![rack];
        for k in 0..loops - 1 {
            if self.rng.random::<f32>() < 0.3 {
                continue;
            }
            let x = -0.5 * l + 0.05 + (k as f32 + 0.5) * pitch;
            let bxy = [xy[0] + x * yaw.cos(), xy[1] + x * yaw.sin()];
            let flip = if self.rng.random::<bool>() {
                FRAC_PI_2
            } else {
                -FRAC_PI_2
            };
            group.push(self.fixed(
                ObjectKind::Bicycle { rider: false },
                bxy,
                yaw + flip,
                Behaviour::Parked,
            ));
        }
        self.insert(group);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use rand::SeedableRng;

    #[test]
    fn scenes_are_deterministic_and_collision_free_with_every_class() {
        let cfg = SimConfig::tiny();
        let mut seen = std::collections::HashSet::new();
        for seed in 0..6 {
            let mut wr = ChaCha8Rng::seed_from_u64(seed);
            let grid = RoadGrid::new(&cfg.world, &mut wr);
            let run = |s| {
                let mut rng = ChaCha8Rng::seed_from_u64(s);
                spawn_scene(&grid, &cfg.traffic, 2.0, &mut rng).unwrap()
            };
            let a = run(seed);
            let b = run(seed);
            assert_eq!(a.actors.len(), b.actors.len());
            assert!(a.actors.len() > 10, "only {} actors", a.actors.len());
            for (x, y) in a.actors.iter().zip(&b.actors) {
                assert_eq!(x.state_at(1.0), y.state_at(1.0));
            }
            for act in &a.actors {
                seen.insert(crate::objects::ObjectKind::category(act.kind));
            }
            // No two boxes overlap at any time (bicycles parked in a rack lie inside the rack's box by design).
            let obb = |act: &Actor, t: f32| {
                let s = act.state_at(t);
                let [w, l, _] = act.model.box_wlh_m();
                super::super::occupancy::Obb::new(s.xy, l, w, s.yaw_rad, 0.0)
            };
            for (i, x) in a.actors.iter().enumerate() {
                for y in &a.actors[i + 1..] {
                    let racked = [x.kind, y.kind].contains(&ObjectKind::BicycleRack)
                        && [x.kind, y.kind].contains(&ObjectKind::Bicycle { rider: false });
                    for k in 0..=20 {
                        let t = k as f32 * 0.1;
                        assert!(
                            racked || !obb(x, t).overlaps(&obb(y, t)),
                            "{:?} and {:?} overlap at {t}",
                            x.kind,
                            y.kind
                        );
                    }
                }
            }
            // The ego route stays on the carriageway.
            for k in 0..=20 {
                let s = a.ego.state_at(k as f32 * 0.1);
                assert!(grid.on_road(s.xy[0], s.xy[1]), "ego off road at {:?}", s.xy);
            }
        }
        for cat in [
            "vehicle.car",
            "human.pedestrian.adult",
            "movable_object.trafficcone",
            "vehicle.bicycle",
        ] {
            assert!(seen.contains(cat), "{cat} never spawned: {seen:?}");
        }
    }
}
