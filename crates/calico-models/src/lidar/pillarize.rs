//! Pillarisation and PointPillars point decoration (Lang et al., "PointPillars: Fast Encoders for
//! Object Detection from Point Clouds", CVPR 2019; BEVFusion `voxelize` with `max_num_points` and
//! `max_voxels`, `PillarFeatureNet` decoration).
//!
//! Runs on the CPU on plain slices: the input points carry no gradient, so no tensor op is needed
//! until the decorated pillars are handed to [`super::PillarFeatureNet`].

use calico_geometry::{BevGrid, CellIdx};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Number of raw point channels: x, y, z (m, LiDAR frame), intensity, time lag (s).
pub const POINT_DIMS: usize = 5;
/// Channels after decoration: raw 5 + offset to the pillar's point mean (3) + offset to the pillar
/// centre in x, y (2), as BEVFusion's `PillarFeatureNet(with_cluster_center, with_voxel_center)`.
pub const DECORATED_DIMS: usize = POINT_DIMS + 5;

/// Pillar grid and capacity limits (BEVFusion `voxelize` settings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PillarConfig {
    /// `[min, max)` of x in metres.
    pub x_range_m: [f32; 2],
    /// `[min, max)` of y in metres.
    pub y_range_m: [f32; 2],
    /// `[min, max)` of z in metres; points outside are dropped.
    pub z_range_m: [f32; 2],
    /// Pillar edge length in metres (x and y).
    pub pillar_m: f32,
    /// Points kept per pillar (first come, first kept).
    pub max_points_per_pillar: usize,
    /// Pillars kept per sample (in order of their first point).
    pub max_pillars: usize,
}

impl PillarConfig {
    /// BEVFusion PointPillars (nuScenes): ±51.2 m, z [-5, 3], 0.2 m pillars (512×512), 20 points,
    /// 30 000 pillars (the training value).
    pub fn nuscenes() -> Self {
        Self {
            x_range_m: [-51.2, 51.2],
            y_range_m: [-51.2, 51.2],
            z_range_m: [-5.0, 3.0],
            pillar_m: 0.2,
            max_points_per_pillar: 20,
            max_pillars: 30_000,
        }
    }

    /// Small preset: ±51.2 m, 0.8 m pillars (128×128), 16 points, 8 000 pillars.
    pub fn tiny() -> Self {
        Self {
            x_range_m: [-51.2, 51.2],
            y_range_m: [-51.2, 51.2],
            z_range_m: [-5.0, 3.0],
            pillar_m: 0.8,
            max_points_per_pillar: 16,
            max_pillars: 8_000,
        }
    }

    /// Grid size `(nx, ny)` in pillars (0 × 0 for an invalid grid).
    pub fn grid_dims(&self) -> (usize, usize) {
        self.bev_grid().map(|g| (g.nx(), g.ny())).unwrap_or((0, 0))
    }

    /// The pillar grid as a [`BevGrid`] (`[C, X, Y]` layout, flat index `ix·ny + iy`).
    pub fn bev_grid(&self) -> Result<BevGrid> {
        Ok(BevGrid::new(self.x_range_m, self.y_range_m, self.pillar_m)?)
    }

    /// Checks ranges, pillar size and capacities.
    pub fn validate(&self) -> Result<()> {
        let ok_range = |r: [f32; 2]| r[0].is_finite() && r[1].is_finite() && r[1] > r[0];
        if !(ok_range(self.x_range_m) && ok_range(self.y_range_m) && ok_range(self.z_range_m)) {
            return Err(Error::InvalidArgument(format!(
                "pillar config: empty or non-finite range x {:?} y {:?} z {:?}",
                self.x_range_m, self.y_range_m, self.z_range_m
            )));
        }
        if !(self.pillar_m.is_finite() && self.pillar_m > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "pillar config: pillar_m {} must be > 0",
                self.pillar_m
            )));
        }
        if self.max_points_per_pillar == 0 || self.max_pillars == 0 {
            return Err(Error::InvalidArgument("pillar config: zero capacity".into()));
        }
        let grid = self.bev_grid()?;
        let (nx, ny) = (grid.nx(), grid.ny());
        if nx == 0 || ny == 0 || nx * ny > u32::MAX as usize {
            return Err(Error::InvalidArgument(format!(
                "pillar config: grid {nx}x{ny} out of range"
            )));
        }
        Ok(())
    }
}

/// The decorated pillars of one sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Pillars {
    /// `(num_pillars · max_points · DECORATED_DIMS)` row-major features, padded slots zero.
    pub features: Vec<f32>,
    /// `(num_pillars · max_points)`: 1 for real points, 0 for padding.
    pub mask: Vec<f32>,
    /// Grid cell `(ix, iy)` of each pillar.
    pub cells: Vec<(usize, usize)>,
    /// Points kept in each pillar.
    pub counts: Vec<usize>,
}

