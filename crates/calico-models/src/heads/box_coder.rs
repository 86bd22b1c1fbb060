//! Box coding in the LiDAR frame, and Gaussian heatmap targets (CenterNet / CenterPoint).
//!
//! A box code has [`CODE_SIZE`] = 10 entries, the order of BEVFusion's `TransFusionBBoxCoder`:
//! `[cx, cy, z, ln w, ln l, ln h, sin yaw, cos yaw, vx, vy]`, where `cx, cy` are continuous grid
//! coordinates of the head's output grid (`(x - x_min) / cell_m`, cell `i` spans `[i, i + 1)`), `z`
//! is the box-centre height in metres (the workspace's `Box3d` centre, not mmdet3d's bottom
//! centre) and the size is `[w, l, h]` in metres.

use calico_geometry::Box3d;
use nalgebra::Point3;

use crate::lidar::OutGrid;

/// Entries of a box code.
pub const CODE_SIZE: usize = 10;

/// A ground-truth box with its class index.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtBox {
    /// The box in the (augmented) LiDAR frame.
    pub bbox: Box3d,
    /// Class index into the head's class list.
    pub label: usize,
}

/// A decoded detection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// The box in the LiDAR frame.
    pub bbox: Box3d,
    /// Class index.
    pub label: usize,
    /// Confidence in `[0, 1]`.
    pub score: f32,
}

/// Encodes and decodes boxes relative to one BEV output grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxCoder {
    /// The grid of the head's feature map.
    pub grid: OutGrid,
}

impl BoxCoder {
    /// Continuous grid coordinates `(x - x_min) / cell_m`, `(y - y_min) / cell_m`.
    pub fn to_grid(&self, x_m: f32, y_m: f32) -> [f32; 2] {
        [
            (x_m - self.grid.x_range_m[0]) / self.grid.cell_m,
            (y_m - self.grid.y_range_m[0]) / self.grid.cell_m,
        ]
    }

    /// Metric coordinates of continuous grid coordinates.
    pub fn from_grid(&self, gx: f32, gy: f32) -> [f32; 2] {
        [
            self.grid.x_range_m[0] + gx * self.grid.cell_m,
            self.grid.y_range_m[0] + gy * self.grid.cell_m,
        ]
    }

    /// The 10-entry code of a box (sizes are clamped to ≥ 1 mm before the log).
    pub fn encode(&self, b: &Box3d) -> [f32; CODE_SIZE] {
        let [gx, gy] = self.to_grid(b.center.x, b.center.y);
        let ln = |v: f32| v.max(1e-3).ln();
        let [w, l, h] = b.size_wlh_m;
        let (s, c) = b.yaw_rad.sin_cos();
        [
            gx,
            gy,
            b.center.z,
            ln(w),
            ln(l),
            ln(h),
            s,
            c,
            b.velocity_mps[0],
            b.velocity_mps[1],
        ]
    }

    /// The box of a code (inverse of [`BoxCoder::encode`]; yaw = atan2(sin, cos)).
    pub fn decode(&self, code: &[f32; CODE_SIZE]) -> Box3d {
        let [x, y] = self.from_grid(code[0], code[1]);
        let size = [code[3].exp(), code[4].exp(), code[5].exp()];
        Box3d::new(Point3::new(x, y, code[2]), size, code[6].atan2(code[7])).with_velocity([code[8], code[9]])
    }
}

/// CenterNet's Gaussian radius (mmdet3d `gaussian_radius`) for a box of `height × width` cells.
pub fn gaussian_radius(height: f32, width: f32, min_overlap: f32) -> f32 {
    let (h, w, o) = (height as f64, width as f64, min_overlap as f64);
    let b1 = h + w;
    let c1 = w * h * (1.0 - o) / (1.0 + o);
    let r1 = (b1 + (b1 * b1 - 4.0 * c1).max(0.0).sqrt()) / 2.0;
    let b2 = 2.0 * (h + w);
    let c2 = (1.0 - o) * w * h;
    let r2 = (b2 + (b2 * b2 - 16.0 * c2).max(0.0).sqrt()) / 2.0;
    let a3 = 4.0 * o;
    let b3 = -2.0 * o * (h + w);
    let c3 = (o - 1.0) * w * h;
    let r3 = (b3 + (b3 * b3 - 4.0 * a3 * c3).max(0.0).sqrt()) / 2.0;
    r1.min(r2).min(r3) as f32
}

