//! Where tensors live: `cpu`, `cuda` (GPU 0) or `cuda:N` — the one parser behind `run.device` and every
//! command's `--device`. Not a `ValueEnum`: `cuda:N` carries a number, so clap parses it through
//! [`DeviceSpec`]'s `FromStr`, whose error lists the forms.

use anyhow::{bail, Result};
use candle_core::Device;

/// A device named on the command line or in a run config, checked but not yet opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceSpec {
    Cpu,
    Cuda(usize),
}

impl std::str::FromStr for DeviceSpec {
    type Err = String;
    fn from_str(spec: &str) -> std::result::Result<Self, String> {
        match spec.trim() {
            "cpu" => Ok(DeviceSpec::Cpu),
            "cuda" => Ok(DeviceSpec::Cuda(0)),
            s => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(n)) => Ok(DeviceSpec::Cuda(n)),
                _ => Err(format!("device `{}` is not one of cpu, cuda, cuda:N", spec.trim())),
            },
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// Opens the device. A CUDA device in a build without the `cuda` feature, or on a machine without a usable
    /// driver, is an error that says which.
    pub fn open(self) -> Result<Device> {
        let ordinal = match self {
            DeviceSpec::Cpu => return Ok(Device::Cpu),
            DeviceSpec::Cuda(n) => n,
        };
        if !cfg!(feature = "cuda") {
            bail!("device `{self}`: this robofft was built without CUDA support; rebuild with `cargo build --release --features cuda`");
        }
        Device::new_cuda(ordinal)
            .map_err(|e| anyhow::anyhow!("device `{self}`: no usable CUDA device {ordinal} ({e}); is the NVIDIA driver installed and the GPU visible?"))
    }
}

/// `cpu`, `cuda` or `cuda:N`, opened.
pub fn parse(spec: &str) -> Result<Device> {
    spec.parse::<DeviceSpec>().map_err(anyhow::Error::msg)?.open()
}

/// Checks a device spec without opening the device (config validation before any work starts).
pub fn check(spec: &str) -> Result<()> {
    match spec.parse::<DeviceSpec>() {
        Ok(_) => Ok(()),
        Err(_) => bail!("run.device = `{}` is not one of cpu, cuda, cuda:N", spec.trim()),
    }
}
