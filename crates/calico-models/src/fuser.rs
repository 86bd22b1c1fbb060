//! ConvFuser: concatenate the camera and LiDAR BEV maps and mix them with a 3×3 conv
//! (BEVFusion `fusers/conv.py`, Liu et al., "BEVFusion", ICRA 2023).

use candle_core::Tensor;
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::lidar::ConvBnRelu;
use crate::{Error, Result};

/// ConvFuser configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvFuserConfig {
    /// Channels of each input, in concatenation order (camera first, then LiDAR, as BEVFusion).
    pub in_channels: Vec<usize>,
    /// Output channels.
    pub out_channels: usize,
}

impl ConvFuserConfig {
    /// BEVFusion: camera 80 + LiDAR 256 → 256 (spec §2.4).
    pub fn nuscenes() -> Self {
        Self {
            in_channels: vec![80, 256],
            out_channels: 256,
        }
    }
}

/// `cat → Conv3×3 (no bias) → BN → ReLU`; parameters `fuser.0.weight`, `fuser.1.*`.
#[derive(Debug, Clone)]
pub struct ConvFuser {
    block: ConvBnRelu,
    in_channels: Vec<usize>,
}

impl ConvFuser {
    /// Builds the fuser under `vb` (normally `fuser`).
    pub fn new(cfg: &ConvFuserConfig, vb: VarBuilder) -> Result<Self> {
        let c_in: usize = cfg.in_channels.iter().sum();
        if c_in == 0 || cfg.out_channels == 0 {
            return Err(Error::InvalidArgument(format!(
                "conv fuser: channels {:?} -> {} must be non-zero",
                cfg.in_channels, cfg.out_channels
            )));
        }
        let conv_cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let block = ConvBnRelu::new(c_in, cfg.out_channels, 3, conv_cfg, vb.pp(0), vb.pp(1))?;
        Ok(Self {
            block,
            in_channels: cfg.in_channels.clone(),
        })
    }

    /// Fuses BEV maps that share one grid.
    ///
    /// # Shapes
    /// - `inputs[i]`: `(b, in_channels[i], nx, ny)`
    /// - output: `(b, out_channels, nx, ny)`
    pub fn forward_t(&self, inputs: &[&Tensor], train: bool) -> Result<Tensor> {
        if inputs.len() != self.in_channels.len() {
            return Err(Error::InvalidArgument(format!(
                "conv fuser: expected {} inputs, got {}",
                self.in_channels.len(),
                inputs.len()
            )));
        }
        for (x, &c) in inputs.iter().zip(&self.in_channels) {
            if x.dim(1)? != c {
                return Err(Error::InvalidArgument(format!(
                    "conv fuser: input shape {:?} has not {c} channels",
                    x.dims()
                )));
            }
        }
        let x = Tensor::cat(inputs, 1)?; // (b, Σ c_i, nx, ny)
        self.block.forward_t(&x, train)
    }
}
