//! LSS frustum, voxel indices of the lifted frustum points, and BEV pooling by `index_add`.
//!
//! The frustum geometry depends only on calibration and augmentation, never on network outputs, so
//! the voxel index of every frustum point is computed once per batch on the CPU (plain f64 math,
//! parallel over samples x cameras) and handed to candle as a `u32` tensor. Pooling is then a single
//! differentiable `index_add` along the point axis of a channel-last `(points, c)` feature matrix:
//! no per-point loop ever touches tensor data, and duplicates accumulate (no sort, no cumsum).
//! Out-of-range points go to one extra "dropped" row that is cut off afterwards. This is the
//! composed (reference, off-CPU) path; on the CPU `LssTransform` uses the fused lift + pool op of
//! `lift_pool.rs`, which never materialises the `(points, c)` matrix.

use candle_core::Tensor;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::geometry::CameraGeometry;
use crate::{Error, Result};

/// The voxel grid the frustum points are pooled into (BEVFusion's `xbound/ybound/zbound`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoolGrid {
    /// `[lower, upper, step]` along x, metres.
    pub x_bound_m: [f64; 3],
    /// `[lower, upper, step]` along y, metres.
    pub y_bound_m: [f64; 3],
    /// `[lower, upper, step]` along z, metres (one bin collapses z).
    pub z_bound_m: [f64; 3],
}

fn bins(bound: [f64; 3], what: &str) -> Result<usize> {
    let [lo, hi, step] = bound;
    let n = ((hi - lo) / step).round();
    if !(step > 0.0 && hi > lo && n >= 1.0 && n < u32::MAX as f64) {
        return Err(Error::InvalidArgument(format!(
            "pool grid: {what} bound {bound:?} invalid"
        )));
    }
    Ok(n as usize)
}

impl PoolGrid {
    /// Bins along x, y, z.
    pub fn dims(&self) -> Result<[usize; 3]> {
        Ok([
            bins(self.x_bound_m, "x")?,
            bins(self.y_bound_m, "y")?,
            bins(self.z_bound_m, "z")?,
        ])
    }

    /// The `(ix, iy, iz)` voxel of a point (floor; `None` outside the grid).
    ///
    /// BEVFusion truncates with `.long()`, which also keeps points up to one cell *below* the lower
    /// bound in cell 0; flooring drops them, consistently with the LiDAR branch's `BevGrid::cell_of`.
    pub fn voxel_of(&self, p: [f64; 3], dims: [usize; 3]) -> Option<[usize; 3]> {
        let mut out = [0usize; 3];
        for (axis, bound) in [self.x_bound_m, self.y_bound_m, self.z_bound_m]
            .iter()
            .enumerate()
        {
            let f = ((p[axis] - bound[0]) / bound[2]).floor();
            if !(f >= 0.0 && f < dims[axis] as f64) {
                return None;
            }
            out[axis] = f as usize;
        }
        Some(out)
    }
}

/// The LSS frustum: `D` depth bins x an `fh x fw` pixel grid spanning the augmented image.
#[derive(Debug, Clone, PartialEq)]
pub struct Frustum {
    /// Depth of each bin, metres (`arange(lower, upper, step)`).
    pub depths_m: Vec<f64>,
    /// Pixel row of each feature row (`linspace(0, H - 1, fh)`).
    pub v_px: Vec<f64>,
    /// Pixel column of each feature column (`linspace(0, W - 1, fw)`).
    pub u_px: Vec<f64>,
}

fn linspace(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    match n {
        1 => vec![lo],
        _ => (0..n)
            .map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64)
            .collect(),
    }
}

impl Frustum {
    /// BEVFusion's `create_frustum` for an `image_hw_px` image, an `feature_hw` map and `dbound_m`.
    pub fn new(image_hw_px: [usize; 2], feature_hw: [usize; 2], dbound_m: [f64; 3]) -> Result<Self> {
        let [lo, hi, step] = dbound_m;
        if !(step > 0.0 && hi > lo && lo > 0.0) || feature_hw.contains(&0) || image_hw_px.contains(&0) {
            return Err(Error::InvalidArgument(format!(
                "frustum: dbound {dbound_m:?}, image {image_hw_px:?}, features {feature_hw:?} invalid"
            )));
        }
        let n = ((hi - lo) / step - 1e-9).ceil() as usize; // torch.arange length
        let depths_m = (0..n).map(|i| lo + step * i as f64).collect();
        let v_px = linspace(0.0, image_hw_px[0] as f64 - 1.0, feature_hw[0]);
        let u_px = linspace(0.0, image_hw_px[1] as f64 - 1.0, feature_hw[1]);
        Ok(Self { depths_m, v_px, u_px })
    }

