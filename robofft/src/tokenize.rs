//! `robofft tokenize`: what the policy's tokenizer makes of a text — ids and pieces — and the exact prompts
//! for it (openpi's rules): π0's (and π0.5's without discrete state) `[BOS] + text + "\n"`, and π0.5's
//! `[BOS] + "Task: {text}, State: {bins};\nAction: "` with the state normalised by the checkpoint's stats.

use anyhow::{bail, Context, Result};
use robofft_model::norm_stats::NormMode;
use robofft_model::tokenizer::{clean_prompt, state_prompt};
use robofft_policy::Bundle;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct TokenizeArgs {
    /// The checkpoint whose tokenizer and prompt length to use.
    #[arg(long)]
    checkpoint: PathBuf,
    /// A tokenizer file instead of the checkpoint's (`tokenizer.json` or a SentencePiece `.model`).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// The robot state (raw, comma-separated) for π0.5's discrete-state prompt; without it, an example state
    /// that normalises to 0 in every dim.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    state: Option<Vec<f32>>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// The text, e.g. a LIBERO instruction.
    text: String,
}

pub fn run(a: TokenizeArgs) -> Result<()> {
    // The bundle without its weights: the architecture, norm stats, conventions and the tokenizer in force.
    let bundle = Bundle::open(&a.checkpoint)?;
    let (path, tok) = bundle.tokenizer(a.tokenizer.as_deref())?;
    let (ck, io) = (&bundle.checkpoint, &bundle.conventions);
    let ids = tok.encode_text(&a.text)?;
    let pieces: Vec<String> = ids.iter().map(|&i| tok.piece(i).unwrap_or_else(|| format!("<id {i}>"))).collect();
    let max_len = ck.config.max_token_len;
    let (prompt_ids, mask, truncated) = tok.encode(&a.text, max_len)?;
    let real = mask.iter().filter(|&&m| m).count();
    // π0.5's form: the state normalised as the policy normalises it (quantiles for π0.5 unless overridden).
    let normalized: Vec<f32> = match (&a.state, &ck.norm_stats) {
        (Some(raw), Some((_, stats))) => {
            let mode = if ck.config.pi05 { io.normalization } else { NormMode::Quantile };
            stats.state.normalize(raw, mode).with_context(|| format!("--state with the norm stats of {}", a.checkpoint.display()))?
        }
        (Some(_), None) => bail!("--state needs the checkpoint's norm stats to normalise it, and {} has none", a.checkpoint.display()),
        (None, _) => vec![0.0; ck.norm_stats.as_ref().map_or(8, |(_, s)| s.state.dim().min(ck.config.state_dim))],
    };
    let text05 = state_prompt(&a.text, &normalized);
    let (ids05, mask05, truncated05) = tok.encode_with_state(&a.text, &normalized, ck.config.max_token_len)?;
    let real05 = mask05.iter().filter(|&&m| m).count();
    let used = if ck.config.discrete_state_input { "pi05_discrete_state" } else { "pi0" };
    if a.json {
        let v = serde_json::json!({
            "tokenizer": path.display().to_string(), "ids": ids, "pieces": pieces, "policy_uses": used,
            "prompt_text": clean_prompt(&a.text), "prompt_ids": prompt_ids, "prompt_mask": mask, "truncated": truncated,
            "pi05_prompt_text": text05, "pi05_prompt_ids": ids05, "pi05_prompt_mask": mask05, "pi05_truncated": truncated05,
        });
        println!("{v}");
        return Ok(());
    }
    println!("tokenizer   {} ({} pieces)", path.display(), tok.vocab_size());
    println!("ids         {ids:?}");
    println!("pieces      {pieces:?}");
    let mark = |form: &str| if form == used { "  ← this policy's form" } else { "" };
    println!(
        "π0 prompt   <bos> + {:?} + \"\\n\", {real} of {max_len} tokens{}{}",
        clean_prompt(&a.text),
        if truncated { " (truncated)" } else { "" },
        mark("pi0")
    );
    println!("            {:?}", &prompt_ids[..real]);
    println!(
        "π0.5 prompt <bos> + {text05:?}, {real05} of {max_len} tokens{}{}{}",
        if truncated05 { " (truncated)" } else { "" },
        if a.state.is_none() { " (example state: pass --state)" } else { "" },
        mark("pi05_discrete_state")
    );
    println!("            {:?}", &ids05[..real05]);
    Ok(())
}
