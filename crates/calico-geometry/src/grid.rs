//! The bird's-eye-view grid: metric ranges, cell size, and the `[C, X, Y]` tensor layout of BEVFusion.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The index of one BEV cell: `ix` along x (first spatial tensor axis), `iy` along y (second).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct CellIdx {
    /// Index along x, `0..nx`.
    pub ix: usize,
    /// Index along y, `0..ny`.
    pub iy: usize,
}

/// The serialised form of a [`BevGrid`]: the three numbers a user writes in a config.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevGridSpec {
    /// `[x_min, x_max]` in metres.
    pub x_range_m: [f32; 2],
    /// `[y_min, y_max]` in metres.
    pub y_range_m: [f32; 2],
    /// Cell edge length in metres (square cells).
    pub cell_m: f32,
}

/// A validated BEV grid over `[x_min, x_max) x [y_min, y_max)` with square cells of `cell_m`.
///
/// Tensor layout is `[C, X, Y]` (as BEVFusion's `bev_pool`, sparse encoder and pillar scatter): the first spatial
/// axis is the x bin, the second the y bin, so the flat index of a cell is `ix * ny + iy`.
/// Cells are half-open: a point at exactly `x_max` is outside.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "BevGridSpec", into = "BevGridSpec")]
pub struct BevGrid {
    x_range_m: [f32; 2],
    y_range_m: [f32; 2],
    cell_m: f32,
    nx: usize,
    ny: usize,
}

impl TryFrom<BevGridSpec> for BevGrid {
    type Error = Error;
    fn try_from(spec: BevGridSpec) -> Result<Self> {
        BevGrid::new(spec.x_range_m, spec.y_range_m, spec.cell_m)
    }
}

impl From<BevGrid> for BevGridSpec {
    fn from(g: BevGrid) -> Self {
        BevGridSpec {
            x_range_m: g.x_range_m,
            y_range_m: g.y_range_m,
            cell_m: g.cell_m,
        }
    }
}

/// The number of cells along one axis, if `range` is a whole multiple of `cell_m` (relative tolerance 1e-4).
fn cells_along(range: [f32; 2], cell_m: f32) -> Option<usize> {
    let extent = range[1] as f64 - range[0] as f64;
    let n = extent / cell_m as f64;
    let rounded = n.round();
    if rounded < 1.0 || (n - rounded).abs() > 1e-4 * rounded.max(1.0) || rounded > 1e7 {
        return None;
    }
    Some(rounded as usize)
}

