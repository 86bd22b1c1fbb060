//! The road network written as a nuScenes map expansion v1.3 JSON (`maps/expansion/<location>.json`) and as
//! the semantic-prior raster of the `map` table (`maps/<token>.png`, 0.1 m per pixel).
//!
//! Geometry records (`node`, `line`, `polygon`) are not shared between layers: every polygon and line owns
//! its nodes. Polygons are counter-clockwise; interior walkways are rings with one hole.

use std::path::Path;

use calico_data::nuscenes::map::{
    CarparkArea, DividerSegment, DrivableArea, Lane, LaneDivider, MapExpansion, MapHole, MapLine, MapNode,
    MapPolygon, PedCrossing, PolygonRecord, RoadDivider, RoadSegment, StopLine,
};
use rayon::prelude::*;
use serde_json::Map;

use crate::error::{Error, Result};
use crate::rng::{Domain, token};
use crate::world::layout::{Axis, CROSSING_GAP_M, Rect, RoadGrid, STOP_LINE_DEPTH_M, STOP_LINE_GAP_M};

/// Resolution of the semantic-prior PNG (m per pixel), as the devkit's `MapMask` assumes.
pub const PRIOR_RESOLUTION_M: f32 = 0.1;

struct Builder {
    seed: u64,
    loc: u64,
    counter: u64,
    map: MapExpansion,
}

impl Builder {
    fn tok(&mut self) -> String {
        self.counter += 1;
        token(self.seed, Domain::MapToken, &[self.loc, self.counter])
    }

    fn nodes(&mut self, pts: &[[f32; 2]]) -> Vec<String> {
        pts.iter()
            .map(|p| {
                let t = self.tok();
                self.map.node.push(MapNode {
                    token: t.clone(),
                    x: f64::from(p[0]),
                    y: f64::from(p[1]),
                });
                t
            })
            .collect()
    }

    fn polygon(&mut self, exterior: &[[f32; 2]], holes: &[Vec<[f32; 2]>]) -> String {
        let exterior_node_tokens = self.nodes(exterior);
        let holes = holes
            .iter()
            .map(|h| MapHole {
                node_tokens: self.nodes(h),
            })
            .collect();
        let t = self.tok();
        self.map.polygon.push(MapPolygon {
            token: t.clone(),
            exterior_node_tokens,
            holes,
        });
        t
    }

    fn rect(&mut self, r: &Rect) -> String {
        self.polygon(&r.corners(), &[])
    }

    fn line(&mut self, pts: &[[f32; 2]]) -> (String, Vec<String>) {
        let node_tokens = self.nodes(pts);
        let t = self.tok();
        self.map.line.push(MapLine {
            token: t.clone(),
            node_tokens: node_tokens.clone(),
        });
        (t, node_tokens)
    }
}

/// Maps (along, across) road coordinates to global xy for a road of `axis` at `center`.
fn to_xy(axis: Axis, center: f32, along: f32, across: f32) -> [f32; 2] {
    match axis {
        Axis::AlongX => [along, center + across],
        Axis::AlongY => [center + across, along],
    }
}

fn road_rect(axis: Axis, center: f32, a0: f32, a1: f32, c0: f32, c1: f32) -> Rect {
    let p = to_xy(axis, center, a0, c0);
    let q = to_xy(axis, center, a1, c1);
    Rect {
        min: [p[0].min(q[0]), p[1].min(q[1])],
        max: [p[0].max(q[0]), p[1].max(q[1])],
    }
}

