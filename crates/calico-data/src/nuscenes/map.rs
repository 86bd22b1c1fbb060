//! Map expansion v1.3 (`maps/expansion/<location>.json`) and the BEVFusion BEV map-segmentation target.
//!
//! [`MapExpansion`] types the layers of the expansion (nodes, lines, polygons, drivable_area, ped_crossing,
//! walkway, stop_line, carpark_area, road_divider, lane_divider, road_segment, lane; fields a later map version
//! adds are kept verbatim in each record's `extra`) and keeps the layers nothing reads (road_block,
//! traffic_light, lane_connector, arcline_path_3, connectivity) as raw JSON, so a file round-trips; the
//! simulator writes its maps through these types. [`MapGeometry`] resolves the node tokens into coordinates once per location;
//! [`MapGeometry::rasterize`] reproduces `NuScenesMap.get_map_mask` as BEVFusion calls it (docs/data-formats.md §3):
//! the patch is centred on the LiDAR origin and rotated by the LiDAR yaw, geometry is clipped to the patch,
//! polygons are filled with rounded vertices and inclusive edges and their holes cleared, lines are drawn 2 px
//! wide from truncated vertices, and the `[row = y, col = x]` canvas is transposed into `[class, x, y]`.

use std::collections::HashMap;
use std::path::Path;

use calico_geometry::BevGrid;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::error::{Error, Result};
use crate::limits::{MAX_MAP_EXPANSION_BYTES, read_capped};
use crate::nuscenes::raster::Canvas;

/// A map node (global metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapNode {
    /// Unique token.
    pub token: String,
    /// Global x (m).
    pub x: f64,
    /// Global y (m).
    pub y: f64,
}

/// A polyline of nodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapLine {
    /// Unique token.
    pub token: String,
    /// → node, in order.
    pub node_tokens: Vec<String>,
}

/// A hole of a polygon.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapHole {
    /// → node, in order.
    pub node_tokens: Vec<String>,
}

/// A polygon with holes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapPolygon {
    /// Unique token.
    pub token: String,
    /// → node, the exterior ring.
    pub exterior_node_tokens: Vec<String>,
    /// Holes.
    pub holes: Vec<MapHole>,
}

/// A `drivable_area` record: several polygons.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DrivableArea {
    /// Unique token.
    pub token: String,
    /// → polygon.
    pub polygon_tokens: Vec<String>,
}

/// A record of a one-polygon layer without fields of its own (`walkway`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolygonRecord {
    /// Unique token.
    pub token: String,
    /// → polygon.
    pub polygon_token: String,
    /// Fields of a later map version, kept verbatim.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// A `ped_crossing` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PedCrossing {
    /// Unique token.
    pub token: String,
    /// → polygon.
    pub polygon_token: String,
    /// → road_segment (empty when none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road_segment_token: Option<String>,
    /// Fields of a later map version, kept verbatim.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// A `stop_line` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StopLine {
    /// Unique token.
    pub token: String,
    /// → polygon.
    pub polygon_token: String,
    /// `PED_CROSSING`, `STOP_SIGN`, `TRAFFIC_LIGHT`, ...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_line_type: Option<String>,
    /// → ped_crossing.
    #[serde(default)]
    pub ped_crossing_tokens: Vec<String>,
    /// → traffic_light.
    #[serde(default)]
    pub traffic_light_tokens: Vec<String>,
    /// → road_block (empty when none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road_block_token: Option<String>,
    /// Fields of a later map version, kept verbatim.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// A `carpark_area` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CarparkArea {
    /// Unique token.
    pub token: String,
    /// → polygon.
    pub polygon_token: String,
    /// Direction of the parking rows (rad).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orientation: Option<f64>,
    /// → road_block (empty when none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road_block_token: Option<String>,
    /// Fields of a later map version, kept verbatim.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// A `road_segment` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadSegment {
    /// Unique token.
    pub token: String,
    /// → polygon.
    pub polygon_token: String,
    /// Whether the segment is an intersection.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub is_intersection: Option<bool>,
    /// → drivable_area.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drivable_area_token: Option<String>,
    /// Fields of a later map version, kept verbatim.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// One node of a lane divider and the paint of the segment that starts there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DividerSegment {
    /// → node.
    pub node_token: String,
    /// `DOUBLE_DASHED_WHITE`, `SINGLE_SOLID_WHITE`, ...
    pub segment_type: String,
}

