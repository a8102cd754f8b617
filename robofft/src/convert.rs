//! `robofft convert IN OUT --layout openpi|lerobot`: any checkpoint robofft reads (openpi-converted, RLinf,
//! lerobot, robofft; π0 or π0.5) rewritten in one ecosystem's form, with what that ecosystem needs beside the
//! weights: the tokenizer, the norm stats as openpi's `assets/<id>/norm_stats.json` (the source's asset id kept,
//! so openpi's LIBERO conventions still apply), lerobot's processor files for the lerobot layout, the config,
//! and `robofft_io.json` with the conventions in force. `robofft export` writes a run's checkpoint the same way.

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use robofft_model::checkpoint::{write_checkpoint_dir, CheckpointFiles, WeightsOut};
use robofft_model::tokenizer::PromptTokenizer;
use robofft_model::weights::Layout;
use robofft_policy::conventions::conventions_out;
use robofft_policy::Bundle;
use robofft_run::choices::{DTypeArg, LayoutArg};
use std::path::{Path, PathBuf};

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
    #[arg(long)]
    force: bool,
}

pub fn run(a: ConvertArgs) -> Result<()> {
    let (layout, dtype): (Layout, DType) = (a.layout.into(), a.dtype.into());
    // Replacing an output that is, or holds, the input would delete what is being read.
    if robofft_model::owned::contains(&a.out, &a.input) {
        bail!("the output {} is or contains the input {}; write the conversion elsewhere", a.out.display(), a.input.display());
    }
    crate::export::check_out_dir(&a.out, a.force)?;
    let summary = convert_dir(&a.input, &a.out, layout, dtype, a.tokenizer.as_deref(), a.force)?;
    println!("{summary}");
    Ok(())
}

/// The openpi asset id the source's norm stats live under (`assets/<id>/…` or RLinf's `<org>/<dataset>/…`).
fn asset_id(dir: &Path, stats: &Path) -> Option<String> {
    let rel = stats.strip_prefix(dir).ok()?.parent()?;
    let rel = rel.strip_prefix("assets").unwrap_or(rel);
    let id = rel.to_string_lossy().replace('\\', "/");
    (!id.is_empty()).then_some(id)
}

/// Reads the checkpoint in `src` and writes it to `out` in `layout`; returns a one-line summary.
/// `replace`: `--force` (a checkpoint robofft wrote at `out` may be replaced).
pub fn convert_dir(src: &Path, out: &Path, layout: Layout, dtype: DType, tokenizer: Option<&Path>, replace: bool) -> Result<String> {
    let Bundle { checkpoint: ck, conventions } = Bundle::open(src).with_context(|| format!("reading {}", src.display()))?;
    // Streamed from the source file (a run checkpoint: its base, with the trained tensors put in): never the
    // whole model in memory.
    if let Some((_, base)) = &ck.trained {
        base.verify(src)?;
    }
    let overlay = ck.trained_tensors(&Device::Cpu)?;
    let header = ck.inspect_weights()?;
    // A checkpoint without its tokenizer (RLinf's) gets the one robofft would use for it.
    let tok_path = match tokenizer {
        Some(p) => Some(p.to_path_buf()),
        None => ck.find_tokenizer(None).ok(),
    };
    // Parsed before anything is written (a tokenizer that does not load would ship a broken checkpoint), and
    // written under the canonical name of its format, never the file's own name (which could be
    // `model.safetensors` or `config.json` and replace the converted weights or config).
    let tok = match &tok_path {
        Some(p) => Some(PromptTokenizer::from_file(p).with_context(|| format!("the tokenizer to ship, {}", p.display()))?),
        None => None,
    };
    let config_json: serde_json::Value =
        serde_json::from_slice(&robofft_model::fsio::read_regular(&src.join("config.json"), robofft_model::fsio::MAX_TEXT_BYTES)?).unwrap_or_default();
    let n_action_steps = config_json.get("n_action_steps").and_then(|v| v.as_u64()).map_or(ck.config.action_horizon.min(5), |n| n as usize);
    let settings = conventions.settings();
    let settings_bytes = settings.to_bytes();
    let asset = ck.norm_stats.as_ref().and_then(|(p, _)| asset_id(src, p)).filter(|id| !id.starts_with("policy_")).unwrap_or_else(|| "robofft".into());
    write_checkpoint_dir(
        out,
        &CheckpointFiles {
            config: &ck.config,
            weights: WeightsOut::Merged { base: &ck.weights_path, overlay: &overlay, lora: ck.lora.map(|l| l.alpha) },
            layout,
            dtype,
            tokenizer: tok.as_ref().map(|t| (t.file_name(), t.file_bytes())),
            conventions: Some(conventions_out(&settings, &settings_bytes, &ck.config)),
            norm_stats: ck.norm_stats.as_ref().map(|(_, s)| s),
            asset_id: &asset,
            n_action_steps,
        },
        replace,
    )
    .with_context(|| format!("writing {}", out.display()))?;
    let what = |o: Option<&PathBuf>| o.map_or("none".to_string(), |p| p.display().to_string());
    let from = match &ck.trained {
        Some((_, base)) => format!("{} trained tensors over {}, {} layout", overlay.len(), base.weights.display(), header.layout.name()),
        None => format!("{} layout", header.layout.name()),
    };
    Ok(format!(
        "{} {} ({from}) → {} ({} layout, {dtype:?}); tokenizer {}, norm stats {} (asset `{asset}`), {}",
        ck.config.variant_name(),
        src.display(),
        out.display(),
        layout.name(),
        what(tok_path.as_ref()),
        what(ck.norm_stats.as_ref().map(|(p, _)| p)),
        conventions.why
    ))
}
