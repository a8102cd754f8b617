//! `robofft tokenize`: what the policy's tokenizer makes of a text — ids and pieces — and the exact prompt
//! π0 sees for it (openpi's rules: cleaned text, `[BOS] + text + "\n"`, padded to the prompt length).

use anyhow::Result;
use robofft_model::checkpoint::Checkpoint;
use robofft_model::tokenizer::{clean_prompt, PromptTokenizer};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct TokenizeArgs {
    /// The checkpoint whose tokenizer and prompt length to use.
    #[arg(long)]
    checkpoint: PathBuf,
    /// A tokenizer file instead of the checkpoint's (`tokenizer.json` or a SentencePiece `.model`).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// The text, e.g. a LIBERO instruction.
    text: String,
}

pub fn run(a: TokenizeArgs) -> Result<()> {
    let ck = Checkpoint::open(&a.checkpoint)?;
    let path = ck.find_tokenizer(a.tokenizer.as_deref())?;
    let tok = PromptTokenizer::from_file(&path)?;
    let ids = tok.encode_text(&a.text)?;
    let pieces: Vec<String> = ids.iter().map(|&i| tok.piece(i).unwrap_or_else(|| format!("<id {i}>"))).collect();
    let max_len = ck.config.max_token_len;
    let (prompt_ids, mask, truncated) = tok.encode(&a.text, max_len)?;
    let real = mask.iter().filter(|&&m| m).count();
    if a.json {
        let v = serde_json::json!({
            "tokenizer": path.display().to_string(), "ids": ids, "pieces": pieces,
            "prompt_text": clean_prompt(&a.text), "prompt_ids": prompt_ids, "prompt_mask": mask, "truncated": truncated,
        });
        println!("{v}");
        return Ok(());
    }
    println!("tokenizer   {} ({} pieces)", path.display(), tok.vocab_size());
    println!("ids         {ids:?}");
    println!("pieces      {pieces:?}");
    println!("π0 prompt   <bos> + {:?} + \"\\n\", {real} of {max_len} tokens{}", clean_prompt(&a.text), if truncated { " (truncated)" } else { "" });
    println!("            {prompt_ids:?}");
    Ok(())
}