impl BevGrid {
    /// A grid over `x_range_m x y_range_m` with square cells of `cell_m`.
    ///
    /// Fails unless all values are finite, `cell_m > 0`, `min < max` on both axes, and each range holds a whole
    /// number of cells (at most 1e7 per axis).
    pub fn new(x_range_m: [f32; 2], y_range_m: [f32; 2], cell_m: f32) -> Result<Self> {
        let fail = |reason| Error::InvalidGrid {
            x_range_m,
            y_range_m,
            cell_m,
            reason,
        };
        let all = [x_range_m[0], x_range_m[1], y_range_m[0], y_range_m[1], cell_m];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(fail("non-finite value"));
        }
        if cell_m <= 0.0 {
            return Err(fail("cell size must be positive"));
        }
        if x_range_m[0] >= x_range_m[1] || y_range_m[0] >= y_range_m[1] {
            return Err(fail("range min must be below max"));
        }
        let nx =
            cells_along(x_range_m, cell_m).ok_or_else(|| fail("x range is not a whole number of cells"))?;
        let ny =
            cells_along(y_range_m, cell_m).ok_or_else(|| fail("y range is not a whole number of cells"))?;
        Ok(BevGrid {
            x_range_m,
            y_range_m,
            cell_m,
            nx,
            ny,
        })
    }

    /// BEVFusion map segmentation target: `[-50, 50] m` on both axes at 0.5 m, 200 x 200 cells.
    pub fn bevfusion_map() -> Self {
        BevGrid {
            x_range_m: [-50.0, 50.0],
            y_range_m: [-50.0, 50.0],
            cell_m: 0.5,
            nx: 200,
            ny: 200,
        }
    }

    /// BEVFusion VoxelNet 0.075 m BEV at stride 8: `[-54, 54] m` at 0.6 m, 180 x 180 cells.
    pub fn bevfusion_voxel0075() -> Self {
        BevGrid {
            x_range_m: [-54.0, 54.0],
            y_range_m: [-54.0, 54.0],
            cell_m: 0.6,
            nx: 180,
            ny: 180,
        }
    }

    /// BEVFusion default camera BEV after the LSS downsample: `[-51.2, 51.2] m` at 0.8 m, 128 x 128 cells.
    pub fn bevfusion_camera() -> Self {
        BevGrid {
            x_range_m: [-51.2, 51.2],
            y_range_m: [-51.2, 51.2],
            cell_m: 0.8,
            nx: 128,
            ny: 128,
        }
    }

    /// The same extent with cells `factor` times larger (a backbone stride); fails if it does not divide.
    pub fn downsampled(&self, factor: usize) -> Result<Self> {
        BevGrid::new(self.x_range_m, self.y_range_m, self.cell_m * factor as f32)
    }

    /// `[x_min, x_max]` in metres.
    pub fn x_range_m(&self) -> [f32; 2] {
        self.x_range_m
    }

    /// `[y_min, y_max]` in metres.
    pub fn y_range_m(&self) -> [f32; 2] {
        self.y_range_m
    }

    /// Cell edge length in metres.
    pub fn cell_m(&self) -> f32 {
        self.cell_m
    }

    /// Number of cells along x (first spatial tensor axis).
    pub fn nx(&self) -> usize {
        self.nx
    }

    /// Number of cells along y (second spatial tensor axis).
    pub fn ny(&self) -> usize {
        self.ny
    }

    /// `[nx, ny]`, the spatial shape of a `[C, X, Y]` tensor.
    pub fn dims(&self) -> [usize; 2] {
        [self.nx, self.ny]
    }

    /// The full tensor shape `[channels, nx, ny]`.
    pub fn shape_cxy(&self, channels: usize) -> [usize; 3] {
        [channels, self.nx, self.ny]
    }

    /// Number of cells, `nx * ny`.
    pub fn num_cells(&self) -> usize {
        self.nx * self.ny
    }

    /// The spec this grid was built from.
    pub fn spec(&self) -> BevGridSpec {
        (*self).into()
    }

    /// The cell holding the point `(x_m, y_m)`, or `None` outside the grid (or for NaN).
    #[inline]
    pub fn cell_of(&self, x_m: f32, y_m: f32) -> Option<CellIdx> {
        let fx = (x_m as f64 - self.x_range_m[0] as f64) / self.cell_m as f64;
        let fy = (y_m as f64 - self.y_range_m[0] as f64) / self.cell_m as f64;
        // `!(a >= b)` also rejects NaN.
        if !(fx >= 0.0 && fy >= 0.0) {
            return None;
        }
        let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
        (ix < self.nx && iy < self.ny).then_some(CellIdx { ix, iy })
    }

    /// The metric centre `[x_m, y_m]` of a cell (any index, also outside the grid).
    #[inline]
    pub fn center_of(&self, cell: CellIdx) -> [f32; 2] {
        let c = self.cell_m as f64;
        [
            (self.x_range_m[0] as f64 + (cell.ix as f64 + 0.5) * c) as f32,
            (self.y_range_m[0] as f64 + (cell.iy as f64 + 0.5) * c) as f32,
        ]
    }

    /// Whether `(x_m, y_m)` lies in the grid.
    pub fn contains(&self, x_m: f32, y_m: f32) -> bool {
        self.cell_of(x_m, y_m).is_some()
    }

    /// The flat index `ix * ny + iy` of a cell in a `[C, X, Y]` tensor (within one channel), or `None` outside.
    #[inline]
    pub fn flat_index(&self, cell: CellIdx) -> Option<usize> {
        (cell.ix < self.nx && cell.iy < self.ny).then_some(cell.ix * self.ny + cell.iy)
    }

    /// The cell of a flat index, the inverse of [`BevGrid::flat_index`].
    pub fn cell_from_flat(&self, flat: usize) -> Option<CellIdx> {
        (flat < self.num_cells()).then(|| CellIdx {
            ix: flat / self.ny,
            iy: flat % self.ny,
        })
    }

    /// Continuous cell-centre coordinates `[u, v]` for bilinear sampling of a `[C, X, Y]` tensor:
    /// `u = (x - x_min) / cell - 0.5`, `v = (y - y_min) / cell - 0.5`, so the centre of cell `(i, j)` is
    /// exactly `(i, j)`. Not clamped: callers treat samples outside `[0, nx-1] x [0, ny-1]` as they need.
    #[inline]
    pub fn continuous_coords(&self, x_m: f32, y_m: f32) -> [f32; 2] {
        [
            ((x_m as f64 - self.x_range_m[0] as f64) / self.cell_m as f64 - 0.5) as f32,
            ((y_m as f64 - self.y_range_m[0] as f64) / self.cell_m as f64 - 0.5) as f32,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_match_new() {
        for g in [
            BevGrid::bevfusion_map(),
            BevGrid::bevfusion_voxel0075(),
            BevGrid::bevfusion_camera(),
        ] {
            assert_eq!(BevGrid::new(g.x_range_m(), g.y_range_m(), g.cell_m()).unwrap(), g);
        }
        assert_eq!(BevGrid::bevfusion_voxel0075().dims(), [180, 180]);
        let fine = BevGrid::new([-54.0, 54.0], [-54.0, 54.0], 0.075).unwrap();
        assert_eq!(fine.dims(), [1440, 1440]);
        assert_eq!(fine.downsampled(8).unwrap().dims(), [180, 180]);
    }

    #[test]
    fn refuses_bad_grids() {
        assert!(BevGrid::new([0.0, 1.0], [0.0, 1.0], 0.3).is_err());
        assert!(BevGrid::new([1.0, 0.0], [0.0, 1.0], 0.5).is_err());
        assert!(BevGrid::new([0.0, 1.0], [0.0, 1.0], 0.0).is_err());
        assert!(BevGrid::new([0.0, 1.0], [0.0, f32::NAN], 0.5).is_err());
        assert!(BevGrid::new([0.0, 1.0], [0.0, 2.0], -0.5).is_err());
    }

    #[test]
    fn cells_layout_and_edges() {
        let g = BevGrid::new([-2.0, 2.0], [0.0, 3.0], 1.0).unwrap();
        assert_eq!(g.dims(), [4, 3]);
        assert_eq!(g.cell_of(-2.0, 0.0), Some(CellIdx { ix: 0, iy: 0 }));
        assert_eq!(g.cell_of(1.99, 2.99), Some(CellIdx { ix: 3, iy: 2 }));
        assert_eq!(g.cell_of(2.0, 1.0), None);
        assert_eq!(g.cell_of(-2.001, 1.0), None);
        assert_eq!(g.cell_of(f32::NAN, 1.0), None);
        assert_eq!(g.flat_index(CellIdx { ix: 1, iy: 2 }), Some(5));
        assert_eq!(g.cell_from_flat(5), Some(CellIdx { ix: 1, iy: 2 }));
        assert_eq!(g.flat_index(CellIdx { ix: 4, iy: 0 }), None);
        assert_eq!(g.center_of(CellIdx { ix: 0, iy: 0 }), [-1.5, 0.5]);
        assert_eq!(g.continuous_coords(-1.5, 0.5), [0.0, 0.0]);
        assert_eq!(g.continuous_coords(-2.0, 0.0), [-0.5, -0.5]);
        assert_eq!(g.shape_cxy(64), [64, 4, 3]);
    }

    #[test]
    fn serde_validates() {
        let g: BevGrid =
            serde_json::from_str(r#"{"x_range_m":[-50,50],"y_range_m":[-50,50],"cell_m":0.5}"#).unwrap();
        assert_eq!(g, BevGrid::bevfusion_map());
        assert!(
            serde_json::from_str::<BevGrid>(r#"{"x_range_m":[-50,50],"y_range_m":[-50,50],"cell_m":0.3}"#)
                .is_err()
        );
        assert!(
            serde_json::from_str::<BevGrid>(r#"{"x_range_m":[0,1],"y_range_m":[0,1],"cell_m":0.5,"z":1}"#)
                .is_err()
        );
        let back: BevGrid = serde_json::from_str(&serde_json::to_string(&g).unwrap()).unwrap();
        assert_eq!(back, g);
    }
}