impl Pillars {
    /// Number of non-empty pillars.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// `true` when no point fell in range.
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }
}

/// Which points the hard voxelisation keeps, pillar by pillar.
struct Selection {
    grid: BevGrid,
    cells: Vec<(usize, usize)>,
    counts: Vec<usize>,
    /// `(pillar, slot)` → point index, `max_points_per_pillar` slots per pillar.
    members: Vec<u32>,
}

fn select(cfg: &PillarConfig, points: &[[f32; POINT_DIMS]]) -> Result<Selection> {
    cfg.validate()?;
    let grid = cfg.bev_grid()?;
    let ny = grid.ny();
    let z = cfg.z_range_m;
    let m = cfg.max_points_per_pillar;
    // Dense cell → pillar lookup, u32::MAX = none. Bounded by the validated grid size.
    let mut lookup: Vec<u32> = vec![u32::MAX; grid.nx() * ny];
    let mut cells = Vec::new();
    let mut members: Vec<u32> = Vec::new();
    let mut counts: Vec<usize> = Vec::new();
    for (i, p) in points.iter().enumerate() {
        // `!(a >= b)` also drops NaN.
        if !(p[2] >= z[0] && p[2] < z[1]) {
            continue;
        }
        let Some(CellIdx { ix, iy }) = grid.cell_of(p[0], p[1]) else {
            continue;
        };
        let slot = &mut lookup[ix * ny + iy];
        if *slot == u32::MAX {
            if cells.len() >= cfg.max_pillars {
                continue;
            }
            *slot = cells.len() as u32;
            cells.push((ix, iy));
            counts.push(0);
            members.resize(members.len() + m, 0);
        }
        let pid = *slot as usize;
        if counts[pid] < m {
            members[pid * m + counts[pid]] = i as u32;
            counts[pid] += 1;
        }
    }
    Ok(Selection {
        grid,
        cells,
        counts,
        members,
    })
}

/// For every point, whether [`pillarize`] keeps it (the same selection rule: out of range, beyond
/// `max_pillars` or beyond a pillar's first `max_points_per_pillar` points means dropped).
///
/// ```
/// use calico_models::lidar::{PillarConfig, kept_points};
/// let mut cfg = PillarConfig::tiny();
/// cfg.max_points_per_pillar = 2;
/// let p = [1.0, 1.0, 0.0, 0.0, 0.0];
/// assert_eq!(kept_points(&cfg, &[p, p, p]).unwrap(), vec![true, true, false]);
/// ```
pub fn kept_points(cfg: &PillarConfig, points: &[[f32; POINT_DIMS]]) -> Result<Vec<bool>> {
    let sel = select(cfg, points)?;
    let m = cfg.max_points_per_pillar;
    let mut kept = vec![false; points.len()];
    for (pid, &count) in sel.counts.iter().enumerate() {
        for &j in &sel.members[pid * m..pid * m + count] {
            kept[j as usize] = true;
        }
    }
    Ok(kept)
}

/// Groups points into pillars and decorates them; deterministic for a given point order.
///
/// Cells follow `calico_geometry::BevGrid::cell_of`; z must lie in `[z_min, z_max)`.
///
/// Selection rule (mmcv hard voxelisation): points are visited in input order; a pillar is created
/// at its first point while fewer than `max_pillars` exist; a pillar keeps its first
/// `max_points_per_pillar` points; everything else is dropped.
pub fn pillarize(cfg: &PillarConfig, points: &[[f32; POINT_DIMS]]) -> Result<Pillars> {
    let Selection {
        grid,
        cells,
        counts,
        members,
    } = select(cfg, points)?;
    let m = cfg.max_points_per_pillar;
    let n = cells.len();
    let mut features = vec![0f32; n * m * DECORATED_DIMS];
    let mut mask = vec![0f32; n * m];
    for pid in 0..n {
        let count = counts[pid];
        let idx = &members[pid * m..pid * m + count];
        let mut mean = [0f32; 3];
        for &j in idx {
            for (d, md) in mean.iter_mut().enumerate() {
                *md += points[j as usize][d];
            }
        }
        mean.iter_mut().for_each(|v| *v /= count as f32);
        let (ix, iy) = cells[pid];
        let [cx, cy] = grid.center_of(CellIdx { ix, iy });
        for (k, &j) in idx.iter().enumerate() {
            let p = &points[j as usize];
            let row = &mut features[(pid * m + k) * DECORATED_DIMS..(pid * m + k + 1) * DECORATED_DIMS];
            row[..POINT_DIMS].copy_from_slice(p);
            row[5] = p[0] - mean[0];
            row[6] = p[1] - mean[1];
            row[7] = p[2] - mean[2];
            row[8] = p[0] - cx;
            row[9] = p[1] - cy;
            mask[pid * m + k] = 1.0;
        }
    }
    Ok(Pillars {
        features,
        mask,
        cells,
        counts,
    })
}

