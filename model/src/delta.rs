//! Checkpoints that cost what changed. With the VLM frozen, a finetuning run's checkpoint holds only the
//! tensors that differ from the weights it started from (`trained.safetensors`, canonical names, f32) and a
//! reference to those base weights (`base_weights.json`: the file, its size and its BLAKE3 content hash), not
//! a 13 GB copy of the whole model every `save_every`. Loading such a directory reads the base, checks it is
//! the very file the run trained from, and puts the trained tensors in place of the base's.

use crate::error::{io_err, Error, Result};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

/// The reference file of a delta checkpoint.
pub const BASE_FILE: &str = "base_weights.json";
/// The trained tensors of a delta checkpoint.
pub const TRAINED_FILE: &str = "trained.safetensors";

/// The frozen weights a run trained from: which file, and what it held.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseRef {
    /// The base `model.safetensors`: absolute, or relative to the checkpoint directory.
    pub weights: PathBuf,
    pub bytes: u64,
    /// BLAKE3 of the whole file, hex.
    pub blake3: String,
    /// The canonical names of the tensors in `trained.safetensors`, recorded when it is written, so a checkpoint
    /// that lost one fails instead of falling back to the base's untrained tensor. Absent in older checkpoints.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained: Option<Vec<String>>,
}

/// Largest base weights file a reference may name (π0 in f32 is 14 GB): a bigger `bytes` is a corrupt record.
const MAX_BASE_BYTES: u64 = 1 << 42;

impl BaseRef {
    /// Hashes `path` (read through a 1 MiB buffer, so the file's pages never count against this process):
    /// about 1 GB/s on one core, so ~10 s for the real π0 in f32.
    pub fn of(path: &Path) -> Result<Self> {
        let abs = std::fs::canonicalize(path).map_err(io_err(path))?;
        let (bytes, blake3) = hash_regular(&abs, u64::MAX)?;
        Ok(Self { weights: abs, bytes, blake3, trained: None })
    }

    /// Reads `<dir>/base_weights.json`, every field checked: a hand-edited or corrupt reference is an error
    /// naming the field, never a panic further on (the hash is printed in part).
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(BASE_FILE);
        let text = crate::fsio::read_text(&path, 1 << 20)?;
        let bad = |msg: String| Error::Config { path: path.clone(), msg };
        let mut base: Self = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if base.blake3.len() != 64 || !base.blake3.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)) {
            return Err(bad(format!("`blake3` = {:?} is not a BLAKE3 hash (64 lowercase hex digits)", base.blake3)));
        }
        if base.bytes == 0 || base.bytes > MAX_BASE_BYTES {
            return Err(bad(format!("`bytes` = {} is not the size of a weights file (1 to {MAX_BASE_BYTES})", base.bytes)));
        }
        if base.weights.as_os_str().is_empty() || base.weights.as_os_str().as_encoded_bytes().contains(&0) {
            return Err(bad(format!("`weights` = {:?} is not a file path", base.weights)));
        }
        if let Some(names) = &base.trained {
            let unique: std::collections::HashSet<&String> = names.iter().collect();
            if unique.len() != names.len() || names.iter().any(|n| n.is_empty()) {
                return Err(bad("`trained` lists an empty or repeated tensor name".into()));
            }
        }
        // A relative path is the checkpoint's own (a run's `initial_policy`): the run directory can move.
        if base.weights.is_relative() {
            base.weights = dir.join(&base.weights);
        }
        Ok(base)
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        crate::fsio::write_atomic(&dir.join(BASE_FILE), serde_json::to_string_pretty(self).expect("serialisable").as_bytes())
    }

    /// Whether the base file is still the one recorded: a regular file of the recorded size and hash (the size
    /// is checked first, and at most that many bytes are hashed, so a device or a FIFO never hangs it). `who`
    /// names the checkpoint in the error.
    pub fn verify(&self, who: &Path) -> Result<()> {
        let missing = |e: String| {
            Error::Input(format!(
                "{} holds only the tensors its run trained; the base weights it was trained from, {}, are missing ({e}). Put them back, or export the checkpoint where they are (`robofft export`)",
                who.display(),
                self.weights.display()
            ))
        };
        std::fs::metadata(&self.weights).map_err(|e| missing(e.to_string()))?;
        let meta = crate::fsio::check_regular(&self.weights).map_err(|e| {
            Error::Input(format!("{}: the base weights it was trained from are unusable: {e}; weights are read only from a regular file", who.display()))
        })?;
        let (bytes, blake3) = if meta.len() == self.bytes { hash_regular(&self.weights, self.bytes)? } else { (meta.len(), String::new()) };
        if bytes != self.bytes || blake3 != self.blake3 {
            return Err(Error::Input(format!(
                "{}: the base weights {} changed since this checkpoint was written ({bytes} bytes{}; recorded {} bytes, blake3 {}). The trained tensors only make sense on top of the recorded file: restore it",
                who.display(),
                self.weights.display(),
                if blake3.is_empty() { String::new() } else { format!(", blake3 {}", short(&blake3)) },
                self.bytes,
                short(&self.blake3)
            )));
        }
        Ok(())
    }

    /// Checks the tensor names read from `trained.safetensors` (`path`) against the recorded list, when there is
    /// one: a lost tensor would otherwise be taken from the base, untrained.
    pub fn check_trained_names<'a>(&self, path: &Path, names: impl Iterator<Item = &'a String>) -> Result<()> {
        let Some(want) = &self.trained else { return Ok(()) };
        let have: std::collections::BTreeSet<&String> = names.collect();
        let want: std::collections::BTreeSet<&String> = want.iter().collect();
        if let Some(lost) = want.difference(&have).next() {
            let n = want.difference(&have).count();
            return Err(Error::Input(format!(
                "{}: the trained tensor `{lost}` is missing ({n} of the {} tensors {BASE_FILE} lists are not there); the checkpoint is incomplete and cannot be used — resume from or export an older checkpoint",
                path.display(),
                want.len()
            )));
        }
        if let Some(extra) = have.difference(&want).next() {
            return Err(Error::Input(format!("{}: `{extra}` is not one of the trained tensors {BASE_FILE} lists; the checkpoint was altered", path.display())));
        }
        Ok(())
    }
}

