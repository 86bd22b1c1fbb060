//! ConvFuser: concatenate the camera and LiDAR BEV maps and mix them with a 3×3 conv
//! (BEVFusion `fusers/conv.py`, Liu et al., "BEVFusion", ICRA 2023).

use candle_core::{DType, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::lidar::ConvBnRelu;
use crate::{Error, Result};

/// How the fuser's conv weight starts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FuserInit {
    /// Kaiming-uniform, like every conv (BEVFusion).
    #[default]
    Random,
    /// The last input (the LiDAR map, in BEVFusion's order) passes through: output channel `o <
    /// min(out, c_last)` starts as the centre tap `1` on input channel `o` of the last input and `0` on
    /// every other input channel and tap, so at the first step the fused map is `ReLU(BN(lidar))`
    /// whatever the camera says (a LiDAR-only detector with one more BN + ReLU) and the camera weights
    /// grow from zero (they get gradients at once: their inputs are non-zero). Output channels past
    /// `c_last` keep their random weights. Applied by [`ConvFuserConfig::apply_init`] (which [`crate::model::BevFusion::new_seeded`] calls).
    PassThrough,
}

impl FuserInit {
    /// Whether this is [`FuserInit::Random`] (the default, not written to configs).
    pub fn is_random(&self) -> bool {
        *self == Self::Random
    }
}

/// ConvFuser configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvFuserConfig {
    /// Channels of each input, in concatenation order (camera first, then LiDAR, as BEVFusion).
    pub in_channels: Vec<usize>,
    /// Output channels.
    pub out_channels: usize,
    /// How the conv weight starts (default random; configs without the key read as random).
    #[serde(default, skip_serializing_if = "FuserInit::is_random")]
    pub init: FuserInit,
}

impl ConvFuserConfig {
    /// BEVFusion: camera 80 + LiDAR 256 → 256 (docs/method.md §2.4).
    pub fn nuscenes() -> Self {
        Self {
            in_channels: vec![80, 256],
            out_channels: 256,
            init: FuserInit::Random,
        }
    }

    /// The conv weight `(out, Σ in, 3, 3)` of [`FuserInit::PassThrough`], row-major, from the random
    /// weight `random` (whose rows past the last input's width are kept).
    pub fn pass_through_weight(&self, random: &[f32]) -> Result<Vec<f32>> {
        let c_in: usize = self.in_channels.iter().sum();
        let row = c_in * 9;
        if random.len() != self.out_channels * row {
            return Err(Error::LengthMismatch {
                what: "conv fuser 3x3 weight",
                expected: self.out_channels * row,
                got: random.len(),
            });
        }
        let c_last = self.in_channels.last().copied().unwrap_or(0);
        let offset = c_in - c_last;
        let mut w = random.to_vec();
        for (o, r) in w.chunks_mut(row).enumerate().take(c_last.min(self.out_channels)) {
            r.iter_mut().for_each(|v| *v = 0.0);
            r[(offset + o) * 9 + 4] = 1.0; // centre tap (ky, kx) = (1, 1)
        }
        Ok(w)
    }

    /// Applies [`ConvFuserConfig::init`] to the fuser's conv weight, the variable `weight_name` of
    /// `varmap` (built at random by [`ConvFuser::new`]); nothing to do for [`FuserInit::Random`].
    pub fn apply_init(&self, varmap: &VarMap, weight_name: &str) -> Result<()> {
        if self.init == FuserInit::Random {
            return Ok(());
        }
        let data = varmap
            .data()
            .lock()
            .map_err(|_| Error::Poisoned { what: "var map" })?;
        let var = data.get(weight_name).ok_or_else(|| {
            Error::InvalidArgument(format!("conv fuser: no variable {weight_name} to initialise"))
        })?;
        let t = var.as_tensor();
        let random: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        let w = self.pass_through_weight(&random)?;
        var.set(&Tensor::from_vec(w, t.shape(), t.device())?.to_dtype(t.dtype())?)?;
        Ok(())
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
            return Err(Error::LengthMismatch {
                what: "conv fuser inputs",
                expected: self.in_channels.len(),
                got: inputs.len(),
            });
        }
        for (x, &c) in inputs.iter().zip(&self.in_channels) {
            if x.dim(1)? != c {
                return Err(Error::shape("conv fuser input", ("b", c, "nx", "ny"), x.dims()));
            }
        }
        let x = Tensor::cat(inputs, 1)?; // (b, Σ c_i, nx, ny)
        self.block.forward_t(&x, train)
    }
}
