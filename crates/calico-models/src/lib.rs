//! calico-models (being written; see docs/architecture.md).

mod error;

pub mod camera;
pub mod config;
pub mod decoder;
pub mod fuser;
pub mod heads;
pub mod lidar;
pub mod model;
pub mod nn;

pub use error::{Error, Result};