/// A `lane` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lane {
    /// Unique token.
    pub token: String,
    /// → polygon.
    pub polygon_token: String,
    /// `CAR`, `BIKE`, ...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lane_type: Option<String>,
    /// → line where the lane starts (empty when none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from_edge_line_token: Option<String>,
    /// → line where the lane ends (empty when none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub to_edge_line_token: Option<String>,
    /// The divider on the lane's left.
    #[serde(default)]
    pub left_lane_divider_segments: Vec<DividerSegment>,
    /// The divider on the lane's right.
    #[serde(default)]
    pub right_lane_divider_segments: Vec<DividerSegment>,
    /// Fields of a later map version, kept verbatim.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// A `road_divider` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadDivider {
    /// Unique token.
    pub token: String,
    /// → line.
    pub line_token: String,
    /// → road_segment.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road_segment_token: Option<String>,
    /// Fields of a later map version, kept verbatim.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// A `lane_divider` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaneDivider {
    /// Unique token.
    pub token: String,
    /// → line.
    pub line_token: String,
    /// The paint along the divider, node by node.
    #[serde(default)]
    pub lane_divider_segments: Vec<DividerSegment>,
    /// Fields of a later map version, kept verbatim.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// A map expansion file (v1.3 or later).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapExpansion {
    /// `"1.3"` or later (the devkit refuses older files).
    pub version: String,
    /// Map extent (m).
    #[serde(default)]
    pub canvas_edge: [f64; 2],
    /// Nodes.
    pub node: Vec<MapNode>,
    /// Lines.
    pub line: Vec<MapLine>,
    /// Polygons.
    pub polygon: Vec<MapPolygon>,
    /// Drivable area.
    pub drivable_area: Vec<DrivableArea>,
    /// Pedestrian crossings.
    pub ped_crossing: Vec<PedCrossing>,
    /// Walkways.
    pub walkway: Vec<PolygonRecord>,
    /// Stop lines (polygons).
    pub stop_line: Vec<StopLine>,
    /// Car parks.
    pub carpark_area: Vec<CarparkArea>,
    /// Road dividers.
    pub road_divider: Vec<RoadDivider>,
    /// Lane dividers.
    pub lane_divider: Vec<LaneDivider>,
    /// Road segments (unused by the BEV target).
    #[serde(default)]
    pub road_segment: Vec<RoadSegment>,
    /// Unused; kept verbatim.
    #[serde(default)]
    pub road_block: Vec<Value>,
    /// Lanes (unused by the BEV target).
    #[serde(default)]
    pub lane: Vec<Lane>,
    /// Unused; kept verbatim.
    #[serde(default)]
    pub traffic_light: Vec<Value>,
    /// Unused; kept verbatim.
    #[serde(default)]
    pub lane_connector: Vec<Value>,
    /// Unused; kept verbatim.
    #[serde(default)]
    pub arcline_path_3: Map<String, Value>,
    /// Unused; kept verbatim.
    #[serde(default)]
    pub connectivity: Map<String, Value>,
}

/// The 6 BEVFusion map classes, in `map_classes` order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MapClass {
    /// `drivable_area` layer.
    DrivableArea,
    /// `ped_crossing` layer.
    PedCrossing,
    /// `walkway` layer.
    Walkway,
    /// `stop_line` layer.
    StopLine,
    /// `carpark_area` layer.
    CarparkArea,
    /// `road_divider` ∪ `lane_divider`.
    Divider,
}

