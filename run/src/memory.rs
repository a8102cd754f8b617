//! This process's resident memory, as Linux reports it in `/proc/self/status`: what a run prints around a
//! checkpoint save and what `robofft bench memory` measures.

use anyhow::{Context, Result};

/// A field of `/proc/self/status` in kB: `VmRSS:` (resident now), `VmHWM:` (peak since start or the last
/// [`reset_peak`]).
pub fn status_kb(field: &str) -> Result<u64> {
    // The kernel's own files, below: neither a FIFO nor a link anyone can plant.
    #[allow(clippy::disallowed_methods)]
    let s = std::fs::read_to_string("/proc/self/status")?;
    let line = s.lines().find(|l| l.starts_with(field)).with_context(|| format!("no {field} in /proc/self/status"))?;
    Ok(line.split_whitespace().nth(1).context("malformed status line")?.parse()?)
}

/// Resets this process's peak resident set (VmHWM) to its current size (Linux ≥ 4.0).
pub fn reset_peak() -> Result<()> {
    #[allow(clippy::disallowed_methods)]
    std::fs::write("/proc/self/clear_refs", "5").context("resetting the peak RSS (/proc/self/clear_refs)")
}
