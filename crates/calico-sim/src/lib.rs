//! calico-sim (skeleton; see docs/architecture.md).

mod error;

pub use error::{Error, Result};
