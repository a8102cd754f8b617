//! A bundle rewritten whole in another ecosystem's form (`robofft convert`, and `robofft export` of a run's
//! checkpoint): the weights streamed from the source file (a run checkpoint: its base with the trained tensors
//! put in; never the whole model in memory), with the tokenizer, the norm stats under the source's openpi
//! asset id, lerobot's processor files for the lerobot layout, the config, and `robofft_io.json` with the
//! conventions in force. It writes through the same checkpoint writer as [`crate::LoadedPolicy::write`], but
//! from the opened [`Bundle`], since the weights are never loaded.

use crate::conventions::conventions_out;
use crate::Bundle;
use anyhow::{Context, Result};
use candle_core::{DType, Device};
use robofft_model::checkpoint::{write_checkpoint_dir, CheckpointFiles, WeightsOut};
use robofft_model::tokenizer::PromptTokenizer;
use robofft_model::weights::Layout;
use std::path::{Path, PathBuf};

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
    if robofft_model::flow_mlp::non_pi0_family(src)?.is_some() {
        // A flow MLP bundle has one layout (canonical names, f32): the copy is checked whole and written anew.
        anyhow::ensure!(tokenizer.is_none(), "{} holds a flow MLP policy, which reads no prompt: drop --tokenizer", src.display());
        anyhow::ensure!(dtype == DType::F32, "{} holds a flow MLP policy, written in f32 only (its master weights; 9 MB at ReinFlow's size)", src.display());
        let b = robofft_model::flow_mlp::FlowMlpBundle::open(src)?;
        let params = b.load(&Device::Cpu)?;
        robofft_model::flow_mlp::write_bundle(out, &b.config, params.tensors(), &b.norm, replace)?;
        let _ = layout;
        return Ok(format!("flow MLP {:?}, {} tensors", b.config.architecture, params.tensors().len()));
    }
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
