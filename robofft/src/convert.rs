//! `robofft convert IN OUT --layout openpi|lerobot`: any checkpoint robofft reads (openpi-converted, RLinf,
//! lerobot, robofft; π0 or π0.5) rewritten in one ecosystem's form, with what that ecosystem needs beside the
//! weights: the tokenizer, the norm stats as openpi's `assets/<id>/norm_stats.json` (the source's asset id kept,
//! so openpi's LIBERO conventions still apply), lerobot's processor files for the lerobot layout, the config,
//! and `robofft_io.json` with the conventions in force. `robofft export` writes a run's checkpoint the same way
//! (`robofft_policy::convert`).

use anyhow::Result;
use candle_core::DType;
use robofft_model::weights::Layout;
use robofft_policy::convert::convert_dir;
use robofft_run::choices::{DTypeArg, LayoutArg};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ConvertArgs {
    /// The checkpoint directory to read.
    input: PathBuf,
    /// The directory to write (replaced only with --force, and only a checkpoint robofft wrote there).
    out: PathBuf,
    /// lerobot (`model.`-prefixed keys, processor files) or openpi (openpi-converted keys).
    #[arg(long)]
    layout: LayoutArg,
    /// f32, bf16 (openpi's released weights) or f16.
    #[arg(long, default_value = "f32")]
    dtype: DTypeArg,
    /// A tokenizer file to ship instead of the one the source has (or lacks, as RLinf's checkpoints do).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Replace an output checkpoint robofft wrote (its `.robofft` marker) that holds nothing else.
    #[arg(long)]
    force: bool,
}

pub fn run(a: ConvertArgs) -> Result<()> {
    let (layout, dtype): (Layout, DType) = (a.layout.into(), a.dtype.into());
    // Replacing an output that is, holds or lies in an input would delete or alter what is being read.
    let mut inputs = vec![("the input", a.input.as_path())];
    inputs.extend(a.tokenizer.as_deref().map(|t| ("--tokenizer", t)));
    robofft_model::owned::refuse_overlap(&a.out, "the output", &inputs)?;
    crate::export::check_out_dir(&a.out, a.force)?;
    let summary = convert_dir(&a.input, &a.out, layout, dtype, a.tokenizer.as_deref(), a.force)?;
    println!("{summary}");
    Ok(())
}
