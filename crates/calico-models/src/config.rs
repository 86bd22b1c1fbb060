//! Model-level configuration: which sensors, which heads, and every module's sizes.
//!
//! Strict serde structs (`deny_unknown_fields`), named presets as functions, variants as enums.

use serde::{Deserialize, Serialize};

use crate::camera::CameraEncoderConfig;
use crate::decoder::{BevDecoderConfig, nuscenes_decoder};
use crate::fuser::{ConvFuserConfig, FuserInit};
use crate::heads::{CenterPointConfig, SegmentationHeadConfig, TransFusionConfig};
use crate::lidar::{BevBackboneConfig, LidarEncoderConfig, OutGrid, SecondConfig, SecondFpnConfig};
use crate::{Error, Result};

/// Which sensors feed the BEV map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Modality {
    /// LiDAR encoder only.
    Lidar,
    /// Camera encoder only.
    Camera,
    /// Both encoders, fused by the ConvFuser.
    Fusion,
}

/// The 3-D detection head variant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum DetectionHead {
    /// TransFusion: heatmap-initialised queries + transformer decoder + Hungarian matching.
    TransFusion(TransFusionConfig),
    /// CenterPoint: dense per-task heatmaps and regression maps.
    CenterPoint(CenterPointConfig),
}

/// Which detection head, without its sizes: what a command-line flag or a table config names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DetectionHeadKind {
    /// [`DetectionHead::TransFusion`] (BEVFusion's default head).
    TransFusion,
    /// [`DetectionHead::CenterPoint`] (the head of the paper's PointPillars tables, docs/method.md §2).
    CenterPoint,
}

impl DetectionHeadKind {
    /// The lowercase name (`transfusion`, `centerpoint`).
    pub fn name(self) -> &'static str {
        match self {
            Self::TransFusion => "transfusion",
            Self::CenterPoint => "centerpoint",
        }
    }
}

impl std::str::FromStr for DetectionHeadKind {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "transfusion" => Ok(Self::TransFusion),
            "centerpoint" => Ok(Self::CenterPoint),
            other => Err(Error::InvalidArgument(format!(
                "unknown detection head {other:?} (expected transfusion or centerpoint)"
            ))),
        }
    }
}

impl DetectionHead {
    /// The head's kind.
    pub fn kind(&self) -> DetectionHeadKind {
        match self {
            Self::TransFusion(_) => DetectionHeadKind::TransFusion,
            Self::CenterPoint(_) => DetectionHeadKind::CenterPoint,
        }
    }

    /// Channels of the BEV map the head reads.
    pub fn in_channels(&self) -> usize {
        match self {
            Self::TransFusion(t) => t.in_channels,
            Self::CenterPoint(c) => c.in_channels,
        }
    }

    /// The tiny preset of `kind` on `in_channels` BEV channels over `num_classes` classes (CenterPoint: one
    /// task group over all classes).
    pub fn tiny(kind: DetectionHeadKind, in_channels: usize, num_classes: usize) -> Self {
        match kind {
            DetectionHeadKind::TransFusion => {
                Self::TransFusion(TransFusionConfig::tiny(in_channels, num_classes))
            }
            DetectionHeadKind::CenterPoint => {
                Self::CenterPoint(CenterPointConfig::tiny(in_channels, num_classes))
            }
        }
    }

    /// BEVFusion's sizes of `kind` on `in_channels` BEV channels, nuScenes' 10 classes (CenterPoint: its six
    /// task groups).
    pub fn nuscenes(kind: DetectionHeadKind, in_channels: usize) -> Self {
        match kind {
            DetectionHeadKind::TransFusion => Self::TransFusion(TransFusionConfig::nuscenes(in_channels)),
            DetectionHeadKind::CenterPoint => Self::CenterPoint(CenterPointConfig::nuscenes(in_channels)),
        }
    }
}

/// The task heads on the decoded BEV map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadsConfig {
    /// 3-D object detection (`heads.object`).
    pub object: Option<DetectionHead>,
    /// BEV map segmentation (`heads.map`).
    pub map: Option<SegmentationHeadConfig>,
}

/// The whole BEVFusion-style model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevFusionConfig {
    /// Sensors used.
    pub modality: Modality,
    /// LiDAR encoder (required for `Lidar` and `Fusion`).
    pub lidar: Option<LidarEncoderConfig>,
    /// Camera encoder (required for `Camera` and `Fusion`).
    pub camera: Option<CameraEncoderConfig>,
    /// Fuser (required for `Fusion`, absent otherwise).
    pub fuser: Option<ConvFuserConfig>,
    /// BEV decoder; `None` feeds the encoder (or fuser) output to the heads directly.
    pub decoder: Option<BevDecoderConfig>,
    /// Task heads.
    pub heads: HeadsConfig,
}

/// nuScenes' 10 detection classes in BEVFusion's order.
pub const NUSCENES_CLASSES: [&str; 10] = [
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
];

impl BevFusionConfig {
    /// LiDAR-only PointPillars + TransFusion at BEVFusion sizes: the LiDAR encoder (PFN + SECOND +
    /// FPN, 384 ch @ 128×128, 0.8 m) feeds the head directly (BEVFusion's LiDAR-only PointPillars
    /// config has no fuser and uses SECOND + FPN as its decoder).
    pub fn nuscenes_lidar() -> Self {
        let lidar = LidarEncoderConfig::nuscenes();
        let c = lidar.out_channels();
        Self {
            modality: Modality::Lidar,
            lidar: Some(lidar),
            camera: None,
            fuser: None,
            decoder: None,
            heads: HeadsConfig {
                object: Some(DetectionHead::TransFusion(TransFusionConfig::nuscenes(c))),
                map: None,
            },
        }
    }