/// (size, BLAKE3 hex) of the regular file `path`, reading at most `limit` bytes (the recorded size: a file that
/// grows while hashed cannot keep it busy).
fn hash_regular(path: &Path, limit: u64) -> Result<(u64, String)> {
    let (file, _) = crate::fsio::open_regular(path)?;
    let mut file = file.take(limit);
    let mut hasher = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = file.read(&mut buf).map_err(io_err(path))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok((bytes, hasher.finalize().to_hex().to_string()))
}

/// The first 16 characters of a hash, for messages (cut at a character boundary: never a panic).
fn short(h: &str) -> String {
    h.chars().take(16).collect()
}

/// Reads `trained.safetensors` (canonical names) as f32 tensors on `device`, each checked against `cfg`'s
/// tensor table (a LoRA adapter against the weight it adapts).
pub fn read_trained(path: &Path, cfg: &crate::Pi0Config, device: &Device) -> Result<HashMap<String, Tensor>> {
    let expected = crate::weights::expected_tensors(cfg)?;
    crate::fsio::check_regular(path)?;
    let t = candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| Error::Safetensors { path: path.into(), msg: e.to_string() })?;
    let mut out = HashMap::with_capacity(t.len());
    for (stored, x) in t {
        // Written in the openpi-converted layout: read back through the loaders' one name mapping (the token
        // embedding, for one, is stored as its tied lm_head).
        let name = crate::weights::canonical_name(&stored, cfg.pi05).0.unwrap_or(stored);
        // A LoRA adapter is checked against the weight it adapts (its rank is the file's choice).
        if let Some(w) = crate::lora::adapted_weight(&name) {
            let shape = expected
                .get(&w)
                .ok_or_else(|| Error::Input(format!("{}: `{name}` adapts `{w}`, which is not a tensor of this architecture", path.display())))?;
            let fits = x.rank() == 2 && shape.len() == 2 && if name.ends_with(".lora_A") { x.dims()[1] == shape[1] } else { x.dims()[0] == shape[0] };
            if !fits {
                return Err(Error::Input(format!("{}: `{name}` has shape {:?}, which does not adapt `{w}` {shape:?}", path.display(), x.dims())));
            }
        } else {
            let want = expected.get(&name).ok_or_else(|| Error::Input(format!("{}: `{name}` is not a tensor of this architecture", path.display())))?;
            if x.dims() != want.as_slice() {
                return Err(Error::Input(format!("{}: `{name}` has shape {:?}, the architecture expects {want:?}", path.display(), x.dims())));
            }
        }
        if !crate::params::all_finite(&x)? {
            return Err(Error::Input(format!("{}: `{name}` holds NaN or ±inf", path.display())));
        }
        out.insert(name, x.to_dtype(candle_core::DType::F32)?.to_device(device)?);
    }
    Ok(out)
}
