//! BEVFusion's `GeneralizedLSSFPN` neck: top-down fusion by upsample-and-concatenate.
//!
//! For levels `i = n-2 .. 0`: `lateral_i = fpn_conv_i(lateral_conv_i(cat(x_i, up(x_{i+1}))))`, where
//! `up` is bilinear resizing to level `i`'s size (`align_corners=False`), the lateral conv is a 1x1
//! ConvModule (conv + BN + ReLU) and the fpn conv a 3x3 one. It returns `n - 1` maps of
//! `out_channels`; the LSS view transform consumes the first (the finest, stride 8).
//! Parameter names: `lateral_convs.{i}.conv.weight`, `lateral_convs.{i}.bn.*`, `fpn_convs.{i}.*`.

use candle_core::Tensor;
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::{BatchNormConfig, ConvModule, upsample_bilinear2d};
use crate::{Error, Result};

/// `GeneralizedLSSFPN` hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LssFpnConfig {
    /// Channels of the backbone maps, finest first.
    pub in_channels: Vec<usize>,
    /// Channels of every output map.
    pub out_channels: usize,
    /// Batch-norm settings.
    pub bn: BatchNormConfig,
}

impl LssFpnConfig {
    /// BEVFusion's Swin-T neck: [192, 384, 768] -> 256.
    pub fn nuscenes() -> Self {
        Self {
            in_channels: vec![192, 384, 768],
            out_channels: 256,
            bn: BatchNormConfig::default(),
        }
    }

    /// A neck over [`crate::camera::ResNetConfig::tiny`]'s [32, 64, 128] -> 32.
    pub fn tiny() -> Self {
        Self {
            in_channels: vec![32, 64, 128],
            out_channels: 32,
            bn: BatchNormConfig::default(),
        }
    }
}

/// The neck.
#[derive(Debug, Clone)]
pub struct GeneralizedLssFpn {
    lateral_convs: Vec<ConvModule>,
    fpn_convs: Vec<ConvModule>,
}

impl GeneralizedLssFpn {
    /// Builds the neck under `vb`.
    pub fn new(cfg: &LssFpnConfig, vb: VarBuilder) -> Result<Self> {
        let n = cfg.in_channels.len();
        if n < 2 || cfg.out_channels == 0 {
            return Err(Error::InvalidArgument(format!(
                "lss fpn: needs at least 2 input levels and non-zero out channels, got {:?} -> {}",
                cfg.in_channels, cfg.out_channels
            )));
        }
        let out = cfg.out_channels;
        let mut lateral_convs = Vec::new();
        let mut fpn_convs = Vec::new();
        for i in 0..n - 1 {
            let upper = if i == n - 2 { cfg.in_channels[i + 1] } else { out };
            let c_in = cfg.in_channels[i] + upper;
            let lat = ConvModule::new(
                c_in,
                out,
                1,
                Conv2dConfig::default(),
                cfg.bn,
                vb.pp(format!("lateral_convs.{i}")),
            )?;
            let pad = Conv2dConfig {
                padding: 1,
                ..Default::default()
            };
            let fpn = ConvModule::new(out, out, 3, pad, cfg.bn, vb.pp(format!("fpn_convs.{i}")))?;
            lateral_convs.push(lat);
            fpn_convs.push(fpn);
        }
        Ok(Self {
            lateral_convs,
            fpn_convs,
        })
    }

    /// # Shapes
    /// `xs[i]: (b, in_channels[i], h_i, w_i)` -> `n - 1` maps `(b, out_channels, h_i, w_i)`, finest first.
    pub fn forward_t(&self, xs: &[Tensor], train: bool) -> Result<Vec<Tensor>> {
        let n = self.lateral_convs.len() + 1;
        if xs.len() != n {
            return Err(Error::LengthMismatch {
                what: "lss fpn input maps",
                expected: n,
                got: xs.len(),
            });
        }
        let mut laterals: Vec<Tensor> = xs.to_vec();
        for i in (0..n - 1).rev() {
            let (_, _, h, w) = laterals[i].dims4()?;
            let up = upsample_bilinear2d(&laterals[i + 1], h, w)?; // (b, c_{i+1}, h_i, w_i)
            let cat = Tensor::cat(&[&laterals[i], &up], 1)?;
            let y = self.lateral_convs[i].forward_t(&cat, train)?;
            laterals[i] = self.fpn_convs[i].forward_t(&y, train)?; // (b, out, h_i, w_i)
        }
        laterals.truncate(n - 1);
        Ok(laterals)
    }
}
