//! Typed, strict configuration of every loss: temperatures, weights and the BEVDistill mask parameters.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Temperatures and weights of all losses of this crate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// PLRC temperature τ (docs/method.md §4.3, §11 item 7: 0.1).
    pub plrc_tau: f64,
    /// RAPC temperature τ (docs/method.md §4.4).
    pub rapc_tau: f64,
    /// PRC mixing weight α: `L_PRC = α·PLRC + (1 − α)·RAPC` (docs/method.md §4.5; default 0.5).
    pub prc_alpha: f64,
    /// RAD temperature τ (docs/method.md §5.2; 0.1).
    pub rad_tau: f64,
    /// PointContrast PointInfoNCE temperature (docs/method.md §9.1; 0.4).
    pub point_contrast_tau: f64,
    /// PLRC with a random BEV grid partition (docs/method.md §9.2).
    pub plrc_grid: PlrcGridConfig,
    /// BEVDistill dense foreground-weighted distillation (docs/method.md §9.3).
    pub bevdistill: BevDistillConfig,
    /// SimIPU-style intra- and inter-modal point contrast (docs/method.md §9.5).
    pub simipu: SimIpuConfig,
}

/// PLRC-grid baseline: regions are the cells of a randomly shifted BEV grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlrcGridConfig {
    /// Temperature (PLRC's `SupConLoss`: 0.2).
    pub tau: f64,
    /// Factor on the loss (PLRC rescales by τ / 0.07).
    pub loss_scale: f64,
    /// Cells per BEV axis of the partition (PLRC: a 4 x 4 grid).
    pub cells_per_axis: usize,
}

/// BEVDistill dense distillation: CenterPoint Gaussian foreground weights from boxes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevDistillConfig {
    /// `min_overlap` of CenterPoint's `gaussian_radius` (BEVDistill: 0.1).
    pub min_overlap: f32,
    /// Smallest Gaussian radius in cells (BEVDistill: 1).
    pub min_radius_cells: usize,
    /// Weight the trainer applies to this loss (BEVDistill: 0.01); the loss functions return the raw value.
    pub loss_weight: f64,
}

/// SimIPU-style point contrast with in-batch negatives (no MoCo queue).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimIpuConfig {
    /// Temperature of both terms (SimIPU: 0.07).
    pub tau: f64,
    /// Weight of the LiDAR view-1 vs view-2 term.
    pub intra_weight: f64,
    /// Weight of the LiDAR vs camera term.
    pub inter_weight: f64,
}

impl LossConfig {
    /// The project's defaults (docs/method.md §4, §5, §9, §11): τ = 0.1 for PLRC, RAPC and RAD, α = 0.5, and
    /// each baseline with its reference values.
    pub fn calico() -> Self {
        LossConfig {
            plrc_tau: 0.1,
            rapc_tau: 0.1,
            prc_alpha: 0.5,
            rad_tau: 0.1,
            point_contrast_tau: 0.4,
            plrc_grid: PlrcGridConfig {
                tau: 0.2,
                loss_scale: 0.2 / 0.07,
                cells_per_axis: 4,
            },
            bevdistill: BevDistillConfig {
                min_overlap: 0.1,
                min_radius_cells: 1,
                loss_weight: 0.01,
            },
            simipu: SimIpuConfig {
                tau: 0.07,
                intra_weight: 1.0,
                inter_weight: 1.0,
            },
        }
    }

    /// [`LossConfig::calico`] with one CALICO temperature for PLRC, RAPC and RAD (docs/method.md §11 item 7:
    /// {0.07, 0.1, 0.2}).
    pub fn calico_with_tau(tau: f64) -> Self {
        LossConfig {
            plrc_tau: tau,
            rapc_tau: tau,
            rad_tau: tau,
            ..Self::calico()
        }
    }

    /// Checks every temperature is positive and α is in `[0, 1]`.
    pub fn validate(&self) -> Result<()> {
        let taus = [
            ("plrc_tau", self.plrc_tau),
            ("rapc_tau", self.rapc_tau),
            ("rad_tau", self.rad_tau),
            ("point_contrast_tau", self.point_contrast_tau),
            ("plrc_grid.tau", self.plrc_grid.tau),
            ("simipu.tau", self.simipu.tau),
        ];
        for (name, t) in taus {
            if !(t.is_finite() && t > 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "loss config {name} must be positive, got {t}"
                )));
            }
        }
        if !(0.0..=1.0).contains(&self.prc_alpha) {
            return Err(Error::InvalidArgument(format!(
                "loss config prc_alpha must be in [0, 1], got {}",
                self.prc_alpha
            )));
        }
        if self.plrc_grid.cells_per_axis == 0 {
            return Err(Error::InvalidArgument(
                "loss config plrc_grid.cells_per_axis must be at least 1".into(),
            ));
        }
        let mo = self.bevdistill.min_overlap;
        if !(mo > 0.0 && mo < 1.0) {
            return Err(Error::InvalidArgument(format!(
                "loss config bevdistill.min_overlap must be in (0, 1), got {mo}"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        let c = LossConfig::calico();
        c.validate().unwrap();
        let s = serde_json::to_string(&c).unwrap();
        let back: LossConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, c);
        assert_eq!(LossConfig::calico_with_tau(0.2).rad_tau, 0.2);
    }

    #[test]
    fn unknown_fields_and_bad_values_are_rejected() {
        let mut v = serde_json::to_value(LossConfig::calico()).unwrap();
        v["plrc_taus"] = serde_json::json!(0.1);
        assert!(serde_json::from_value::<LossConfig>(v).is_err());
        let bad = LossConfig {
            prc_alpha: 1.5,
            ..LossConfig::calico()
        };
        assert!(bad.validate().is_err());
        let bad = LossConfig {
            rapc_tau: 0.0,
            ..LossConfig::calico()
        };
        assert!(bad.validate().is_err());
    }
}