impl MapClass {
    /// All 6 classes (index = channel of the target).
    pub const ALL: [MapClass; 6] = [
        MapClass::DrivableArea,
        MapClass::PedCrossing,
        MapClass::Walkway,
        MapClass::StopLine,
        MapClass::CarparkArea,
        MapClass::Divider,
    ];

    /// The BEVFusion class name.
    pub fn name(self) -> &'static str {
        match self {
            MapClass::DrivableArea => "drivable_area",
            MapClass::PedCrossing => "ped_crossing",
            MapClass::Walkway => "walkway",
            MapClass::StopLine => "stop_line",
            MapClass::CarparkArea => "carpark_area",
            MapClass::Divider => "divider",
        }
    }
}

/// A polygon in global metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Ring2 {
    /// Exterior ring vertices.
    pub exterior: Vec<[f64; 2]>,
    /// Hole rings.
    pub holes: Vec<Vec<[f64; 2]>>,
}

/// The map's geometry resolved into coordinates, by layer.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapGeometry {
    /// Polygons of the 5 polygon classes (index = `MapClass` index, 0..5).
    pub polygons: [Vec<Ring2>; 5],
    /// Polylines of `road_divider` then `lane_divider` (the divider class).
    pub dividers: Vec<Vec<[f64; 2]>>,
}

/// A BEV map target: `6 × nx × ny` booleans stored as `u8`, layout `[class, x, y]` (flat `c*nx*ny + ix*ny + iy`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BevMapTarget {
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// The masks (0 or 1).
    pub masks: Vec<u8>,
}

impl BevMapTarget {
    /// Mask value of `class` at cell `(ix, iy)`.
    pub fn get(&self, class: MapClass, ix: usize, iy: usize) -> u8 {
        let i = class as usize * self.nx * self.ny + ix * self.ny + iy;
        self.masks.get(i).copied().unwrap_or(0)
    }

    /// The `nx × ny` mask of one class.
    pub fn class_mask(&self, class: MapClass) -> &[u8] {
        let n = self.nx * self.ny;
        &self.masks[class as usize * n..(class as usize + 1) * n]
    }
}

impl MapExpansion {
    /// Reads a map expansion JSON file (at most [`MAX_MAP_EXPANSION_BYTES`]); refuses versions below 1.3.
    pub fn read(path: &Path) -> Result<MapExpansion> {
        let bytes = read_capped(path, "map expansion", MAX_MAP_EXPANSION_BYTES)?;
        Self::from_slice(&bytes, path)
    }

    /// Parses the bytes of a map expansion file (`path` names it in errors); refuses versions below 1.3.
    pub fn from_slice(bytes: &[u8], path: &Path) -> Result<MapExpansion> {
        let map: MapExpansion = serde_json::from_slice(bytes).map_err(|source| Error::Json {
            path: path.to_path_buf(),
            source,
        })?;
        let version_ok = map
            .version
            .split('.')
            .map(|p| p.parse::<u32>().unwrap_or(0))
            .collect::<Vec<_>>();
        if version_ok.as_slice() < [1, 3].as_slice() {
            let reason = format!("version {} is older than 1.3", map.version);
            return Err(Error::BadMap {
                path: path.to_path_buf(),
                reason,
            });
        }
        Ok(map)
    }

