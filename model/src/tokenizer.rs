//! Prompt tokenisation with openpi's rules (`models/tokenizer.py`): clean the text (strip, `_`→space,
//! newline→space), `[BOS] + encode(text) + encode("\n")`, truncate or right-pad with id 0 to the prompt
//! length, with a mask of the real tokens. Works with any HF `tokenizer.json` (PaliGemma's in real use).

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};
use tokenizers::Tokenizer;

pub struct PromptTokenizer {
    tokenizer: Tokenizer,
    bos_id: u32,
    path: PathBuf,
    /// The `tokenizer.json` it was read from, byte for byte: written beside weights trained with it.
    json: Vec<u8>,
}

pub fn clean_prompt(text: &str) -> String {
    text.trim().replace(['_', '\n'], " ")
}

impl PromptTokenizer {
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(crate::error::io_err(path))?;
        Self::from_bytes(&bytes, path)
    }

    /// From the contents of a `tokenizer.json` (`origin` names it in errors).
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self> {
        let tokenizer = Tokenizer::from_bytes(bytes).map_err(|e| Error::Tokenizer { path: origin.into(), msg: e.to_string() })?;
        let bos_id = tokenizer.token_to_id("<bos>").ok_or_else(|| Error::Tokenizer { path: origin.into(), msg: "has no `<bos>` token".into() })?;
        Ok(Self { tokenizer, bos_id, path: origin.into(), json: bytes.to_vec() })
    }

    /// The built-in tiny tokenizer (see [`tiny_tokenizer_json`]) for a model with `vocab_size` ids.
    pub fn tiny(vocab_size: usize) -> Result<Self> {
        let json = serde_json::to_vec_pretty(&tiny_tokenizer_json(vocab_size)?).expect("serialisable");
        Self::from_bytes(&json, Path::new("<built-in tiny tokenizer>"))
    }

    /// The `tokenizer.json` bytes this tokenizer was built from.
    pub fn json_bytes(&self) -> &[u8] {
        &self.json
    }

    pub fn vocab_size(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }

    fn encode_plain(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self.tokenizer.encode(text, false).map_err(|e| Error::Tokenizer { path: self.path.clone(), msg: e.to_string() })?;
        Ok(enc.get_ids().to_vec())
    }

    /// Token ids (length `max_len`) and the mask of real tokens. Returns also whether it truncated.
    pub fn encode(&self, prompt: &str, max_len: usize) -> Result<(Vec<u32>, Vec<bool>, bool)> {
        let mut ids = vec![self.bos_id];
        ids.extend(self.encode_plain(&clean_prompt(prompt))?);
        ids.extend(self.encode_plain("\n")?);
        let truncated = ids.len() > max_len;
        ids.truncate(max_len);
        let n = ids.len();
        ids.resize(max_len, 0);
        let mask = (0..max_len).map(|i| i < n).collect();
        Ok((ids, mask, truncated))
    }
}

/// Words of LIBERO's instructions and of the built-in task, given whole-word pieces in the tiny vocabulary.
const TINY_WORDS: &[&str] = &[
    "pick",
    "up",
    "the",
    "and",
    "place",
    "it",
    "on",
    "in",
    "put",
    "open",
    "close",
    "turn",
    "push",
    "of",
    "to",
    "top",
    "black",
    "bowl",
    "plate",
    "between",
    "next",
    "from",
    "table",
    "center",
    "drawer",
    "cabinet",
    "stove",
    "wooden",
    "ramekin",
    "cookie",
    "box",
    "basket",
    "mug",
    "microwave",
    "reach",
    "go",
    "target",
    "red",
    "green",
    "blue",
    "yellow",
    "white",
    "purple",
    "orange",
    "cyan",
    "left",
    "right",
    "front",
    "back",
    "move",
    "a",
    "ketchup",
    "butter",
    "cheese",
    "milk",
    "soup",
    "sauce",
    "bottle",
    "wine",
    "rack",
    "shelf",
    "cream",
    "alphabet",
    "tomato",
    "salad",
    "dressing",
    "chocolate",
    "pudding",
    "orange_juice",
    "bbq",
    "cabinet",
    "flat",
];

/// A small Gemma-style tokenizer (unigram, SentencePiece `▁` word marks without a dummy prefix as in Gemma, byte fallback, `<pad>`=0,
/// `<eos>`=1, `<bos>`=2 as in Gemma) for the tiny model. Serialised as a standard `tokenizer.json`.
pub fn tiny_tokenizer_json(vocab_size: usize) -> Result<serde_json::Value> {
    let mut vocab: Vec<(String, f64)> = vec![("<pad>".into(), 0.0), ("<eos>".into(), 0.0), ("<bos>".into(), 0.0), ("<unk>".into(), 0.0), ("\n".into(), -1.0)];
    for b in 0..=255u8 {
        vocab.push((format!("<0x{b:02X}>"), -20.0));
    }
    vocab.push(("▁".into(), -5.0));
    for c in ('a'..='z').chain('0'..='9') {
        vocab.push((c.to_string(), -6.0));
        vocab.push((format!("▁{c}"), -6.5));
    }
    for p in [",", ".", "!", "?", "'", "-", ":", ";"] {
        vocab.push((p.to_string(), -6.0));
    }
    let mut seen = std::collections::HashSet::new();
    for w in TINY_WORDS {
        if seen.insert(*w) {
            vocab.push((format!("▁{w}"), -2.0));
            vocab.push((w.to_string(), -2.5));
        }
    }
    if vocab.len() > vocab_size {
        return Err(Error::Input(format!("tiny tokenizer needs {} ids, the model's vocab_size is {vocab_size}", vocab.len())));
    }
    let added: Vec<serde_json::Value> = ["<pad>", "<eos>", "<bos>", "<unk>"]
        .iter()
        .enumerate()
        .map(|(i, t)| serde_json::json!({"id": i, "content": t, "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}))
        .collect();
    Ok(serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "Replace", "pattern": {"String": " "}, "content": "▁"},
        "pre_tokenizer": null,
        "post_processor": null,
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "▁"}, "content": " "},
            {"type": "ByteFallback"},
            {"type": "Fuse"}
        ]},
        "model": {"type": "Unigram", "unk_id": 3, "vocab": vocab, "byte_fallback": true}
    }))
}
