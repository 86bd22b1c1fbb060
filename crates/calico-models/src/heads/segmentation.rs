//! BEV map segmentation head (BEVFusion `heads/segm/vanilla.py`: `BEVGridTransform` +
//! `BEVSegmentationHead`), with per-class sigmoid focal loss (γ = 2, no α).

use candle_core::{Device, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use super::losses::sigmoid_focal_loss_per_class;
use crate::lidar::{ConvBnRelu, OutGrid};
use crate::nn::GridResample;
use crate::{Error, Result};

/// Map segmentation head configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentationHeadConfig {
    /// Channels of the BEV input.
    pub in_channels: usize,
    /// Map classes (6 on nuScenes: drivable_area, ped_crossing, walkway, stop_line, carpark_area,
    /// divider).
    pub num_classes: usize,
    /// The output grid (BEVFusion: [-50, 50] at 0.5 m, 200×200).
    pub output_grid: OutGrid,
    /// Focal γ (2.0).
    pub focal_gamma: f32,
}

impl SegmentationHeadConfig {
    /// BEVFusion's map head: 6 classes, output [-50, 50] @ 0.5 m.
    pub fn nuscenes(in_channels: usize) -> Self {
        Self {
            in_channels,
            num_classes: 6,
            output_grid: OutGrid {
                x_range_m: [-50.0, 50.0],
                y_range_m: [-50.0, 50.0],
                cell_m: 0.5,
                nx: 200,
                ny: 200,
            },
            focal_gamma: 2.0,
        }
    }
}

/// The bilinear resampling of the map head: output cell centres mapped to input cell-centre
/// coordinates `u = (x − x_min)/cell − 0.5` (`grid_sample(align_corners=False)`), zero padding.
fn grid_resample(input: &OutGrid, output: &OutGrid, dev: &Device) -> Result<GridResample> {
    GridResample::from_fn(
        (input.nx, input.ny),
        (output.nx, output.ny),
        |ox, oy| {
            let x = output.x_range_m[0] + (ox as f32 + 0.5) * output.cell_m;
            let y = output.y_range_m[0] + (oy as f32 + 0.5) * output.cell_m;
            (
                (x - input.x_range_m[0]) / input.cell_m - 0.5,
                (y - input.y_range_m[0]) / input.cell_m - 0.5,
            )
        },
        dev,
    )
}

/// The BEV map segmentation head (`heads.map`): resample, `conv3×3-BN-ReLU ×2`, `1×1` → logits.
///
/// Parameters `classifier.{0,1,3,4,6}` as BEVFusion's `nn.Sequential`.
#[derive(Debug, Clone)]
pub struct BevSegmentationHead {
    cfg: SegmentationHeadConfig,
    resample: GridResample,
    block1: ConvBnRelu,
    block2: ConvBnRelu,
    classifier: crate::nn::Conv2d,
}

impl BevSegmentationHead {
    /// Builds the head for an input BEV map on `input_grid` under `vb` (normally `heads.map`).
    pub fn new(cfg: &SegmentationHeadConfig, input_grid: OutGrid, vb: VarBuilder) -> Result<Self> {
        if cfg.num_classes == 0 || cfg.output_grid.nx == 0 || cfg.output_grid.ny == 0 {
            return Err(Error::InvalidArgument(
                "segmentation head: zero classes or empty output grid".into(),
            ));
        }
        let c = cfg.in_channels;
        let vb = vb.pp("classifier");
        let pad = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Ok(Self {
            cfg: cfg.clone(),
            resample: grid_resample(&input_grid, &cfg.output_grid, vb.device())?,
            block1: ConvBnRelu::new(c, c, 3, pad, vb.pp(0), vb.pp(1))?,
            block2: ConvBnRelu::new(c, c, 3, pad, vb.pp(3), vb.pp(4))?,
            classifier: crate::nn::Conv2d::new_with_bias_init(
                c,
                cfg.num_classes,
                1,
                Default::default(),
                None,
                vb.pp(6),
            )?,
        })
    }

    /// Map logits.
    ///
    /// # Shapes
    /// - `x`: `(b, in_channels, nx_in, ny_in)`; output `(b, num_classes, 200, 200)` (output grid)
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let x = self.resample.forward(x)?; // (b, c, nx_out, ny_out)
        let x = self.block2.forward_t(&self.block1.forward_t(&x, train)?, train)?;
        self.classifier.forward(&x)
    }

    /// Per-class mean sigmoid focal loss (γ = 2, no α); returns `(per_class, sum)`.
    ///
    /// # Shapes
    /// - `logits`, `target`: `(b, num_classes, nx_out, ny_out)`, target in {0, 1}
    pub fn loss(&self, logits: &Tensor, target: &Tensor) -> Result<(Vec<Tensor>, Tensor)> {
        if logits.dims() != target.dims() {
            return Err(Error::shape("segmentation target", logits.dims(), target.dims()));
        }
        let (b, k, nx, ny) = logits.dims4()?;
        let per_elem = (b * nx * ny) as f64;
        let sums = (sigmoid_focal_loss_per_class(logits, target, self.cfg.focal_gamma, None)? / per_elem)?;
        let per_class = (0..k)
            .map(|c| sums.get(c))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let total = sums.sum_all()?;
        Ok((per_class, total))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resample_identity_and_shift() -> Result<()> {
        let dev = Device::Cpu;
        let g = OutGrid {
            x_range_m: [0.0, 4.0],
            y_range_m: [0.0, 4.0],
            cell_m: 1.0,
            nx: 4,
            ny: 4,
        };
        let x = Tensor::arange(0f32, 16.0, &dev)?.reshape((1, 1, 4, 4))?;
        let same = grid_resample(&g, &g, &dev)?.forward(&x)?;
        assert_eq!(
            same.flatten_all()?.to_vec1::<f32>()?,
            x.flatten_all()?.to_vec1::<f32>()?
        );
        // Output cells of 2 m over [0, 4): centre x = 1 → u = 0.5: mean of input rows 0 and 1.
        let half = OutGrid {
            cell_m: 2.0,
            nx: 2,
            ny: 2,
            ..g
        };
        let y = grid_resample(&g, &half, &dev)?
            .forward(&x)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert_eq!(y, vec![2.5, 4.5, 10.5, 12.5]);
        Ok(())
    }
}