    /// Writes the file atomically (as the devkit reads it).
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::nuscenes::tables::write_atomic(path, |w| {
            serde_json::to_writer(w, self).map_err(std::io::Error::other)
        })
    }

    /// Resolves every node token of the 6 classes' layers; a dangling token is an error naming `path`.
    pub fn geometry(&self, path: &Path) -> Result<MapGeometry> {
        let nodes: HashMap<&str, [f64; 2]> =
            self.node.iter().map(|n| (n.token.as_str(), [n.x, n.y])).collect();
        let lines: HashMap<&str, &MapLine> = self.line.iter().map(|l| (l.token.as_str(), l)).collect();
        let polys: HashMap<&str, &MapPolygon> = self.polygon.iter().map(|p| (p.token.as_str(), p)).collect();
        let dangling = |what: &str, tok: &str| Error::BadMap {
            path: path.to_path_buf(),
            reason: format!("dangling {what} token {tok:?}"),
        };
        let ring = |toks: &[String]| -> Result<Vec<[f64; 2]>> {
            toks.iter()
                .map(|t| nodes.get(t.as_str()).copied().ok_or_else(|| dangling("node", t)))
                .collect()
        };
        let polygon = |tok: &str| -> Result<Ring2> {
            let p = polys.get(tok).ok_or_else(|| dangling("polygon", tok))?;
            let holes = p
                .holes
                .iter()
                .map(|h| ring(&h.node_tokens))
                .collect::<Result<Vec<_>>>()?;
            let holes = holes.into_iter().filter(|h| !h.is_empty()).collect();
            Ok(Ring2 {
                exterior: ring(&p.exterior_node_tokens)?,
                holes,
            })
        };
        let mut geom = MapGeometry::default();
        for da in &self.drivable_area {
            for tok in &da.polygon_tokens {
                geom.polygons[0].push(polygon(tok)?);
            }
        }
        let layers: [Vec<&str>; 4] = [
            self.ped_crossing
                .iter()
                .map(|r| r.polygon_token.as_str())
                .collect(),
            self.walkway.iter().map(|r| r.polygon_token.as_str()).collect(),
            self.stop_line.iter().map(|r| r.polygon_token.as_str()).collect(),
            self.carpark_area
                .iter()
                .map(|r| r.polygon_token.as_str())
                .collect(),
        ];
        for (k, layer) in layers.into_iter().enumerate() {
            for tok in layer {
                geom.polygons[k + 1].push(polygon(tok)?);
            }
        }
        let dividers = self.road_divider.iter().map(|r| r.line_token.as_str());
        for tok in dividers.chain(self.lane_divider.iter().map(|r| r.line_token.as_str())) {
            let line = lines.get(tok).ok_or_else(|| dangling("line", tok))?;
            geom.dividers.push(ring(&line.node_tokens)?);
        }
        Ok(geom)
    }
}

/// The local patch frame: origin at the LiDAR, axes rotated by the LiDAR yaw, then shifted and scaled to pixels.
///
/// The arithmetic follows the devkit's Shapely calls operation by operation (`affinity.rotate` by
/// `-patch_angle` degrees about the patch centre with Shapely's snapping of |cos|, |sin| < 2.5e-16 to 0, then
/// `affine_transform` by the negated centre, then `+patch/2` and `scale`), so that vertices landing exactly on
/// half pixels round the same way as in the devkit (this matters for grid-aligned synthetic maps).
struct Patch {
    center: [f64; 2],
    cos: f64,
    sin: f64,
    offset: [f64; 2],
    half: [f64; 2],
    scale: [f64; 2],
}

impl Patch {
    fn new(center: [f64; 2], yaw_rad: f64, half: [f64; 2], scale: [f64; 2]) -> Patch {
        let patch_angle_deg = yaw_rad / std::f64::consts::PI * 180.0;
        let theta = -patch_angle_deg * std::f64::consts::PI / 180.0;
        let snap = |v: f64| if v.abs() < 2.5e-16 { 0.0 } else { v };
        let (cos, sin) = (snap(theta.cos()), snap(theta.sin()));
        let [x0, y0] = center;
        let offset = [x0 - x0 * cos + y0 * sin, y0 - x0 * sin - y0 * cos];
        Patch {
            center,
            cos,
            sin,
            offset,
            half,
            scale,
        }
    }

    fn to_local(&self, p: [f64; 2]) -> [f64; 2] {
        // numpy's matmul goes through BLAS dgemm, which accumulates the second product with a fused multiply-add.
        let x = (-self.sin).mul_add(p[1], self.cos * p[0]) + self.offset[0];
        let y = self.cos.mul_add(p[1], self.sin * p[0]) + self.offset[1];
        [x - self.center[0], y - self.center[1]]
    }