/// Builds the map expansion of a grid.
pub fn build_map_expansion(grid: &RoadGrid, seed: u64, location_index: usize) -> MapExpansion {
    let empty = MapExpansion {
        version: "1.3".to_string(),
        canvas_edge: [f64::from(grid.extent_m[0]), f64::from(grid.extent_m[1])],
        polygon: Vec::new(),
        line: Vec::new(),
        node: Vec::new(),
        drivable_area: Vec::new(),
        road_segment: Vec::new(),
        road_block: Vec::new(),
        lane: Vec::new(),
        ped_crossing: Vec::new(),
        walkway: Vec::new(),
        stop_line: Vec::new(),
        carpark_area: Vec::new(),
        road_divider: Vec::new(),
        lane_divider: Vec::new(),
        traffic_light: Vec::new(),
        arcline_path_3: Map::new(),
        connectivity: Map::new(),
        lane_connector: Vec::new(),
    };
    let mut b = Builder {
        seed,
        loc: location_index as u64,
        counter: 0,
        map: empty,
    };
    let drivable_token = b.tok();
    let mut drivable_polys = Vec::new();
    for (axis, centers, nodes_along, extent) in [
        (Axis::AlongX, &grid.ys, &grid.xs, grid.extent_m[0]),
        (Axis::AlongY, &grid.xs, &grid.ys, grid.extent_m[1]),
    ] {
        for &c in centers.iter() {
            roads_of(
                &mut b,
                grid,
                axis,
                c,
                nodes_along,
                extent,
                &drivable_token,
                &mut drivable_polys,
            );
        }
    }
    for &x in &grid.xs {
        for &y in &grid.ys {
            node_features(&mut b, grid, x, y, &drivable_token, &mut drivable_polys);
        }
    }
    for cell in grid.cells() {
        walkways_of(&mut b, grid, &cell);
    }
    for cp in &grid.carparks {
        let p = b.rect(&cp.rect);
        drivable_polys.push(p.clone());
        let t = b.tok();
        let orientation = if cp.rows_along_x {
            0.0
        } else {
            std::f64::consts::FRAC_PI_2
        };
        b.map.carpark_area.push(CarparkArea {
            token: t,
            polygon_token: p,
            orientation: Some(orientation),
            road_block_token: Some(String::new()),
            extra: Map::new(),
        });
    }
    b.map.drivable_area.push(DrivableArea {
        token: drivable_token,
        polygon_tokens: drivable_polys,
    });
    b.map
}

/// Road segments, lanes and dividers of one road between its intersections.
#[allow(clippy::too_many_arguments)]
fn roads_of(
    b: &mut Builder,
    grid: &RoadGrid,
    axis: Axis,
    center: f32,
    nodes_along: &[f32],
    extent: f32,
    drivable: &str,
    drivable_polys: &mut Vec<String>,
) {
    let hw = grid.half_width_m;
    let lw = grid.lane_width_m;
    let ext = CROSSING_GAP_M + grid.crossing_m;
    let mut bounds = vec![(0.0f32, false)];
    for &n in nodes_along {
        bounds.push((n - hw, true));
        bounds.push((n + hw, true));
    }
    bounds.push((extent, false));
    for pair in bounds.chunks(2) {
        let [(a0, node0), (a1, node1)] = [pair[0], pair[1]];
        if a1 - a0 < 0.5 {
            continue;
        }
        let seg_poly = b.rect(&road_rect(axis, center, a0, a1, -hw, hw));
        drivable_polys.push(seg_poly.clone());
        let seg = b.tok();
        b.map.road_segment.push(RoadSegment {
            token: seg.clone(),
            polygon_token: seg_poly,
            is_intersection: Some(false),
            drivable_area_token: Some(drivable.to_string()),
            extra: Map::new(),
        });
        for k in 0..grid.lanes {
            for side in [-1.0f32, 1.0] {
                let (c0, c1) = (side * k as f32 * lw, side * (k + 1) as f32 * lw);
                let p = b.rect(&road_rect(axis, center, a0, a1, c0.min(c1), c0.max(c1)));
                let t = b.tok();
                b.map.lane.push(Lane {
                    token: t,
                    polygon_token: p,
                    lane_type: Some("CAR".into()),
                    from_edge_line_token: Some(String::new()),
                    to_edge_line_token: Some(String::new()),
                    left_lane_divider_segments: Vec::new(),
                    right_lane_divider_segments: Vec::new(),
                    extra: Map::new(),
                });
            }
        }
        let m0 = if node0 { a0 + ext } else { a0 };
        let m1 = if node1 { a1 - ext } else { a1 };
        if m1 - m0 < 1.0 {
            continue;
        }
        let (line, _) = b.line(&[to_xy(axis, center, m0, 0.0), to_xy(axis, center, m1, 0.0)]);
        let t = b.tok();
        b.map.road_divider.push(RoadDivider {
            token: t,
            line_token: line,
            road_segment_token: Some(seg.clone()),
            extra: Map::new(),
        });
        for k in 1..grid.lanes {
            for side in [-1.0f32, 1.0] {
                let c = side * k as f32 * lw;
                let (line, nodes) = b.line(&[to_xy(axis, center, m0, c), to_xy(axis, center, m1, c)]);
                let segs: Vec<DividerSegment> = nodes
                    .iter()
                    .map(|n| DividerSegment {
                        node_token: n.clone(),
                        segment_type: "DOUBLE_DASHED_WHITE".into(),
                    })
                    .collect();
                let t = b.tok();
                b.map.lane_divider.push(LaneDivider {
                    token: t,
                    line_token: line,
                    lane_divider_segments: segs,
                    extra: Map::new(),
                });
            }
        }
    }
}

