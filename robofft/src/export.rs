//! `robofft export`: a run's checkpoint (`checkpoints/<iteration>/pretrained_model`) → a standalone
//! checkpoint directory in lerobot's or openpi's key layout (config.json, model.safetensors, tokenizer.json,
//! norm stats under assets/), loadable by lerobot/openpi and by robofft itself.

use crate::run_dir::RunDir;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use robofft_model::checkpoint::{write_checkpoint_dir, Checkpoint, CheckpointFiles};
use robofft_model::weights::Layout;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct ExportArgs {
    /// The run directory.
    #[arg(long)]
    run: PathBuf,
    /// Iteration to export (default: checkpoints/last).
    #[arg(long)]
    step: Option<usize>,
    #[arg(long)]
    out: PathBuf,
    /// lerobot (`model.`-prefixed keys) or openpi (openpi-converted keys).
    #[arg(long, default_value = "lerobot")]
    layout: String,
    /// f32 or bf16 (openpi's released weights are bf16).
    #[arg(long, default_value = "f32")]
    dtype: String,
    #[arg(long)]
    force: bool,
}

pub fn run(a: ExportArgs) -> Result<()> {
    let layout = Layout::parse(&a.layout).with_context(|| format!("unknown layout `{}`; choose lerobot or openpi", a.layout))?;
    let dtype = match a.dtype.as_str() {
        "f32" => DType::F32,
        "bf16" => DType::BF16,
        d => bail!("unknown dtype `{d}`; choose f32 or bf16"),
    };
    check_out_dir(&a.out, a.force)?;
    let it = export_run(&a.run, a.step, &a.out, layout, dtype)?;
    println!("exported iteration {it} of {} → {} ({} layout, {})", a.run.display(), a.out.display(), layout.name(), a.dtype);
    Ok(())
}

/// `out` may be written when it does not exist or is empty; with `force` also when it holds a checkpoint
/// (which is replaced). A directory of other files is never replaced.
pub fn check_out_dir(out: &Path, force: bool) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    if !out.is_dir() {
        bail!("--out {} is a file; give a directory path", out.display());
    }
    let empty = std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))?.next().is_none();
    let checkpoint = out.join("model.safetensors").exists() || out.join("config.json").exists();
    match (empty, checkpoint, force) {
        (true, _, _) | (_, true, true) => Ok(()),
        (_, true, false) => bail!("{} already holds a checkpoint; pass --force to replace it", out.display()),
        _ => bail!("{} holds other files (no checkpoint); choose another --out", out.display()),
    }
}

/// Exports iteration `step` (default: last) of a run; returns the iteration.
pub fn export_run(run: &Path, step: Option<usize>, out: &Path, layout: Layout, dtype: DType) -> Result<usize> {
    if !run.join("config.toml").is_file() {
        bail!("{} is not a robofft run directory (no config.toml); to convert a checkpoint directory, give the run that holds it", run.display());
    }
    let rd = RunDir { root: run.to_path_buf() };
    let (it, dir) = rd.find_checkpoint(step)?;
    let src = dir.join("pretrained_model");
    let ck = Checkpoint::open(&src)?;
    let loaded = ck.load_weights(&Device::Cpu)?;
    let tokenizer = match &ck.tokenizer_path {
        Some(p) => {
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "tokenizer.json".into());
            Some((name, std::fs::read(p).with_context(|| format!("reading {}", p.display()))?))
        }
        None => None,
    };
    let n_action_steps =
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(src.join("config.json"))?)?.get("n_action_steps").and_then(|v| v.as_u64()).unwrap_or(5)
            as usize;
    // Atomic: a failure (a full disk) leaves no half export, and an existing `out` (--force) is replaced only
    // once the new one is complete.
    write_checkpoint_dir(
        out,
        &CheckpointFiles {
            config: &ck.config,
            tensors: &loaded.tensors,
            layout,
            dtype,
            tokenizer: tokenizer.as_ref().map(|(n, b)| (n.as_str(), b.as_slice())),
            io: Some(&ck.io.settings()),
            norm_stats: ck.norm_stats.as_ref().map(|(_, s)| s),
            asset_id: "robofft",
            n_action_steps,
        },
    )
    .with_context(|| format!("exporting to {}", out.display()))?;
    Ok(it)
}