    fn to_pixel(&self, q: [f64; 2]) -> [f64; 2] {
        [
            (q[0] + self.half[0]) * self.scale[0],
            (q[1] + self.half[1]) * self.scale[1],
        ]
    }

    fn rect(&self) -> [f64; 4] {
        [-self.half[0], -self.half[1], self.half[0], self.half[1]]
    }
}

impl MapGeometry {
    /// The BEVFusion map target of a keyframe whose LiDAR → global transform is `global_from_lidar`, on `grid`
    /// (BEVFusion: `BevGrid::bevfusion_map()`, ±50 m at 0.5 m). The grid must be centred on the LiDAR.
    pub fn rasterize(&self, global_from_lidar: &Isometry3<f64>, grid: &BevGrid) -> Result<BevMapTarget> {
        let [x0, x1] = grid.x_range_m();
        let [y0, y1] = grid.y_range_m();
        if (x0 + x1).abs() > 1e-6 || (y0 + y1).abs() > 1e-6 {
            return Err(Error::InvalidArgument(
                "the map patch grid must be centred on the lidar".into(),
            ));
        }
        let (nx, ny) = (grid.nx(), grid.ny());
        let (patch_w, patch_h) = (f64::from(x1 - x0), f64::from(y1 - y0));
        // BEVFusion: yaw = atan2 of the first column of lidar2global's rotation matrix.
        let r = global_from_lidar.rotation.to_rotation_matrix();
        let yaw = r[(1, 0)].atan2(r[(0, 0)]);
        let t = global_from_lidar.translation.vector;
        let patch = Patch::new(
            [t.x, t.y],
            yaw,
            [patch_w / 2.0, patch_h / 2.0],
            [nx as f64 / patch_w, ny as f64 / patch_h],
        );
        let mut masks = vec![0u8; 6 * nx * ny];
        for (k, layer) in self.polygons.iter().enumerate() {
            let mut canvas = Canvas::new(nx, ny);
            for poly in layer {
                draw_polygon(&mut canvas, &patch, poly);
            }
            transpose_into(&canvas, &mut masks[k * nx * ny..(k + 1) * nx * ny]);
        }
        let mut canvas = Canvas::new(nx, ny);
        for line in &self.dividers {
            draw_line(&mut canvas, &patch, line);
        }
        transpose_into(&canvas, &mut masks[5 * nx * ny..]);
        Ok(BevMapTarget { nx, ny, masks })
    }
}

fn transpose_into(canvas: &Canvas, out: &mut [u8]) {
    let (w, h) = (canvas.width(), canvas.height());
    let data = canvas.data();
    for row in 0..h {
        for col in 0..w {
            out[col * h + row] = data[row * w + col];
        }
    }
}

/// Clip to the patch, then fill the exterior (rounded vertices) and clear the holes.
/// A ring clipped to the patch: local coordinates, rounded pixel vertices (closed), whether the patch cut it.
type ClippedRing = (Vec<[f64; 2]>, Vec<[i64; 2]>, bool);

