//! The nuScenes v1.0 reader: typed tables, checked token indexes, multi-sweep LiDAR, cameras, boxes, splits,
//! and the BEVFusion map-segmentation target from the map expansion.

mod dataset;
pub mod fixture;
mod index;
pub mod lidar;
pub mod map;
pub mod raster;
mod reader;
#[allow(missing_docs)]
mod split_lists;
pub mod splits;
pub mod tables;

pub use crate::camera_image::decode_image;
pub use dataset::NuScenesSplit;
pub use map::{BevMapTarget, MapClass, MapExpansion, MapGeometry};
pub use reader::{KeyframeSummary, LIDAR_CHANNEL, MultiSweep, NuScenes};
pub use splits::{CustomSplits, Split};
pub use tables::{DetectionClass, Tables};
