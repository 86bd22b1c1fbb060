//! The BEVFusion camera encoder: image backbone -> `GeneralizedLSSFPN` neck -> LSS view transform.
//!
//! [`CameraEncoder::forward_t`] takes normalised multi-camera images `(b, n, 3, h, w)` and their
//! [`CameraGeometry`] and returns the camera BEV map `(b, c, x, y)` (first spatial axis x, as the
//! LiDAR BEV). Parameter names mirror BEVFusion's checkpoint under `encoders.camera`:
//! `backbone.*` (torchvision ResNet or mmdet Swin), `neck.*`, `vtransform.*`.

mod bev_pool;
mod geometry;
pub mod import;
mod lift_pool;
mod lss;
mod lss_fpn;
mod resnet;
mod swin;

pub use bev_pool::{Frustum, FrustumIndices, PoolGrid, bev_pool, frustum_indices};
pub use geometry::{CameraGeometry, CameraView, SampleGeometry};
pub use import::{
    BackboneInit, ImportReport, ShapeMismatch, Unmatched, WeightSource, import_backbone, import_tensors,
};
pub use lss::{LssConfig, LssTransform};
pub use lss_fpn::{GeneralizedLssFpn, LssFpnConfig};
pub use resnet::{ResNet, ResNetBlock, ResNetConfig};
pub use swin::{Swin, SwinConfig, relative_position_index, shifted_window_mask};

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The image backbone variant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ImageBackbone {
    /// A torchvision-layout ResNet.
    ResNet(ResNetConfig),
    /// An mmdet-layout Swin Transformer.
    Swin(SwinConfig),
}

impl ImageBackbone {
    /// Channels of the returned feature maps, finest first.
    pub fn out_channels(&self) -> Vec<usize> {
        match self {
            Self::ResNet(c) => c.out_channels(),
            Self::Swin(c) => c.out_channels(),
        }
    }

    /// Strides of the returned feature maps, finest first.
    pub fn out_strides(&self) -> Vec<usize> {
        match self {
            Self::ResNet(c) => c.out_strides(),
            Self::Swin(c) => c.out_strides(),
        }
    }
}

/// Camera encoder configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraEncoderConfig {
    /// Image backbone.
    pub backbone: ImageBackbone,
    /// Neck.
    pub neck: LssFpnConfig,
    /// View transform.
    pub vtransform: LssConfig,
    /// The state dict the backbone starts from (torchvision ResNet / Swin-T, timm Swin-T; [`import`]);
    /// `None`: the seeded random init.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone_init: Option<BackboneInit>,
}

impl CameraEncoderConfig {
    /// BEVFusion's camera branch: Swin-T, `GeneralizedLSSFPN` `[192, 384, 768]` -> 256, LSS with D = 118,
    /// 256x704 images, 80-channel BEV of 128x128 @ 0.8 m over +-51.2 m.
    pub fn nuscenes() -> Self {
        Self {
            backbone: ImageBackbone::Swin(SwinConfig::swin_t()),
            neck: LssFpnConfig::nuscenes(),
            vtransform: LssConfig::nuscenes(),
            backbone_init: None,
        }
    }

    /// CPU-sized: narrow ResNet-10 (32/64/128 ch), FPN -> 32, LSS with D = 30 on 64x176 images,
    /// 16-channel BEV of 64x64 @ 1.6 m over +-51.2 m.
    pub fn tiny() -> Self {
        Self {
            backbone: ImageBackbone::ResNet(ResNetConfig::tiny()),
            neck: LssFpnConfig::tiny(),
            vtransform: LssConfig::tiny(),
            backbone_init: None,
        }
    }

    /// The same config without its [`CameraEncoderConfig::backbone_init`]: the architecture, which a
    /// fine-tune compares with its pre-training's (where the weights started from does not matter there).
    pub fn architecture(&self) -> Self {
        Self {
            backbone_init: None,
            ..self.clone()
        }
    }

    /// Channels and `[x, y]` size of the BEV map the encoder returns.
    pub fn output_dims(&self) -> Result<(usize, [usize; 2])> {
        self.vtransform.output_dims()
    }

