//! The compute device a run trains on.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The compute device: `cpu`, `cuda:N`, or `cuda`, the GPU of this process's local rank (the CUDA ones need the
/// crate's `cuda` feature).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSpec {
    /// The CPU (candle and rayon use every available core).
    Cpu,
    /// CUDA device `ordinal`.
    Cuda(usize),
    /// `cuda`: the CUDA device of this process's local rank, as the launcher's environment gives it
    /// ([`calico_dist::Launch`]: `cuda:<local_rank>` under `mpirun` or `srun`, `cuda:0` alone). It is resolved
    /// when the device is made, so a run's stored config names no one rank's GPU and a resume on another
    /// layout of ranks per machine picks its own.
    CudaLocalRank,
}

impl FromStr for DeviceSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        if s == "cpu" {
            return Ok(DeviceSpec::Cpu);
        }
        if s == "cuda" {
            return Ok(DeviceSpec::CudaLocalRank);
        }
        match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => Ok(DeviceSpec::Cuda(n)),
            _ => Err(Error::InvalidArgument(format!(
                "unknown device `{s}` (expected cpu, cuda:N, or cuda for the local rank's GPU)"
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
            DeviceSpec::CudaLocalRank => write!(f, "cuda"),
        }
    }
}

impl DeviceSpec {
    /// The device this spec names for a process of local rank `local_rank`: [`DeviceSpec::CudaLocalRank`]
    /// becomes `cuda:<local_rank>`, the others stay.
    pub fn for_local_rank(self, local_rank: usize) -> DeviceSpec {
        match self {
            DeviceSpec::CudaLocalRank => DeviceSpec::Cuda(local_rank),
            other => other,
        }
    }

    /// The candle device (`cuda` resolved with this process's launch, as [`DeviceSpec::for_local_rank`] does);
    /// a CUDA device fails with a clear message unless built with the `cuda` feature.
    pub fn device(self) -> Result<candle_core::Device> {
        let ordinal = match self {
            DeviceSpec::Cpu => return Ok(candle_core::Device::Cpu),
            DeviceSpec::Cuda(n) => n,
            DeviceSpec::CudaLocalRank => calico_dist::Launch::detect().local_rank,
        };
        if cfg!(feature = "cuda") {
            Ok(candle_core::Device::new_cuda(ordinal)?)
        } else {
            Err(Error::InvalidArgument(format!(
                "device {self} (cuda:{ordinal}) needs a build with the `cuda` feature (cargo run -p xtask --features \
                 cuda -- pretrain ...)"
            )))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_print_and_resolve_the_local_rank() {
        for (text, spec) in [
            ("cpu", DeviceSpec::Cpu),
            ("cuda:3", DeviceSpec::Cuda(3)),
            ("cuda", DeviceSpec::CudaLocalRank),
        ] {
            assert_eq!(text.parse::<DeviceSpec>().unwrap(), spec);
            assert_eq!(spec.to_string(), text);
        }
        for bad in ["gpu", "cuda:", "cuda:-1", "cuda:x", "CPU"] {
            let err = bad.parse::<DeviceSpec>().unwrap_err().to_string();
            assert!(err.contains(&format!("`{bad}`")), "{err}");
        }
        assert_eq!(DeviceSpec::CudaLocalRank.for_local_rank(2), DeviceSpec::Cuda(2));
        assert_eq!(DeviceSpec::Cuda(1).for_local_rank(2), DeviceSpec::Cuda(1));
        assert_eq!(DeviceSpec::Cpu.for_local_rank(2), DeviceSpec::Cpu);
        if !cfg!(feature = "cuda") {
            let err = DeviceSpec::CudaLocalRank.device().unwrap_err().to_string();
            assert!(
                err.contains("device cuda (cuda:0) needs a build with the `cuda` feature"),
                "{err}"
            );
        }
    }
}
