//! Where tensors live: `cpu`, `cuda` (GPU 0) or `cuda:N` — the one parser behind `run.device` and every
//! command's `--device`.

use anyhow::{bail, Result};
use candle_core::Device;

/// `cpu`, `cuda` or `cuda:N`. A CUDA device in a build without the `cuda` feature, or on a machine without a
/// usable driver, is an error that says which.
pub fn parse(spec: &str) -> Result<Device> {
    let spec = spec.trim();
    let ordinal = match spec {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        s => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => bail!("device `{spec}` is not one of cpu, cuda, cuda:N"),
        },
    };
    if !cfg!(feature = "cuda") {
        bail!("device `{spec}`: this robofft was built without CUDA support; rebuild with `cargo build --release --features cuda`");
    }
    Device::new_cuda(ordinal)
        .map_err(|e| anyhow::anyhow!("device `{spec}`: no usable CUDA device {ordinal} ({e}); is the NVIDIA driver installed and the GPU visible?"))
}

/// Checks a device spec without opening the device (config validation before any work starts).
pub fn check(spec: &str) -> Result<()> {
    match spec.trim() {
        "cpu" | "cuda" => Ok(()),
        s if s.strip_prefix("cuda:").is_some_and(|n| n.parse::<usize>().is_ok()) => Ok(()),
        s => bail!("run.device = `{s}` is not one of cpu, cuda, cuda:N"),
    }
}
