//! `<run>/provenance.json`: how a run was made, so that it can be made again. One entry per session of the run
//! — its start and each resume — appended, never rewritten: robofft's version, the git commit it was built
//! from and whether its sources had uncommitted changes to it, the command line, the host, its CPU and GPU, the device the run asked for, the session's start time
//! (UTC), the `--set` overrides of that session and the resolved config it ran with. The first session's config
//! is therefore kept even after resumes with `--set` have rewritten config.toml.

use crate::run_dir::RunDir;
use anyhow::{Context, Result};
use serde_json::{json, Value};

/// The provenance file's name in the run directory.
pub const FILE: &str = "provenance.json";

/// robofft's version and the commit it was built from (`unknown` outside a git checkout).
pub fn build() -> Value {
    // git_dirty: the binary was built from sources with uncommitted changes to that commit ("unknown" outside git).
    let dirty = match env!("ROBOFFT_GIT_DIRTY") {
        "true" => json!(true),
        "false" => json!(false),
        other => json!(other),
    };
    json!({ "version": env!("CARGO_PKG_VERSION"), "git_commit": env!("ROBOFFT_GIT_COMMIT"), "git_dirty": dirty })
}

/// The CPU's model name and the number of logical CPUs this process may use.
fn cpu() -> Value {
    // /proc is the kernel's, not a user file: read whole, it is small.
    #[allow(clippy::disallowed_methods)]
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info.lines().find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')).map(|(_, m)| m.trim().to_string()));
    json!({ "model": model, "logical_cpus": std::thread::available_parallelism().map(|n| n.get()).ok() })
}

/// The NVIDIA GPUs the driver lists (`/proc/driver/nvidia/gpus/*/information`), by model; empty without one.
fn gpus() -> Value {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir("/proc/driver/nvidia/gpus") {
        for e in rd.flatten() {
            #[allow(clippy::disallowed_methods)]
            let info = std::fs::read_to_string(e.path().join("information")).unwrap_or_default();
            if let Some(m) = info.lines().find_map(|l| l.strip_prefix("Model:")) {
                out.push(Value::String(m.trim().to_string()));
            }
        }
    }
    Value::Array(out)
}

/// Appends this session's entry (`kind` "start" or "resume") to the run's provenance.json, atomically. A file
/// that is not robofft's JSON (damaged by hand) is refused with its path rather than replaced.
pub fn append_session(rd: &RunDir, kind: &str, overrides: &[String], device: &str, resolved_config: &str) -> Result<()> {
    let path = rd.root.join(FILE);
    let mut doc: Value = if path.exists() {
        let text = robofft_model::fsio::read_text(&path, robofft_model::fsio::MAX_TEXT_BYTES)?;
        serde_json::from_str(&text).with_context(|| format!("{} is not the JSON robofft writes; move it away to go on", path.display()))?
    } else {
        json!({ "sessions": [] })
    };
    let sessions = doc.get_mut("sessions").and_then(Value::as_array_mut).with_context(|| format!("{} has no \"sessions\" list", path.display()))?;
    sessions.push(json!({
        "kind": kind,
        "started_at": crate::log::utc_now_rfc3339(),
        "robofft": build(),
        "command_line": std::env::args().collect::<Vec<_>>(),
        "working_directory": std::env::current_dir().ok().map(|d| d.display().to_string()),
        "host": crate::tensorboard::host_name(),
        "cpu": cpu(),
        "gpus": gpus(),
        "device": device,
        "overrides": overrides,
        "config": resolved_config,
    }));
    robofft_model::fsio::write_atomic(&path, serde_json::to_string_pretty(&doc)?.as_bytes())?;
    Ok(())
}
