//! `robofft export`: a run's checkpoint (`checkpoints/<iteration>/pretrained_model`) → a standalone
//! checkpoint directory in lerobot's or openpi's key layout (config.json, model.safetensors, tokenizer.json,
//! norm stats under assets/), loadable by lerobot/openpi and by robofft itself.

use crate::run_dir::RunDir;
use anyhow::{bail, Context, Result};
use candle_core::DType;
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
    let dtype = crate::convert::parse_dtype(&a.dtype)?;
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
    crate::convert::convert_dir(&dir.join("pretrained_model"), out, layout, dtype, None).with_context(|| format!("exporting to {}", out.display()))?;
    Ok(it)
}