fn draw_polygon(canvas: &mut Canvas, patch: &Patch, poly: &Ring2) {
    let rect = patch.rect();
    let to_px = |ring: &[[f64; 2]]| -> Option<ClippedRing> {
        let local: Vec<[f64; 2]> = ring.iter().map(|&p| patch.to_local(p)).collect();
        let cut = local
            .iter()
            .any(|q| q[0] < rect[0] || q[0] > rect[2] || q[1] < rect[1] || q[1] > rect[3]);
        let clipped = clip_ring(&local, rect);
        if clipped.len() < 3 {
            return None;
        }
        let mut px: Vec<[i64; 2]> = clipped
            .iter()
            .map(|&q| patch.to_pixel(q).map(|v| v.round_ties_even() as i64))
            .collect();
        px.push(px[0]);
        Some((clipped, px, cut))
    };
    let Some((_, exterior, _)) = to_px(&poly.exterior) else {
        return;
    };
    canvas.fill_poly(&[exterior], 1);
    let holes: Vec<_> = poly.holes.iter().filter_map(|h| to_px(h)).collect();
    if holes.is_empty() {
        return;
    }
    canvas.fill_poly(&holes.iter().map(|(_, px, _)| px.clone()).collect::<Vec<_>>(), 0);
    // A hole cut by the patch boundary becomes part of the exterior ring in the devkit's Shapely intersection,
    // so its edges inside the patch are drawn (value 1) by fillPoly's outline instead of being cleared.
    for (local, px, _) in holes.iter().filter(|(_, _, cut)| *cut) {
        for i in 0..local.len() {
            let (a, b) = (local[i], local[(i + 1) % local.len()]);
            let on_boundary = |k: usize, bound: f64| a[k] == bound && b[k] == bound;
            let along_rect = on_boundary(0, rect[0])
                || on_boundary(0, rect[2])
                || on_boundary(1, rect[1])
                || on_boundary(1, rect[3]);
            if !along_rect {
                canvas.line8(px[i], px[i + 1], 1);
            }
        }
    }
}

/// Clip each segment to the patch and draw the pieces 2 px wide from truncated vertices.
fn draw_line(canvas: &mut Canvas, patch: &Patch, line: &[[f64; 2]]) {
    let local: Vec<[f64; 2]> = line.iter().map(|&p| patch.to_local(p)).collect();
    for piece in clip_polyline(&local, patch.rect()) {
        let px: Vec<[i64; 2]> = piece
            .iter()
            .map(|&q| patch.to_pixel(q).map(|v| v.trunc() as i64))
            .collect();
        canvas.polyline_thick2(&px, 1);
    }
}

/// Sutherland–Hodgman clipping of a ring (closing vertex optional) to `[xmin, ymin, xmax, ymax]`.
fn clip_ring(ring: &[[f64; 2]], rect: [f64; 4]) -> Vec<[f64; 2]> {
    let mut pts: Vec<[f64; 2]> = ring.to_vec();
    if pts.len() > 1 && pts.first() == pts.last() {
        pts.pop();
    }
    // (axis, bound, keep-if-greater)
    let planes = [
        (0, rect[0], true),
        (0, rect[2], false),
        (1, rect[1], true),
        (1, rect[3], false),
    ];
    for (axis, bound, greater) in planes {
        let inside = |p: &[f64; 2]| {
            if greater {
                p[axis] >= bound
            } else {
                p[axis] <= bound
            }
        };
        let mut out = Vec::with_capacity(pts.len() + 4);
        for i in 0..pts.len() {
            let (a, b) = (pts[(i + pts.len() - 1) % pts.len()], pts[i]);
            let cross = |a: [f64; 2], b: [f64; 2]| {
                let t = (bound - a[axis]) / (b[axis] - a[axis]);
                let mut p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
                p[axis] = bound;
                p
            };
            match (inside(&a), inside(&b)) {
                (true, true) => out.push(b),
                (true, false) => out.push(cross(a, b)),
                (false, true) => {
                    out.push(cross(a, b));
                    out.push(b);
                }
                (false, false) => {}
            }
        }
        pts = out;
        if pts.is_empty() {
            break;
        }
    }
    pts
}

/// Liang–Barsky clipping of a polyline; consecutive inside segments are joined into pieces.
fn clip_polyline(line: &[[f64; 2]], rect: [f64; 4]) -> Vec<Vec<[f64; 2]>> {
    let mut pieces: Vec<Vec<[f64; 2]>> = Vec::new();
    let mut current: Vec<[f64; 2]> = Vec::new();
    for seg in line.windows(2) {
        match clip_segment(seg[0], seg[1], rect) {
            Some((a, b)) => {
                if current.last() != Some(&a) {
                    if current.len() > 1 {
                        pieces.push(std::mem::take(&mut current));
                    }
                    current.clear();
                    current.push(a);
                }
                current.push(b);
            }
            None => {
                if current.len() > 1 {
                    pieces.push(std::mem::take(&mut current));
                }
                current.clear();
            }
        }
    }
    if current.len() > 1 {
        pieces.push(current);
    }
    if line.len() == 1 {
        let p = line[0];
        if p[0] >= rect[0] && p[0] <= rect[2] && p[1] >= rect[1] && p[1] <= rect[3] {
            pieces.push(vec![p]);
        }
    }
    pieces
}

