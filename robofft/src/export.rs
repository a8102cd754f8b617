//! `robofft export`: a run's checkpoint (`checkpoints/<iteration>/pretrained_model`) → a standalone
//! checkpoint directory in lerobot's or openpi's key layout (config.json, model.safetensors, tokenizer.json,
//! norm stats under assets/), loadable by lerobot/openpi and by robofft itself.

use anyhow::{bail, Result};
use candle_core::DType;
use robofft_model::owned;
use robofft_model::weights::Layout;
use robofft_run::choices::{DTypeArg, LayoutArg};
use robofft_run::run_dir::RunDir;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct ExportArgs {
    /// The run directory.
    #[arg(long)]
    run: PathBuf,
    /// Iteration to export (default: checkpoints/last).
    #[arg(long)]
    step: Option<usize>,
    /// The checkpoint directory to write.
    #[arg(long)]
    out: PathBuf,
    /// lerobot (`model.`-prefixed keys) or openpi (openpi-converted keys).
    #[arg(long, default_value = "lerobot")]
    layout: LayoutArg,
    /// f32 or bf16 (openpi's released weights are bf16).
    #[arg(long, default_value = "f32")]
    dtype: DTypeArg,
    /// Replace an --out checkpoint robofft wrote (its `.robofft` marker) that holds nothing else.
    #[arg(long)]
    force: bool,
}

pub fn run(a: ExportArgs) -> Result<()> {
    let layout: Layout = a.layout.into();
    let it = export_run(&a.run, a.step, &a.out, layout, a.dtype.into(), a.force)?;
    println!("exported iteration {it} of {} → {} ({} layout, {})", a.run.display(), a.out.display(), layout.name(), a.dtype.name());
    Ok(())
}

/// `out` may be written when it does not exist or is an empty directory; with `force` also when it is a
/// checkpoint robofft wrote that holds nothing else (which is then replaced). Anything else is refused with
/// the foreign files named. Checked up front so that no work is wasted; `write_checkpoint_dir` checks again.
pub fn check_out_dir(out: &Path, force: bool) -> Result<()> {
    owned::check_writable(out, owned::Kind::Checkpoint, force, "--force", &owned::checkpoint_foreign)?;
    Ok(())
}

/// Exports iteration `step` (default: the newest usable one, announcing any newer one it passes over) of a
/// run; returns the iteration. `replace`: `--force`.
pub fn export_run(run: &Path, step: Option<usize>, out: &Path, layout: Layout, dtype: DType, replace: bool) -> Result<usize> {
    if !run.join("config.toml").is_file() {
        bail!("{} is not a robofft run directory (no config.toml); to convert a checkpoint directory, give the run that holds it", run.display());
    }
    // Neither over the run (nor any of its checkpoints) nor into it: the run is the input.
    owned::refuse_overlap(out, "--out", &[("the run", run)])?;
    check_out_dir(out, replace)?;
    let rd = RunDir { root: run.to_path_buf() };
    let (it, dir) = match step {
        Some(_) => rd.find_checkpoint(step)?,
        None => {
            let (found, unusable) = rd.newest_valid_checkpoint()?;
            // None usable: find_checkpoint says so, with every reason.
            let found = match found {
                Some(f) => f,
                None => rd.find_checkpoint(None)?,
            };
            for (d, why) in &unusable {
                eprintln!("warning: {} is unusable ({why}); exporting the newest usable checkpoint, iteration {}, instead", d.display(), found.0);
            }
            found
        }
    };
    robofft_policy::convert::convert_dir(&dir.join("pretrained_model"), out, layout, dtype, None, replace).map_err(|e| {
        if !dir.exists() {
            // A running run prunes its old checkpoints (`run.keep`): this one went while it was being read.
            anyhow::anyhow!(
                "checkpoint {} was removed while it was being exported — a run still writing to {} prunes old checkpoints (run.keep); export again, or name a kept one with --step",
                dir.display(),
                run.display()
            )
        } else {
            e.context(format!("exporting {} to {}", dir.display(), out.display()))
        }
    })?;
    Ok(it)
}