    /// Checks that the pieces fit together (channels, strides, feature size).
    pub fn validate(&self) -> Result<()> {
        let chans = self.backbone.out_channels();
        let strides = self.backbone.out_strides();
        let [h, w] = self.vtransform.image_size_hw_px;
        let s = strides.first().copied().unwrap_or(0);
        let ok = chans == self.neck.in_channels
            && self.vtransform.in_channels == self.neck.out_channels
            && s > 0
            && h % s == 0
            && w % s == 0
            && [h / s, w / s] == self.vtransform.feature_size_hw;
        if !ok {
            return Err(Error::InvalidArgument(format!(
                "camera encoder config: backbone channels {chans:?} strides {strides:?}, neck {:?} -> {}, \
                 view transform reads {} ch at {:?} from {:?} images",
                self.neck.in_channels,
                self.neck.out_channels,
                self.vtransform.in_channels,
                self.vtransform.feature_size_hw,
                self.vtransform.image_size_hw_px
            )));
        }
        Ok(())
    }
}

#[derive(Debug)]
enum Backbone {
    ResNet(ResNet),
    Swin(Swin),
}

/// Images -> camera BEV features.
#[derive(Debug)]
pub struct CameraEncoder {
    backbone: Backbone,
    neck: GeneralizedLssFpn,
    vtransform: LssTransform,
    cfg: CameraEncoderConfig,
}

impl CameraEncoder {
    /// Builds the encoder under `vb` (pass `vb.pp("encoders").pp("camera")` for BEVFusion's keys).
    pub fn new(cfg: &CameraEncoderConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let backbone = match &cfg.backbone {
            ImageBackbone::ResNet(c) => Backbone::ResNet(ResNet::new(c, vb.pp("backbone"))?),
            ImageBackbone::Swin(c) => Backbone::Swin(Swin::new(c, vb.pp("backbone"))?),
        };
        Ok(Self {
            backbone,
            neck: GeneralizedLssFpn::new(&cfg.neck, vb.pp("neck"))?,
            vtransform: LssTransform::new(&cfg.vtransform, vb.pp("vtransform"))?,
            cfg: cfg.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &CameraEncoderConfig {
        &self.cfg
    }

    /// Loads [`CameraEncoderConfig::backbone_init`] (if set) into the backbone variables of `varmap`, which the
    /// encoder was built on under `prefix` (`encoders.camera`); `None` when the config has no init.
    pub fn load_backbone_init(
        &self,
        varmap: &candle_nn::VarMap,
        prefix: &str,
    ) -> Result<Option<ImportReport>> {
        let Some(init) = &self.cfg.backbone_init else {
            return Ok(None);
        };
        let prefix = format!("{}.backbone", prefix.trim_end_matches('.'));
        import_backbone(varmap, &prefix, &self.cfg.backbone, init).map(Some)
    }

    /// The view transform (frustum, depth net, pooling).
    pub fn vtransform(&self) -> &LssTransform {
        &self.vtransform
    }

    /// Multi-scale image features of the backbone.
    ///
    /// # Shapes
    /// `images: (b*n, 3, h, w)` -> one `(b*n, c_i, h / s_i, w / s_i)` per level
    pub fn backbone_features(&self, images: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        match &self.backbone {
            Backbone::ResNet(m) => m.forward_t(images, train),
            Backbone::Swin(m) => m.forward_t(images, train),
        }
    }

    /// The stride-8 neck map the view transform reads.
    ///
    /// # Shapes
    /// `images: (b*n, 3, h, w)` -> `(b*n, neck.out_channels, fh, fw)`
    pub fn image_features(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let feats = self.backbone_features(images, train)?;
        let mut outs = self.neck.forward_t(&feats, train)?;
        if outs.is_empty() {
            return Err(Error::MissingInput {
                what: "camera encoder neck output",
            });
        }
        Ok(outs.swap_remove(0))
    }

    /// # Shapes
    /// `images: (b, n, 3, h, w)` normalised (ImageNet mean/std) -> `(b, c, x, y)`
    pub fn forward_t(&self, images: &Tensor, geometry: &CameraGeometry, train: bool) -> Result<Tensor> {
        let (b, n, c, h, w) = images.dims5()?;
        if c != 3 || [h, w] != self.cfg.vtransform.image_size_hw_px {
            let [h_exp, w_exp] = self.cfg.vtransform.image_size_hw_px;
            return Err(Error::shape(
                "camera images",
                ("b", "n", 3, h_exp, w_exp),
                images.dims(),
            ));
        }
        geometry.check(b, n)?;
        let x = self.image_features(&images.reshape((b * n, c, h, w))?, train)?; // (b*n, 256, fh, fw)
        self.vtransform.forward_t(&x, geometry, train) // (b, C, X, Y)
    }
}