fn clip_segment(a: [f64; 2], b: [f64; 2], rect: [f64; 4]) -> Option<([f64; 2], [f64; 2])> {
    let d = [b[0] - a[0], b[1] - a[1]];
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    let checks = [
        (-d[0], a[0] - rect[0]),
        (d[0], rect[2] - a[0]),
        (-d[1], a[1] - rect[1]),
        (d[1], rect[3] - a[1]),
    ];
    for (p, q) in checks {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    if t0 > t1 {
        return None;
    }
    let at = |t: f64| {
        if t == 0.0 {
            a
        } else if t == 1.0 {
            b
        } else {
            [a[0] + t * d[0], a[1] + t * d[1]]
        }
    };
    Some((at(t0), at(t1)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn square(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<[f64; 2]> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    #[test]
    fn polygon_20_to_40_m_covers_cells_140_to_180() {
        let mut geom = MapGeometry::default();
        geom.polygons[0].push(Ring2 {
            exterior: square(20.0, -10.0, 40.0, 10.0),
            holes: vec![],
        });
        let grid = BevGrid::new([-50.0, 50.0], [-50.0, 50.0], 0.5).unwrap();
        let target = geom.rasterize(&Isometry3::identity(), &grid).unwrap();
        let m = target.class_mask(MapClass::DrivableArea);
        let filled_x: Vec<usize> = (0..200).filter(|&ix| m[ix * 200 + 100] == 1).collect();
        assert_eq!(filled_x.first(), Some(&140));
        assert_eq!(filled_x.last(), Some(&180));
        assert_eq!(filled_x.len(), 41);
        let filled_y = (0..200).filter(|&iy| m[150 * 200 + iy] == 1).count();
        assert_eq!(filled_y, 41, "y from -10 to 10 m is cells 80..=120");
    }

    #[test]
    fn patch_follows_lidar_yaw_and_position() {
        // A lidar at (100, 200) yawed by 90°: global +y is lidar +x.
        let iso = Isometry3::from_parts(
            Translation3::new(100.0, 200.0, 1.8),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        let mut geom = MapGeometry::default();
        geom.polygons[1].push(Ring2 {
            exterior: square(98.0, 220.0, 102.0, 230.0),
            holes: vec![],
        });
        let grid = BevGrid::new([-50.0, 50.0], [-50.0, 50.0], 0.5).unwrap();
        let t = geom.rasterize(&iso, &grid).unwrap();
        // Lidar x in [20, 30] m -> ix 140..=160, lidar y in [-2, 2] -> iy 96..=104.
        assert_eq!(t.get(MapClass::PedCrossing, 150, 100), 1);
        assert_eq!(t.get(MapClass::PedCrossing, 150, 110), 0);
        assert_eq!(t.get(MapClass::PedCrossing, 100, 150), 0);
    }

    #[test]
    fn clipping_keeps_inside_and_splits_lines() {
        let ring = clip_ring(&square(-100.0, -1.0, 100.0, 1.0), [-50.0, -50.0, 50.0, 50.0]);
        assert!(ring.iter().all(|p| p[0].abs() <= 50.0));
        let pieces = clip_polyline(
            &[[-60.0, 0.0], [0.0, 0.0], [0.0, 60.0], [10.0, 60.0], [10.0, 0.0]],
            [-50.0, -50.0, 50.0, 50.0],
        );
        assert_eq!(pieces.len(), 2);
        assert_eq!(pieces[0], vec![[-50.0, 0.0], [0.0, 0.0], [0.0, 50.0]]);
    }
}
