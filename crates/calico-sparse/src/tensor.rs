//! [`SparseTensor`]: features `[N, C]` on active sites, and its dense view.

use std::sync::Arc;

use candle_core::Tensor;

use crate::sites::Sites;
use crate::{Error, Result};

/// Features `[N, C]` (a candle tensor, one row per site) on the active [`Sites`] of a grid.
#[derive(Debug, Clone)]
pub struct SparseTensor {
    features: Tensor,
    sites: Arc<Sites>,
}

impl SparseTensor {
    /// Features on shared sites; an error when the rows do not match the sites.
    pub fn new(features: Tensor, sites: Arc<Sites>) -> Result<Self> {
        let (rows, _) = features.dims2()?;
        if rows != sites.len() {
            return Err(Error::Shape(format!(
                "{rows} feature rows for {} sites",
                sites.len()
            )));
        }
        Ok(SparseTensor { features, sites })
    }

    /// Features on the sites `coords` (`(batch, d0, d1, d2)`, distinct, in any order) of a grid.
    pub fn from_coords(
        features: Tensor,
        coords: Vec<[i32; 4]>,
        spatial_shape: [usize; 3],
        batch_size: usize,
    ) -> Result<Self> {
        Self::new(features, Arc::new(Sites::new(coords, spatial_shape, batch_size)?))
    }

    /// The features `[N, C]`.
    pub fn features(&self) -> &Tensor {
        &self.features
    }

    /// The active sites.
    pub fn sites(&self) -> &Arc<Sites> {
        &self.sites
    }

    /// The number of channels `C`.
    pub fn channels(&self) -> usize {
        self.features.dims().get(1).copied().unwrap_or(0)
    }

    /// The same sites with other features (after a batch norm or an activation, a residual sum).
    pub fn with_features(&self, features: Tensor) -> Result<Self> {
        Self::new(features, self.sites.clone())
    }

    /// The dense tensor `[B, C, d0, d1, d2]`, zero off the active sites (differentiable: an `index_add`).
    pub fn dense(&self) -> Result<Tensor> {
        let [d0, d1, d2] = self.sites.spatial_shape();
        let b = self.sites.batch_size();
        let cells = b * d0 * d1 * d2;
        if cells > u32::MAX as usize {
            return Err(Error::Shape(format!(
                "a dense grid of {cells} cells is too large"
            )));
        }
        let keys: Vec<u32> = self
            .sites
            .coords()
            .iter()
            .map(|&c| self.sites.key(c) as u32)
            .collect();
        let (n, c) = (keys.len(), self.channels());
        let dev = self.features.device();
        let grid = Tensor::zeros((c, cells), self.features.dtype(), dev)?;
        let grid = if n == 0 {
            grid
        } else {
            let idx = Tensor::from_vec(keys, n, dev)?;
            grid.index_add(&idx, &self.features.t()?.contiguous()?, 1)?
        };
        Ok(grid.reshape((c, b, d0, d1, d2))?.transpose(0, 1)?.contiguous()?)
    }
}