    /// Camera + LiDAR at BEVFusion sizes: camera 80 ch and LiDAR 384 ch on 128×128 @ 0.8 m →
    /// ConvFuser → 256 → SECOND [128, 256] + FPN → 512 → TransFusion.
    pub fn nuscenes() -> Self {
        let lidar = LidarEncoderConfig::nuscenes();
        let camera = CameraEncoderConfig::nuscenes();
        let cam_c = camera.vtransform.out_channels;
        let fuser = ConvFuserConfig {
            in_channels: vec![cam_c, lidar.out_channels()],
            out_channels: 256,
            init: FuserInit::Random,
        };
        let decoder = nuscenes_decoder();
        let c = decoder.neck.total_out_channels();
        Self {
            modality: Modality::Fusion,
            lidar: Some(lidar),
            camera: Some(camera),
            fuser: Some(fuser),
            decoder: Some(decoder),
            heads: HeadsConfig {
                object: Some(DetectionHead::TransFusion(TransFusionConfig::nuscenes(c))),
                map: None,
            },
        }
    }

    /// LiDAR-only detector that trains on two CPU cores in minutes: tiny LiDAR encoder (96 ch @
    /// 128×128, 0.8 m), a small decoder (SECOND [32, 64] + FPN → 64 ch) and a 32-wide TransFusion
    /// head over `num_classes` classes.
    pub fn tiny_lidar(num_classes: usize) -> Self {
        let lidar = LidarEncoderConfig::tiny();
        let decoder = tiny_decoder(lidar.out_channels());
        let c = decoder.neck.total_out_channels();
        Self {
            modality: Modality::Lidar,
            lidar: Some(lidar),
            camera: None,
            fuser: None,
            decoder: Some(decoder),
            heads: HeadsConfig {
                object: Some(DetectionHead::TransFusion(TransFusionConfig::tiny(
                    c,
                    num_classes,
                ))),
                map: None,
            },
        }
    }

    /// [`BevFusionConfig::tiny_lidar`] with a CenterPoint head instead of TransFusion.
    pub fn tiny_lidar_centerpoint(num_classes: usize) -> Self {
        let mut cfg = Self::tiny_lidar(num_classes);
        let c = cfg
            .decoder
            .as_ref()
            .map(|d| d.neck.total_out_channels())
            .unwrap_or(0);
        cfg.heads.object = Some(DetectionHead::CenterPoint(CenterPointConfig::tiny(
            c,
            num_classes,
        )));
        cfg
    }

    /// Tiny camera + LiDAR model: the other branch's tiny camera encoder with its BEV downsample
    /// removed (16 ch @ 128×128, 0.8 m) fused with the tiny LiDAR encoder, tiny decoder, TransFusion
    /// and a map head.
    pub fn tiny(num_classes: usize) -> Self {
        let lidar = LidarEncoderConfig::tiny();
        let mut camera = CameraEncoderConfig::tiny();
        camera.vtransform.downsample = 1;
        let cam_c = camera.vtransform.out_channels;
        let fuser = ConvFuserConfig {
            in_channels: vec![cam_c, lidar.out_channels()],
            out_channels: 64,
            init: FuserInit::Random,
        };
        let decoder = tiny_decoder(64);
        let c = decoder.neck.total_out_channels();
        let mut map = SegmentationHeadConfig::nuscenes(c);
        map.output_grid = OutGrid {
            x_range_m: [-50.0, 50.0],
            y_range_m: [-50.0, 50.0],
            cell_m: 1.0,
            nx: 100,
            ny: 100,
        };
        Self {
            modality: Modality::Fusion,
            lidar: Some(lidar),
            camera: Some(camera),
            fuser: Some(fuser),
            decoder: Some(decoder),
            heads: HeadsConfig {
                object: Some(DetectionHead::TransFusion(TransFusionConfig::tiny(
                    c,
                    num_classes,
                ))),
                map: Some(map),
            },
        }
    }

    /// Checks that the modality and the present modules agree.
    pub fn validate(&self) -> Result<()> {
        let (need_lidar, need_camera, need_fuser) = match self.modality {
            Modality::Lidar => (true, false, false),
            Modality::Camera => (false, true, false),
            Modality::Fusion => (true, true, true),
        };
        let bad = |what: &str, need: bool, has: bool| -> Result<()> {
            if need != has {
                let state = if need { "required" } else { "not allowed" };
                return Err(Error::InvalidArgument(format!(
                    "model config: {what} is {state} for {:?}",
                    self.modality
                )));
            }
            Ok(())
        };
        bad("lidar", need_lidar, self.lidar.is_some())?;
        bad("camera", need_camera, self.camera.is_some())?;
        bad("fuser", need_fuser, self.fuser.is_some())?;
        if self.heads.object.is_none() && self.heads.map.is_none() {
            return Err(Error::InvalidArgument("model config: no head".into()));
        }
        Ok(())
    }
}

/// A small decoder: SECOND [32, 64] layers [1, 1] strides [1, 2] + FPN [32, 32] upsample [1, 2].
pub fn tiny_decoder(in_channels: usize) -> BevDecoderConfig {
    BevBackboneConfig {
        backbone: SecondConfig {
            in_channels,
            out_channels: vec![32, 64],
            layer_nums: vec![1, 1],
            layer_strides: vec![1, 2],
        },
        neck: SecondFpnConfig {
            in_channels: vec![32, 64],
            out_channels: vec![32, 32],
            upsample_strides: vec![1.0, 2.0],
        },
    }
}
