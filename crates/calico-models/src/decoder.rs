//! The post-fusion BEV decoder: SECOND backbone + SECONDFPN neck (BEVFusion `decoder`, docs/method.md §2.4).
//!
//! Parameter paths: `decoder.backbone.blocks.*`, `decoder.neck.deblocks.*`.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::Result;
use crate::lidar::{BevBackbone, BevBackboneConfig, SecondConfig, SecondFpnConfig};

/// Decoder configuration: the same SECOND + SECONDFPN pair the LiDAR encoder uses.
pub type BevDecoderConfig = BevBackboneConfig;

/// BEVFusion's fusion decoder: 256 → SECOND [128, 256] layers [5, 5] strides [1, 2] → FPN
/// [256, 256] upsample [1, 2] → 512 channels at the input resolution.
pub fn nuscenes_decoder() -> BevDecoderConfig {
    BevBackboneConfig {
        backbone: SecondConfig::decoder(),
        neck: SecondFpnConfig::decoder(),
    }
}

/// The BEV decoder (`decoder` in BEVFusion).
#[derive(Debug, Clone)]
pub struct BevDecoder {
    inner: BevBackbone,
}

impl BevDecoder {
    /// Builds `backbone.*` and `neck.*` under `vb` (normally `decoder`).
    pub fn new(cfg: &BevDecoderConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            inner: BevBackbone::new(cfg, vb)?,
        })
    }

    /// # Shapes
    /// - `x`: `(b, backbone.in_channels, nx, ny)`
    /// - output: `(b, Σ neck.out_channels, nx / stride, ny / stride)`
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.inner.forward_t(x, train)
    }
}