/// Radius used for a box footprint of `l × w` cells: `max(min_radius, floor(gaussian_radius))`.
pub fn heatmap_radius(length_cells: f32, width_cells: f32, min_overlap: f32, min_radius: usize) -> usize {
    let r = gaussian_radius(length_cells, width_cells, min_overlap)
        .max(0.0)
        .floor() as usize;
    r.max(min_radius)
}

/// Draws a Gaussian peak of value 1 at `(cx, cy)` into a `(nx, ny)` map with element-wise max
/// (mmdet3d `draw_heatmap_gaussian`: σ = (2r + 1) / 6). Cells outside the map are skipped.
pub fn draw_gaussian(heatmap: &mut [f32], nx: usize, ny: usize, cx: usize, cy: usize, radius: usize) {
    if cx >= nx || cy >= ny || heatmap.len() != nx * ny {
        return;
    }
    let sigma = (2 * radius + 1) as f32 / 6.0;
    let r = radius as isize;
    for dx in -r..=r {
        let ix = cx as isize + dx;
        if ix < 0 || ix >= nx as isize {
            continue;
        }
        for dy in -r..=r {
            let iy = cy as isize + dy;
            if iy < 0 || iy >= ny as isize {
                continue;
            }
            let g = (-((dx * dx + dy * dy) as f32) / (2.0 * sigma * sigma)).exp();
            if g < f32::EPSILON {
                continue;
            }
            let cell = &mut heatmap[ix as usize * ny + iy as usize];
            *cell = cell.max(g);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn coder() -> BoxCoder {
        BoxCoder {
            grid: OutGrid {
                x_range_m: [-51.2, 51.2],
                y_range_m: [-51.2, 51.2],
                cell_m: 0.8,
                nx: 128,
                ny: 128,
            },
        }
    }

    #[test]
    fn encode_decode_round_trip() {
        let b = Box3d::new(Point3::new(3.3, -7.1, -0.8), [1.9, 4.5, 1.6], 2.5).with_velocity([1.0, -2.0]);
        let d = coder().decode(&coder().encode(&b));
        assert!((d.center - b.center).norm() < 1e-4);
        assert!((d.yaw_rad - 2.5).abs() < 1e-5);
        for k in 0..3 {
            assert!((d.size_wlh_m[k] - b.size_wlh_m[k]).abs() < 1e-5);
        }
        assert_eq!(d.velocity_mps, b.velocity_mps);
        assert!((coder().encode(&b)[0] - (3.3 + 51.2) / 0.8).abs() < 1e-4);
    }

    #[test]
    fn gaussian_radius_reference() {
        // Python, mmdet3d's formulas: gaussian_radius((5.625, 2.375), 0.1) = 1.5343896 (r3),
        // gaussian_radius((10, 10), 0.1) = 4.3245553.
        assert!((gaussian_radius(5.625, 2.375, 0.1) - 1.534_389_6).abs() < 1e-5);
        assert!((gaussian_radius(10.0, 10.0, 0.1) - 4.324_555_3).abs() < 1e-5);
        assert_eq!(heatmap_radius(5.625, 2.375, 0.1, 2), 2);
        assert_eq!(heatmap_radius(10.0, 10.0, 0.1, 2), 4);
    }

    #[test]
    fn gaussian_peak_and_max() {
        let mut hm = vec![0f32; 8 * 8];
        draw_gaussian(&mut hm, 8, 8, 2, 3, 2);
        draw_gaussian(&mut hm, 8, 8, 7, 7, 2); // clipped at the border
        assert_eq!(hm[2 * 8 + 3], 1.0);
        assert_eq!(hm[7 * 8 + 7], 1.0);
        // σ = (2·2 + 1)/6, neighbour at distance 1: exp(-1 / (2σ²)) = 0.486752.
        assert!((hm[2 * 8 + 4] - 0.486_752).abs() < 1e-5);
        assert_eq!(hm.iter().filter(|&&v| v == 1.0).count(), 2);
    }
}