    /// Number of depth bins `D`.
    pub fn depth_bins(&self) -> usize {
        self.depths_m.len()
    }

    /// Points per camera, `D * fh * fw`.
    pub fn len(&self) -> usize {
        self.depths_m.len() * self.v_px.len() * self.u_px.len()
    }

    /// Whether the frustum is empty (never, for a frustum built by [`Frustum::new`]).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Voxel indices of every frustum point of a batch, ready for [`bev_pool`].
#[derive(Debug, Clone)]
pub struct FrustumIndices {
    /// Per point, in `(b, n, d, h, w)` order: `((b * nz + iz) * nx + ix) * ny + iy`, or
    /// `n_voxels` for a point outside the grid.
    pub voxel: Vec<u32>,
    /// `b * nz * nx * ny`.
    pub n_voxels: usize,
    /// Points inside the grid.
    pub kept: usize,
}

/// Lifts every frustum point of every camera of `geometry` and returns its voxel index.
pub fn frustum_indices(
    frustum: &Frustum,
    grid: &PoolGrid,
    geometry: &CameraGeometry,
) -> Result<FrustumIndices> {
    let dims = grid.dims()?;
    let per_sample = dims[0] * dims[1] * dims[2];
    let n_voxels = per_sample * geometry.samples.len();
    if n_voxels >= u32::MAX as usize {
        return Err(Error::InvalidArgument(format!(
            "bev pool: {n_voxels} voxels overflow u32 indices"
        )));
    }
    let jobs: Vec<(usize, usize)> = geometry
        .samples
        .iter()
        .enumerate()
        .flat_map(|(b, s)| (0..s.cameras.len()).map(move |n| (b, n)))
        .collect();
    let per_cam: Vec<Vec<u32>> = jobs
        .par_iter()
        .map(|&(b, n)| {
            let sample = &geometry.samples[b];
            let lift = sample.cameras[n].lift_matrices()?;
            let aug = sample.lidar_aug_from_lidar;
            let mut out = Vec::with_capacity(frustum.len());
            for &d in &frustum.depths_m {
                for &v in &frustum.v_px {
                    for &u in &frustum.u_px {
                        let p = aug.transform_point(&lift.lift(u, v, d).into());
                        let idx = match grid.voxel_of([p.x, p.y, p.z], dims) {
                            Some([ix, iy, iz]) => b * per_sample + (iz * dims[0] + ix) * dims[1] + iy,
                            None => n_voxels,
                        };
                        out.push(idx as u32);
                    }
                }
            }
            Ok(out)
        })
        .collect::<Result<_>>()?;
    let voxel: Vec<u32> = per_cam.concat();
    let kept = voxel.iter().filter(|&&i| (i as usize) < n_voxels).count();
    Ok(FrustumIndices {
        voxel,
        n_voxels,
        kept,
    })
}

/// Sums the rows of `features` into their voxels.
///
/// Channel-last on purpose: candle's `index_add` along dim 0 adds contiguous rows, faster per element
/// than along dim 1 of a channel-first matrix.
///
/// # Shapes
/// `features: (points, c)`, `voxel: (points,)` u32 with values `<= n_voxels` -> `(n_voxels, c)`
/// (rows whose index equals `n_voxels` are dropped).
pub fn bev_pool(features: &Tensor, voxel: &Tensor, n_voxels: usize) -> Result<Tensor> {
    let (p, c) = features.dims2()?;
    if voxel.dims1()? != p {
        return Err(Error::LengthMismatch {
            what: "bev pool voxel indices",
            expected: p,
            got: voxel.dims1()?,
        });
    }
    let acc = Tensor::zeros((n_voxels + 1, c), features.dtype(), features.device())?;
    let acc = acc.index_add(voxel, features, 0)?; // (n_voxels + 1, c)
    Ok(acc.narrow(0, 0, n_voxels)?)
}
