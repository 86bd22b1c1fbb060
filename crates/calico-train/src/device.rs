//! The compute device a run trains on.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The compute device: `cpu` or `cuda:N` (the latter needs the crate's `cuda` feature).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSpec {
    /// The CPU (candle and rayon use every available core).
    Cpu,
    /// CUDA device `ordinal`.
    Cuda(usize),
}

impl FromStr for DeviceSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        if s == "cpu" {
            return Ok(DeviceSpec::Cpu);
        }
        let n = s
            .strip_prefix("cuda:")
            .or(if s == "cuda" { Some("0") } else { None });
        match n.map(str::parse::<usize>) {
            Some(Ok(n)) => Ok(DeviceSpec::Cuda(n)),
            _ => Err(Error::InvalidArgument(format!(
                "unknown device `{s}` (expected cpu or cuda:N)"
            ))),
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = Error;
    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> String {
        d.to_string()
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// The candle device; `cuda:N` fails with a clear message unless built with the `cuda` feature.
    pub fn device(self) -> Result<candle_core::Device> {
        match self {
            DeviceSpec::Cpu => Ok(candle_core::Device::Cpu),
            DeviceSpec::Cuda(n) if cfg!(feature = "cuda") => Ok(candle_core::Device::new_cuda(n)?),
            DeviceSpec::Cuda(n) => Err(Error::InvalidArgument(format!(
                "device cuda:{n} needs a build with the `cuda` feature (cargo run -p xtask --features cuda -- pretrain ...)"
            ))),
        }
    }
}