/// The intersection square, four zebra crossings and four stop lines around node `(x, y)`.
fn node_features(
    b: &mut Builder,
    grid: &RoadGrid,
    x: f32,
    y: f32,
    drivable: &str,
    drivable_polys: &mut Vec<String>,
) {
    let hw = grid.half_width_m;
    let sq = b.rect(&Rect {
        min: [x - hw, y - hw],
        max: [x + hw, y + hw],
    });
    drivable_polys.push(sq.clone());
    let seg = b.tok();
    b.map.road_segment.push(RoadSegment {
        token: seg,
        polygon_token: sq,
        is_intersection: Some(true),
        drivable_area_token: Some(drivable.to_string()),
        extra: Map::new(),
    });
    let c0 = hw + CROSSING_GAP_M;
    let c1 = c0 + grid.crossing_m;
    let s0 = c1 + STOP_LINE_GAP_M;
    let s1 = s0 + STOP_LINE_DEPTH_M;
    for (axis, center, node_along) in [(Axis::AlongX, y, x), (Axis::AlongY, x, y)] {
        for s in [-1.0f32, 1.0] {
            let (a0, a1) = (node_along + s * c0, node_along + s * c1);
            let cross_poly = b.rect(&road_rect(axis, center, a0.min(a1), a0.max(a1), -hw, hw));
            let crossing = b.tok();
            b.map.ped_crossing.push(PedCrossing {
                token: crossing.clone(),
                polygon_token: cross_poly,
                road_segment_token: Some(String::new()),
                extra: Map::new(),
            });
            // Incoming half: for roads along x the half on the side of `s`, for roads along y the other.
            let half = if axis == Axis::AlongX { s } else { -s };
            let (b0, b1) = (node_along + s * s0, node_along + s * s1);
            let stop_poly = b.rect(&road_rect(
                axis,
                center,
                b0.min(b1),
                b0.max(b1),
                (half * hw).min(0.0),
                (half * hw).max(0.0),
            ));
            let t = b.tok();
            b.map.stop_line.push(StopLine {
                token: t,
                polygon_token: stop_poly,
                stop_line_type: Some("PED_CROSSING".into()),
                ped_crossing_tokens: vec![crossing],
                traffic_light_tokens: Vec::new(),
                road_block_token: Some(String::new()),
                extra: Map::new(),
            });
        }
    }
}

/// Sidewalks around one block cell: a ring with a hole for interior cells, strips for boundary cells.
fn walkways_of(b: &mut Builder, grid: &RoadGrid, cell: &Rect) {
    let sw = grid.sidewalk_m;
    let e = grid.extent_m;
    let interior = cell.min[0] > 0.0 && cell.min[1] > 0.0 && cell.max[0] < e[0] && cell.max[1] < e[1];
    let mut polys = Vec::new();
    if interior {
        let outer = cell.inset(-sw);
        let mut hole = cell.corners().to_vec();
        hole.reverse();
        polys.push(b.polygon(&outer.corners(), &[hole]));
    } else {
        let clip = |r: Rect| Rect {
            min: [r.min[0].max(0.0), r.min[1].max(0.0)],
            max: [r.max[0].min(e[0]), r.max[1].min(e[1])],
        };
        let (x0, x1, y0, y1) = (cell.min[0], cell.max[0], cell.min[1], cell.max[1]);
        let strips = [
            (
                y0 > 0.0,
                Rect {
                    min: [x0 - sw, y0 - sw],
                    max: [x1 + sw, y0],
                },
            ),
            (
                y1 < e[1],
                Rect {
                    min: [x0 - sw, y1],
                    max: [x1 + sw, y1 + sw],
                },
            ),
            (
                x0 > 0.0,
                Rect {
                    min: [x0 - sw, y0],
                    max: [x0, y1],
                },
            ),
            (
                x1 < e[0],
                Rect {
                    min: [x1, y0],
                    max: [x1 + sw, y1],
                },
            ),
        ];
        for (faces_road, r) in strips {
            let r = clip(r);
            if faces_road && r.size()[0] > 0.1 && r.size()[1] > 0.1 {
                polys.push(b.rect(&r));
            }
        }
    }
    for p in polys {
        let t = b.tok();
        b.map.walkway.push(PolygonRecord {
            token: t,
            polygon_token: p,
            extra: Map::new(),
        });
    }
}