/// Decorated points of a batch as tensors, grouped by pillar, plus where each pillar goes.
///
/// Only the kept points are stored (no padding to `max_points_per_pillar`): the PillarFeatureNet
/// runs on real points and reduces each pillar with a segment max (as mmdet3d's dynamic pillar
/// encoder), so its batch-norm statistics are not diluted by padded zeros.
#[derive(Debug, Clone)]
pub struct PillarBatch {
    /// `(n_points, DECORATED_DIMS)` decorated points; the points of pillar `p` are rows
    /// `offsets[p]..offsets[p + 1]`.
    pub features: Tensor,
    /// Row offsets of the pillars, `num_pillars + 1` entries (first 0, last `n_points`).
    pub offsets: Vec<usize>,
    /// `(n_points,)` u32: the (batch-global) pillar of every point.
    pub point_pillar: Tensor,
    /// Per sample: `(first_pillar, num_pillars, flat cell index ix·ny + iy as u32 tensor)`.
    pub samples: Vec<(usize, usize, Tensor)>,
    /// Grid `(nx, ny)`.
    pub grid: (usize, usize),
}

impl PillarBatch {
    /// Pillarises every sample and stacks the points of all pillars.
    pub fn new(cfg: &PillarConfig, batch: &[&[[f32; POINT_DIMS]]], dev: &Device) -> Result<Self> {
        let grid = cfg.grid_dims();
        let m = cfg.max_points_per_pillar;
        let mut features = Vec::new();
        let mut offsets = vec![0usize];
        let mut point_pillar: Vec<u32> = Vec::new();
        let mut samples = Vec::with_capacity(batch.len());
        let mut first = 0;
        for points in batch {
            let p = pillarize(cfg, points)?;
            let flat: Vec<u32> = p
                .cells
                .iter()
                .map(|&(ix, iy)| (ix * grid.1 + iy) as u32)
                .collect();
            let n = p.len();
            samples.push((first, n, Tensor::from_vec(flat, n, dev)?));
            for (pid, &count) in p.counts.iter().enumerate() {
                let rows = &p.features[pid * m * DECORATED_DIMS..(pid * m + count) * DECORATED_DIMS];
                features.extend_from_slice(rows);
                point_pillar.extend(std::iter::repeat_n((first + pid) as u32, count));
                offsets.push(point_pillar.len());
            }
            first += n;
        }
        let n_points = point_pillar.len();
        let features = Tensor::from_vec(features, (n_points, DECORATED_DIMS), dev)?;
        let point_pillar = Tensor::from_vec(point_pillar, n_points, dev)?;
        Ok(Self {
            features,
            offsets,
            point_pillar,
            samples,
            grid,
        })
    }

    /// Total number of pillars in the batch.
    pub fn num_pillars(&self) -> usize {
        self.offsets.len() - 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> PillarConfig {
        PillarConfig {
            x_range_m: [-2.0, 2.0],
            y_range_m: [-2.0, 2.0],
            z_range_m: [-1.0, 1.0],
            pillar_m: 1.0,
            max_points_per_pillar: 2,
            max_pillars: 2,
        }
    }

    #[test]
    fn capacities_and_decoration() -> Result<()> {
        let pts = [
            [0.5, 0.5, 0.0, 1.0, 0.0],  // pillar A (2, 2)
            [0.7, 0.1, 0.5, 1.0, 0.0],  // pillar A
            [0.2, 0.2, 0.0, 1.0, 0.0],  // pillar A, over capacity: dropped
            [-1.5, 1.5, 0.0, 1.0, 0.0], // pillar B (0, 3)
            [1.5, -1.5, 0.0, 1.0, 0.0], // third pillar: over max_pillars
            [5.0, 0.0, 0.0, 1.0, 0.0],  // out of range
            [0.5, 0.5, 2.0, 1.0, 0.0],  // z out of range
        ];
        let p = pillarize(&cfg(), &pts)?;
        assert_eq!(p.cells, vec![(2, 2), (0, 3)]);
        assert_eq!(p.counts, vec![2, 1]);
        assert_eq!(p.mask, vec![1.0, 1.0, 1.0, 0.0]);
        let row1 = &p.features[DECORATED_DIMS..2 * DECORATED_DIMS];
        // Cluster offset: x - mean(0.5, 0.7) = 0.1; centre offset: 0.7 - 0.5 = 0.2.
        assert!((row1[5] - 0.1).abs() < 1e-6 && (row1[8] - 0.2).abs() < 1e-6);
        assert!((row1[9] - (0.1 - 0.5)).abs() < 1e-6);
        assert!(p.features[3 * DECORATED_DIMS..].iter().all(|&v| v == 0.0));
        Ok(())
    }

    #[test]
    fn rejects_bad_config() {
        let mut c = cfg();
        c.pillar_m = 0.0;
        assert!(pillarize(&c, &[]).is_err());
    }
}
