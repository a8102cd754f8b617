//! Prompt tokenisation with openpi's rules (`models/tokenizer.py`): clean the text (strip, `_`→space,
//! newline→space), `[BOS] + encode(text) + encode("\n")` (π0, and π0.5 without discrete state), or π0.5's
//! `[BOS] + encode("Task: {text}, State: {bins};\nAction: ")` with the normalised state as 256-bin integers;
//! truncate or right-pad with id 0 to the prompt length, with a mask of the real tokens. Reads an HF `tokenizer.json` or a SentencePiece model
//! (`paligemma_tokenizer.model`, what openpi and RLinf use) directly.

use crate::error::{Error, Result};
use crate::sentencepiece::SentencePiece;
use std::path::{Path, PathBuf};
use tokenizers::Tokenizer;

enum Backend {
    Json(Box<Tokenizer>),
    SentencePiece(SentencePiece),
}

pub struct PromptTokenizer {
    backend: Backend,
    bos_id: u32,
    path: PathBuf,
    /// The file it was read from, byte for byte: written beside weights trained with it.
    bytes: Vec<u8>,
}

/// The names a tokenizer file has beside the weights: HF's and openpi's.
pub const TOKENIZER_FILES: [&str; 3] = ["tokenizer.json", "paligemma_tokenizer.model", "tokenizer.model"];

pub fn clean_prompt(text: &str) -> String {
    text.trim().replace(['_', '\n'], " ")
}

impl PromptTokenizer {
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = crate::fsio::read_regular(path, crate::fsio::MAX_TEXT_BYTES)?;
        Self::from_bytes(&bytes, path)
    }

    /// From the contents of a `tokenizer.json` or a SentencePiece model (told apart by their first byte: JSON
    /// opens with `{`, a serialised `ModelProto` with its pieces field); `origin` names it in errors.
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self> {
        // A `.json` name says JSON whatever the content: its problems are reported as a JSON tokenizer's.
        let named_json = origin.extension().is_some_and(|e| e.eq_ignore_ascii_case("json"));
        let json = named_json || bytes.iter().find(|b| !b.is_ascii_whitespace()) == Some(&b'{');
        if bytes.iter().all(u8::is_ascii_whitespace) {
            let what = if named_json { "an HF tokenizer.json (a JSON object)" } else { "a tokenizer.json or a SentencePiece model" };
            return Err(Error::Tokenizer { path: origin.into(), msg: format!("empty file; expected {what}") });
        }
        let backend = if json {
            let t = Tokenizer::from_bytes(bytes).map_err(|e| Error::Tokenizer { path: origin.into(), msg: format!("not a valid HF tokenizer.json: {e}") })?;
            Backend::Json(Box::new(t))
        } else {
            Backend::SentencePiece(SentencePiece::from_bytes(bytes, origin)?)
        };
        let bos_id = match &backend {
            Backend::Json(t) => t.token_to_id("<bos>"),
            Backend::SentencePiece(sp) => sp.bos_id(),
        }
        .ok_or_else(|| Error::Tokenizer { path: origin.into(), msg: "has no `<bos>` token".into() })?;
        Ok(Self { backend, bos_id, path: origin.into(), bytes: bytes.to_vec() })
    }

    /// The file name this tokenizer is written under beside weights.
    pub fn file_name(&self) -> &'static str {
        match self.backend {
            Backend::Json(_) => "tokenizer.json",
            Backend::SentencePiece(_) => "paligemma_tokenizer.model",
        }
    }

    /// Where it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The piece of an id (for display).
    pub fn piece(&self, id: u32) -> Option<String> {
        match &self.backend {
            Backend::Json(t) => t.id_to_token(id),
            Backend::SentencePiece(sp) => sp.id_to_piece(id).map(str::to_string),
        }
    }

    /// Ids of `text` as the tokenizer alone gives them (no BOS, no cleaning).
    pub fn encode_text(&self, text: &str) -> Result<Vec<u32>> {
        self.encode_plain(text)
    }

    /// The built-in tiny tokenizer (see [`tiny_tokenizer_json`]) for a model with `vocab_size` ids.
    pub fn tiny(vocab_size: usize) -> Result<Self> {
        let json = serde_json::to_vec_pretty(&tiny_tokenizer_json(vocab_size)?).expect("serialisable");
        Self::from_bytes(&json, Path::new("<built-in tiny tokenizer>"))
    }

    /// The bytes of the file this tokenizer was built from.
    pub fn file_bytes(&self) -> &[u8] {
        &self.bytes
    }

    pub fn vocab_size(&self) -> usize {
        match &self.backend {
            Backend::Json(t) => t.get_vocab_size(true),
            Backend::SentencePiece(sp) => sp.vocab_size(),
        }
    }

    fn encode_plain(&self, text: &str) -> Result<Vec<u32>> {
        match &self.backend {
            Backend::Json(t) => {
                let enc = t.encode(text, false).map_err(|e| Error::Tokenizer { path: self.path.clone(), msg: e.to_string() })?;
                Ok(enc.get_ids().to_vec())
            }
            Backend::SentencePiece(sp) => sp.encode(text),
        }
    }

    /// Token ids (length `max_len`) and the mask of real tokens. Returns also whether it truncated.
    pub fn encode(&self, prompt: &str, max_len: usize) -> Result<(Vec<u32>, Vec<bool>, bool)> {
        let mut ids = vec![self.bos_id];
        ids.extend(self.encode_plain(&clean_prompt(prompt))?);
        ids.extend(self.encode_plain("\n")?);
        Ok(pad_prompt(ids, max_len))
    }

    /// π0.5's prompt with the discrete state (`discrete_state_input`): `normalized_state` is the state after
    /// normalisation and before padding, as openpi's `TokenizePrompt` sees it.
    pub fn encode_with_state(&self, prompt: &str, normalized_state: &[f32], max_len: usize) -> Result<(Vec<u32>, Vec<bool>, bool)> {
        let mut ids = vec![self.bos_id];
        ids.extend(self.encode_plain(&state_prompt(prompt, normalized_state))?);
        Ok(pad_prompt(ids, max_len))
    }
}

/// openpi's `np.digitize(state, np.linspace(-1, 1, 257)[:-1]) - 1`: the number of the 256 left bin edges
/// −1, −1 + 2/256, … at or below the value, minus one (−1 below −1, 255 at or above 1 − 2/256).
pub fn state_bin(x: f32) -> i32 {
    let x = x as f64;
    // The edges −1 + k/128 are exact in f64, as numpy computes them.
    (0..256).take_while(|&k| -1.0 + k as f64 / 128.0 <= x).count() as i32 - 1
}

/// The text of π0.5's discrete-state prompt (before `[BOS]`).
pub fn state_prompt(prompt: &str, normalized_state: &[f32]) -> String {
    let bins: Vec<String> = normalized_state.iter().map(|&x| state_bin(x).to_string()).collect();
    format!("Task: {}, State: {};\nAction: ", clean_prompt(prompt), bins.join(" "))
}

/// Truncates or right-pads with id 0 to `max_len`: (ids, mask of real tokens, whether it truncated).
fn pad_prompt(mut ids: Vec<u32>, max_len: usize) -> (Vec<u32>, Vec<bool>, bool) {
    let truncated = ids.len() > max_len;
    ids.truncate(max_len);
    let n = ids.len();
    ids.resize(max_len, 0);
    let mask = (0..max_len).map(|i| i < n).collect();
    (ids, mask, truncated)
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
