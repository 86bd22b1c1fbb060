//! Task heads (detection, map segmentation), their targets and losses.
//!
//! - [`TransFusionHead`]: heatmap-initialised object queries, one transformer decoder layer,
//!   Hungarian assignment in training (`heads.object` in BEVFusion).
//! - [`CenterPointHead`]: dense per-task heatmaps and regression maps (`heads.object`).
//! - [`BevSegmentationHead`]: BEV map segmentation with per-class sigmoid focal loss (`heads.map`).
//! - [`BoxCoder`], [`gaussian_radius`], [`draw_gaussian`]: box codes and heatmap targets.
//! - [`linear_sum_assignment`]: the Hungarian algorithm.

mod blocks;
mod box_coder;
mod centerpoint;
mod decoder_layer;
mod hungarian;
mod losses;
mod segmentation;
mod targets;
mod transfusion;
mod transfusion_assign;

pub use box_coder::{BoxCoder, CODE_SIZE, Detection, GtBox, draw_gaussian, gaussian_radius, heatmap_radius};
pub use centerpoint::{CenterPointConfig, CenterPointHead, CenterPointLosses, CenterPointTaskOutput};
pub use hungarian::linear_sum_assignment;
pub use losses::{
    gaussian_focal_loss_sum, gaussian_focal_loss_sum_composed, grad_norm, sigmoid_focal_loss_per_class,
    sigmoid_focal_loss_sum, sigmoid_focal_loss_sum_composed, weighted_l1_sum,
};
pub use segmentation::{BevSegmentationHead, SegmentationHeadConfig};
pub use transfusion::{
    AssignerConfig, TransFusionConfig, TransFusionHead, TransFusionLossConfig, TransFusionLosses,
    TransFusionOutput,
};