/// Writes the expansion JSON atomically to `path`.
pub fn write_map_expansion(map: &MapExpansion, path: &Path) -> Result<()> {
    calico_data::nuscenes::tables::write_atomic(path, |w| {
        serde_json::to_writer(&mut *w, map).map_err(std::io::Error::other)
    })?;
    Ok(())
}

/// Renders the semantic-prior mask (255 on the carriageway and car parks, 0 elsewhere) with row 0 at the top
/// (`y = extent`), as the devkit's `MapMask` reads it, and writes it atomically as an 8-bit PNG.
pub fn write_prior_png(grid: &RoadGrid, path: &Path) -> Result<()> {
    let w = (grid.extent_m[0] / PRIOR_RESOLUTION_M).ceil() as usize;
    let h = (grid.extent_m[1] / PRIOR_RESOLUTION_M).ceil() as usize;
    if w == 0 || h == 0 || w > 40_000 || h > 40_000 {
        return Err(Error::InvalidArgument(format!(
            "prior map of {w} x {h} pixels for {}",
            path.display()
        )));
    }
    let mut px = vec![0u8; w * h];
    px.par_chunks_mut(w).enumerate().for_each(|(row, line)| {
        let y = grid.extent_m[1] - (row as f32 + 0.5) * PRIOR_RESOLUTION_M;
        for (col, v) in line.iter_mut().enumerate() {
            let x = (col as f32 + 0.5) * PRIOR_RESOLUTION_M;
            if grid.on_road(x, y) || grid.carparks.iter().any(|c| c.rect.contains(x, y)) {
                *v = 255;
            }
        }
    });
    let (w32, h32) = (w as u32, h as u32);
    calico_data::nuscenes::tables::write_atomic(path, |out| {
        use image::ImageEncoder;
        image::codecs::png::PngEncoder::new(&mut *out)
            .write_image(&px, w32, h32, image::ExtendedColorType::L8)
            .map_err(std::io::Error::other)
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use rand::SeedableRng;

    #[test]
    fn expansion_has_every_layer_and_all_references_resolve() {
        let cfg = SimConfig::tiny().world;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let grid = RoadGrid::new(&cfg, &mut rng);
        let map = build_map_expansion(&grid, 1, 0);
        let v = serde_json::to_value(&map).unwrap();
        for key in [
            "version",
            "canvas_edge",
            "polygon",
            "line",
            "node",
            "drivable_area",
            "road_segment",
            "road_block",
            "lane",
            "ped_crossing",
            "walkway",
            "stop_line",
            "carpark_area",
            "road_divider",
            "lane_divider",
            "traffic_light",
            "arcline_path_3",
            "connectivity",
            "lane_connector",
        ] {
            assert!(v.get(key).is_some(), "missing {key}");
        }
        let nodes: std::collections::HashSet<&str> = map.node.iter().map(|n| n.token.as_str()).collect();
        let polys: std::collections::HashSet<&str> = map.polygon.iter().map(|p| p.token.as_str()).collect();
        for p in &map.polygon {
            assert!(p.exterior_node_tokens.iter().all(|t| nodes.contains(t.as_str())));
        }
        for layer in [
            "ped_crossing",
            "walkway",
            "stop_line",
            "carpark_area",
            "lane",
            "road_segment",
        ] {
            for r in v[layer].as_array().unwrap() {
                assert!(polys.contains(r["polygon_token"].as_str().unwrap()), "{layer}");
            }
        }
        let n = grid.xs.len() * grid.ys.len();
        assert_eq!(map.ped_crossing.len(), 4 * n);
        assert_eq!(map.stop_line.len(), 4 * n);
        assert!(!map.road_divider.is_empty() && !map.walkway.is_empty());
        assert!(map.walkway.len() >= grid.interior_cells().len());
        let tokens = map.node.len() + map.polygon.len() + map.line.len();
        let all: std::collections::HashSet<&str> = map
            .node
            .iter()
            .map(|n| n.token.as_str())
            .chain(map.polygon.iter().map(|p| p.token.as_str()))
            .chain(map.line.iter().map(|l| l.token.as_str()))
            .collect();
        assert_eq!(all.len(), tokens, "tokens are unique");
    }
}
