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
}

impl BaseRef {
    /// Hashes `path` (read through a 1 MiB buffer, so the file's pages never count against this process):
    /// about 1 GB/s on one core, so ~10 s for the real π0 in f32.
    pub fn of(path: &Path) -> Result<Self> {
        let abs = std::fs::canonicalize(path).map_err(io_err(path))?;
        let mut file = std::fs::File::open(&abs).map_err(io_err(&abs))?;
        let mut hasher = blake3::Hasher::new();
        let mut buf = vec![0u8; 1 << 20];
        let mut bytes = 0u64;
        loop {
            let n = file.read(&mut buf).map_err(io_err(&abs))?;
            if n == 0 {
                break;
            }
            hasher.update(&buf[..n]);
            bytes += n as u64;
        }
        Ok(Self { weights: abs, bytes, blake3: hasher.finalize().to_hex().to_string() })
    }

    /// Reads `<dir>/base_weights.json`.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(BASE_FILE);
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        let mut base: Self = serde_json::from_str(&text).map_err(|e| Error::Config { path, msg: e.to_string() })?;
        // A relative path is the checkpoint's own (a run's `initial_policy`): the run directory can move.
        if base.weights.is_relative() {
            base.weights = dir.join(&base.weights);
        }
        Ok(base)
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        crate::checkpoint::write_atomic(&dir.join(BASE_FILE), serde_json::to_string_pretty(self).expect("serialisable").as_bytes())
    }

    /// Whether the base file is still the one recorded: it exists, has the recorded size and hash. `who` names
    /// the checkpoint in the error.
    pub fn verify(&self, who: &Path) -> Result<()> {
        let meta = std::fs::metadata(&self.weights).map_err(|e| {
            Error::Input(format!(
                "{} holds only the tensors its run trained; the base weights it was trained from, {}, are missing ({e}). Put them back, or export the checkpoint where they are (`robofft export`)",
                who.display(),
                self.weights.display()
            ))
        })?;
        let now = if meta.len() == self.bytes { Self::of(&self.weights)? } else { Self { bytes: meta.len(), ..self.clone() } };
        if now.bytes != self.bytes || now.blake3 != self.blake3 {
            return Err(Error::Input(format!(
                "{}: the base weights {} changed since this checkpoint was written ({} bytes, blake3 {}; recorded {} bytes, blake3 {}). The trained tensors only make sense on top of the recorded file: restore it",
                who.display(),
                self.weights.display(),
                now.bytes,
                short(&now.blake3),
                self.bytes,
                short(&self.blake3)
            )));
        }
        Ok(())
    }
}

fn short(h: &str) -> &str {
    &h[..h.len().min(16)]
}

/// Reads `trained.safetensors` (canonical names) as f32 tensors on `device`, each checked against `cfg`'s
/// tensor table (a LoRA adapter against the weight it adapts).
pub fn read_trained(path: &Path, cfg: &crate::Pi0Config, device: &Device) -> Result<HashMap<String, Tensor>> {
    let expected = crate::weights::expected_tensors(cfg)?;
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
