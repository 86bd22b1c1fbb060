//! BEV map segmentation head (BEVFusion `heads/segm/vanilla.py`: `BEVGridTransform` +
//! `BEVSegmentationHead`), with per-class sigmoid focal loss (γ = 2, no α).

use candle_core::{D, Device, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use super::losses::sigmoid_focal_loss_sum;
use crate::lidar::{ConvBnRelu, OutGrid};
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

/// Precomputed bilinear resampling from one BEV grid to another (zero padding outside).
#[derive(Debug, Clone)]
struct GridResample {
    corners: [Tensor; 4], // u32 flat indices into the input grid, (n_out,)
    weights: [Tensor; 4], // (1, 1, n_out)
    out: (usize, usize),
}

impl GridResample {
    /// Output cell centres mapped to input cell-centre coordinates `u = (x − x_min)/cell − 0.5`
    /// (`grid_sample(align_corners=False)`).
    fn new(input: &OutGrid, output: &OutGrid, dev: &Device) -> Result<Self> {
        let n = output.nx * output.ny;
        let mut idx: [Vec<u32>; 4] = std::array::from_fn(|_| Vec::with_capacity(n));
        let mut w: [Vec<f32>; 4] = std::array::from_fn(|_| Vec::with_capacity(n));
        for ox in 0..output.nx {
            let x = output.x_range_m[0] + (ox as f32 + 0.5) * output.cell_m;
            let u = (x - input.x_range_m[0]) / input.cell_m - 0.5;
            for oy in 0..output.ny {
                let y = output.y_range_m[0] + (oy as f32 + 0.5) * output.cell_m;
                let v = (y - input.y_range_m[0]) / input.cell_m - 0.5;
                let (u0, v0) = (u.floor(), v.floor());
                let (fu, fv) = (u - u0, v - v0);
                let corners = [
                    (u0, v0, (1.0 - fu) * (1.0 - fv)),
                    (u0 + 1.0, v0, fu * (1.0 - fv)),
                    (u0, v0 + 1.0, (1.0 - fu) * fv),
                    (u0 + 1.0, v0 + 1.0, fu * fv),
                ];
                for (k, (cu, cv, cw)) in corners.into_iter().enumerate() {
                    let inside = cu >= 0.0 && cv >= 0.0 && cu < input.nx as f32 && cv < input.ny as f32;
                    idx[k].push(if inside {
                        cu as u32 * input.ny as u32 + cv as u32
                    } else {
                        0
                    });
                    w[k].push(if inside { cw } else { 0.0 });
                }
            }
        }
        let corners = idx.map(|v| Tensor::from_vec(v, n, dev));
        let weights = w.map(|v| Tensor::from_vec(v, (1, 1, n), dev));
        let [c0, c1, c2, c3] = corners;
        let [w0, w1, w2, w3] = weights;
        Ok(Self {
            corners: [c0?, c1?, c2?, c3?],
            weights: [w0?, w1?, w2?, w3?],
            out: (output.nx, output.ny),
        })
    }

    /// # Shapes
    /// - `x`: `(b, c, nx_in, ny_in)`; output `(b, c, nx_out, ny_out)`
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, nx, ny) = x.dims4()?;
        let flat = x.reshape((b, c, nx * ny))?;
        let mut acc: Option<Tensor> = None;
        for (idx, w) in self.corners.iter().zip(&self.weights) {
            let term = flat.index_select(idx, D::Minus1)?.broadcast_mul(w)?; // (b, c, n_out)
            acc = Some(match acc {
                Some(a) => (a + term)?,
                None => term,
            });
        }
        let out = acc.ok_or_else(|| Error::InvalidArgument("grid resample: no corners".into()))?;
        Ok(out.reshape((b, c, self.out.0, self.out.1))?)
    }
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
            resample: GridResample::new(&input_grid, &cfg.output_grid, vb.device())?,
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
            return Err(Error::InvalidArgument(format!(
                "segmentation loss: logits {:?} vs target {:?}",
                logits.dims(),
                target.dims()
            )));
        }
        let (b, k, nx, ny) = logits.dims4()?;
        let per_elem = (b * nx * ny) as f64;
        let mut per_class = Vec::with_capacity(k);
        for c in 0..k {
            let l = sigmoid_focal_loss_sum(
                &logits.narrow(1, c, 1)?,
                &target.narrow(1, c, 1)?,
                self.cfg.focal_gamma,
                None,
            )?;
            per_class.push((l / per_elem)?);
        }
        let total = Tensor::stack(&per_class, 0)?.sum_all()?;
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
        let same = GridResample::new(&g, &g, &dev)?.forward(&x)?;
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
        let y = GridResample::new(&g, &half, &dev)?
            .forward(&x)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert_eq!(y, vec![2.5, 4.5, 10.5, 12.5]);
        Ok(())
    }
}
