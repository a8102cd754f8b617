//! π0 `model.safetensors` in its three layouts, read and written.
//!
//! Canonical names (the ones the model is built from) are openpi-converted's: no prefix, the
//! transformers ≥ 4.52 module tree, and the token embedding as `…language_model.embed_tokens.weight`.
//! - openpi-converted / `lerobot/pi0_base`: canonical names, tied embedding stored as `paligemma.lm_head.weight`.
//! - lerobot `save_pretrained`: the same with a `model.` prefix.
//! - legacy lerobot (transformers < 4.52): `paligemma.language_model.model.…`, `paligemma.vision_tower.…`.
//!
//! The expert's `lm_head` is random in converted files and never used: it is accepted and ignored.

use crate::config::Pi0Config;
use crate::error::{io_err, Error, Result};
use crate::params::Params;
use crate::pi0::Pi0;
use candle_core::{DType, Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

pub const VT: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
pub const PROJECTOR: &str = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
pub const LM: &str = "paligemma_with_expert.paligemma.model.language_model";
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";
pub const EMBED: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
/// Where `save_model` leaves the tied embedding (lexicographically first of the tied names).
pub const TIED_LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";
/// The VLM's subtree (SigLIP, projector, embedding, the Gemma prefix expert): frozen in the expert scope.
const PALIGEMMA: &str = "paligemma_with_expert.paligemma.";

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// openpi's JAX→PyTorch conversion (also `lerobot/pi0_base` on the hub): no prefix.
    OpenpiConverted,
    /// lerobot `PI0Policy.save_pretrained`: `model.` prefix.
    Lerobot,
    /// lerobot before its transformers-4.52 module tree.
    LerobotLegacy,
}

impl Layout {
    pub fn name(self) -> &'static str {
        match self {
            Layout::OpenpiConverted => "openpi-converted",
            Layout::Lerobot => "lerobot",
            Layout::LerobotLegacy => "lerobot-legacy",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "openpi" | "openpi-converted" => Some(Layout::OpenpiConverted),
            "lerobot" => Some(Layout::Lerobot),
            "lerobot-legacy" => Some(Layout::LerobotLegacy),
            _ => None,
        }
    }
}

/// Every tensor the architecture needs, canonical name → shape (PyTorch `[out, in]` Linear layout): what the
/// model's constructors ask for, recorded by building it against an empty store, so each name and shape is
/// written once, in its module.
pub fn expected_tensors(cfg: &Pi0Config) -> Result<BTreeMap<String, Vec<usize>>> {
    let rec = Params::recorder();
    Pi0::new(cfg, &rec, &Device::Cpu)?;
    let shapes = rec.recorded();
    // `Pi0::new` validated the sizes; the element counts are checked once more here, so that no caller's
    // `shape.iter().product()` can wrap.
    let mut total = 0usize;
    for (name, shape) in &shapes {
        total = element_count(shape)
            .and_then(|n| total.checked_add(n))
            .ok_or_else(|| Error::Input(format!("tensor `{name}` {shape:?}: its element count overflows")))?;
    }
    Ok(shapes)
}

/// The product of a shape's dimensions, `None` when it overflows `usize`.
pub fn element_count(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d))
}

/// True for the tensors of the action expert and everything outside the PaliGemma VLM (the state/action/time
/// projections): the default RL train scope.
pub fn is_action_expert_param(name: &str) -> bool {
    !name.starts_with(PALIGEMMA)
}

/// Legacy lerobot (transformers < 4.52) module prefixes and their current names, used in both directions.
const LEGACY_PREFIXES: [(&str, &str); 4] = [
    ("paligemma_with_expert.paligemma.language_model.model.", "paligemma_with_expert.paligemma.model.language_model."),
    ("paligemma_with_expert.paligemma.language_model.lm_head.", "paligemma_with_expert.paligemma.lm_head."),
    ("paligemma_with_expert.paligemma.vision_tower.", "paligemma_with_expert.paligemma.model.vision_tower."),
    ("paligemma_with_expert.paligemma.multi_modal_projector.", "paligemma_with_expert.paligemma.model.multi_modal_projector."),
];

/// What a stored name means. `None`: accepted and ignored. `pi05`: the time MLP's names are π0.5's own.
pub(crate) fn canonical_name(raw: &str, pi05: bool) -> (Option<String>, Option<Layout>) {
    let (name, mut layout) = match raw.strip_prefix("model.") {
        Some(rest) => (rest, Some(Layout::Lerobot)),
        None => (raw, None),
    };
    let mut name = name.to_string();
    for (old, new) in LEGACY_PREFIXES {
        if let Some(rest) = name.strip_prefix(old) {
            name = format!("{new}{rest}");
            layout = Some(Layout::LerobotLegacy);
        }
    }
    if name == EXPERT_LM_HEAD {
        return (None, layout);
    }
    if name == TIED_LM_HEAD {
        return (Some(EMBED.to_string()), layout);
    }
    // π0 files that carry π0.5's names for the time MLP (lerobot's `_fix_pytorch_state_dict_keys` does the same).
    if !pi05 {
        for (old, new) in [("time_mlp_in.", "action_time_mlp_in."), ("time_mlp_out.", "action_time_mlp_out.")] {
            if let Some(rest) = name.strip_prefix(old) {
                name = format!("{new}{rest}");
            }
        }
    }
    (Some(name), layout)
}

/// Weights read from disk, by canonical name, in f32 on the requested device.
pub struct LoadedWeights {
    pub tensors: HashMap<String, Tensor>,
    pub layout: Layout,
    /// dtypes found in the file header, with counts.
    pub stored_dtypes: BTreeMap<String, usize>,
    pub path: PathBuf,
    /// Tensors that came from a run checkpoint's `trained.safetensors` instead of `path` (sorted).
    pub overlaid: Vec<String>,
}

fn st_dtype_to_candle(d: safetensors::Dtype) -> Option<DType> {
    match d {
        safetensors::Dtype::F32 => Some(DType::F32),
        safetensors::Dtype::BF16 => Some(DType::BF16),
        safetensors::Dtype::F16 => Some(DType::F16),
        safetensors::Dtype::F64 => Some(DType::F64),
        _ => None,
    }
}

/// What a weights file holds, checked against the architecture without reading any tensor data.
pub struct WeightsHeader {
    pub layout: Layout,
    /// dtypes found in the file header, with counts.
    pub stored_dtypes: BTreeMap<String, usize>,
    /// canonical name → stored name
    pub names: HashMap<String, String>,
}

fn validate(path: &Path, st: &safetensors::SafeTensors, cfg: &Pi0Config) -> Result<WeightsHeader> {
    let expected = expected_tensors(cfg)?;
    let mut by_canonical: HashMap<String, String> = HashMap::new();
    let mut unexpected = Vec::new();
    let mut layout = None;
    for raw in st.names() {
        let (canon, lay) = canonical_name(raw, cfg.pi05);
        if layout.is_none() || lay == Some(Layout::LerobotLegacy) {
            layout = lay.or(layout);
        }
        let Some(canon) = canon else { continue };
        if !expected.contains_key(&canon) {
            unexpected.push(raw.to_string());
            continue;
        }
        // A file may hold both the embedding and its tied lm_head alias: prefer `embed_tokens`.
        if canon == EMBED && by_canonical.contains_key(&canon) && raw.ends_with("lm_head.weight") {
            continue;
        }
        by_canonical.insert(canon, raw.to_string());
    }
    let mut missing = Vec::new();
    let mut wrong_shape = Vec::new();
    let mut stored_dtypes = BTreeMap::new();
    for (name, shape) in &expected {
        match by_canonical.get(name) {
            None => missing.push(name.clone()),
            Some(raw) => {
                let view = st.tensor(raw).map_err(|e| Error::Safetensors { path: path.into(), msg: format!("{raw}: {e}") })?;
                if view.shape() != shape.as_slice() {
                    wrong_shape.push(format!("{raw}: expected {shape:?}, found {:?}", view.shape()));
                }
                let dtype = st_dtype_to_candle(view.dtype()).ok_or_else(|| Error::Dtype {
                    path: path.into(),
                    key: raw.clone(),
                    dtype: format!("{:?}", view.dtype()),
                })?;
                *stored_dtypes.entry(format!("{dtype:?}").to_lowercase()).or_insert(0) += 1;
            }
        }
    }
    unexpected.sort();
    if !(missing.is_empty() && unexpected.is_empty() && wrong_shape.is_empty()) {
        let (v, g, e) = (&cfg.vision, &cfg.paligemma, &cfg.action_expert);
        let mut report = format!(
            "the architecture assumed (from config.json / robofft_architecture.json): {}, SigLIP width {} depth {}, prefix Gemma width {} depth {}, action expert width {} depth {}, vocab {}, state {}, actions {}×{}; {} tensors expected, the file has {}.\n",
            cfg.variant_name(), v.width, v.depth, g.width, g.depth, e.width, e.depth, cfg.vocab_size, cfg.state_dim, cfg.action_horizon, cfg.action_dim, expected.len(), st.len()
        );
        // π0 and π0.5 differ in a handful of names: say which one the file holds when the config says the other.
        let file_is_pi05 = st.names().iter().any(|n| n.contains("layernorm.dense.") || n.ends_with("norm.dense.weight"));
        let file_is_pi0 = st.names().iter().any(|n| n.ends_with("state_proj.weight"));
        if file_is_pi05 != file_is_pi0 && file_is_pi05 != cfg.pi05 {
            let (file, said) = if file_is_pi05 { ("π0.5", "π0") } else { ("π0", "π0.5") };
            report.push_str(&format!("The file holds {file} weights (adaRMSNorm `…layernorm.dense` / `state_proj` names) but the config describes {said}: use the config.json the weights came with (openpi `pi05`, lerobot `type`).\n"));
        }
        if missing.len() + wrong_shape.len() > expected.len() / 2 {
            report.push_str("Most tensors disagree: the weights are probably of another size or model. Put the right robofft_architecture.json beside config.json (robofft writes one for every non-standard size), or use the config.json the weights were saved with.\n");
        }
        let mut section = |title: &str, items: &[String]| {
            if !items.is_empty() {
                report.push_str(&format!("{} {title}:\n", items.len()));
                for it in items.iter().take(8) {
                    report.push_str(&format!("  {it}\n"));
                }
                if items.len() > 8 {
                    report.push_str(&format!("  … and {} more\n", items.len() - 8));
                }
            }
        };
        section("missing keys (canonical names)", &missing);
        section("unexpected keys", &unexpected);
        section("wrong shapes", &wrong_shape);
        return Err(Error::Keys { path: path.into(), report: report.trim_end().to_string() });
    }
    Ok(WeightsHeader { layout: layout.unwrap_or(Layout::OpenpiConverted), stored_dtypes, names: by_canonical })
}

fn map_file(path: &Path) -> Result<memmap2::Mmap> {
    // A FIFO would block the open, a device map what is not a file.
    let (file, _) = crate::fsio::open_regular(path)?;
    // SAFETY: the file is mapped read-only; robofft never writes a file it has mapped (saves go to a temp
    // file that is renamed over the target, which leaves this mapping's inode intact).
    unsafe { memmap2::Mmap::map(&file) }.map_err(io_err(path))
}

/// Whether a weights file holds π0.5 (adaRMSNorm modulations in the action expert's norms), from its header.
pub fn holds_pi05(path: &Path) -> Result<bool> {
    let mmap = map_file(path)?;
    let st = safetensors::SafeTensors::deserialize(&mmap).map_err(|e| Error::Safetensors { path: path.into(), msg: e.to_string() })?;
    Ok(st.names().iter().any(|n| n.contains("gemma_expert.model.") && n.ends_with("norm.dense.weight")))
}

/// Checks `model.safetensors` against `cfg` from its header alone (no tensor is read): every missing and
/// unexpected key and every wrong shape in one error.
pub fn inspect(path: &Path, cfg: &Pi0Config) -> Result<WeightsHeader> {
    let mmap = map_file(path)?;
    let st = safetensors::SafeTensors::deserialize(&mmap).map_err(|e| Error::Safetensors { path: path.into(), msg: e.to_string() })?;
    validate(path, &st, cfg)
}

/// How the weights are kept in memory: all in f32, or the frozen matrices in bf16 as openpi keeps them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    /// Frozen matrices stored in bf16, every product in f32 (each weight widened at use).
    Bf16,
    /// Frozen matrices stored in bf16 and their products run in bf16 (the input rounded to bf16, the result
    /// widened back), as openpi runs its frozen weights; everything else as `Bf16`.
    #[serde(rename = "bf16-compute")]
    Bf16Compute,
}

impl Precision {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "f32" => Some(Precision::F32),
            "bf16" => Some(Precision::Bf16),
            "bf16-compute" => Some(Precision::Bf16Compute),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Bf16Compute => "bf16-compute",
        }
    }

    /// Whether the bf16-stored matrices' products run in bf16 (`Params::set_bf16_compute`).
    pub fn computes_in_bf16(self) -> bool {
        self == Precision::Bf16Compute
    }

    /// The dtype tensor `name` of `shape` is kept in: f32 for what `trainable` selects (master weights for
    /// the optimiser) and for every vector (norm scales, biases, adaRMS offsets: tiny and precision-sensitive);
    /// under `Bf16` and `Bf16Compute`, bf16 for the frozen matrices — 90 % of π0's bytes with the expert
    /// scope. Under `Bf16` each product widens its weight (`Linear`); under `Bf16Compute` it runs in bf16.
    pub fn storage(self, name: &str, shape: &[usize], trainable: &dyn Fn(&str) -> bool) -> DType {
        match self {
            Precision::Bf16 | Precision::Bf16Compute if shape.len() >= 2 && !trainable(name) => DType::BF16,
            _ => DType::F32,
        }
    }
}

/// Loads and validates `model.safetensors` against `cfg`, converting every tensor to f32 on `device`.
pub fn load(path: &Path, cfg: &Pi0Config, device: &Device) -> Result<LoadedWeights> {
    load_stored(path, cfg, device, &|_, _| DType::F32)
}

/// [`load`] keeping each tensor in `storage(canonical name, shape)`: converted straight from the file, so a
/// bf16 π0 never holds its f32 copy.
pub fn load_stored(path: &Path, cfg: &Pi0Config, device: &Device, storage: &dyn Fn(&str, &[usize]) -> DType) -> Result<LoadedWeights> {
    let mmap = map_file(path)?;
    let st = safetensors::SafeTensors::deserialize(&mmap).map_err(|e| Error::Safetensors { path: path.into(), msg: e.to_string() })?;
    let header = validate(path, &st, cfg)?;
    let mut tensors = HashMap::with_capacity(header.names.len());
    let mut non_finite = Vec::new();
    for (canon, raw) in &header.names {
        let view = st.tensor(raw).map_err(|e| Error::Safetensors { path: path.into(), msg: format!("{raw}: {e}") })?;
        let dtype = st_dtype_to_candle(view.dtype()).expect("validated");
        let t = Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)?;
        // f32 unless asked otherwise: candle's CPU bf16 matmul widens on every call and is slower than f32.
        let t = t.to_dtype(storage(canon, view.shape()))?;
        if !crate::params::all_finite(&t)? {
            non_finite.push(raw.clone());
        }
        tensors.insert(canon.clone(), t.to_device(device)?);
        // The bytes are copied: loading a 13 GB f32 π0 peaks at the tensors plus one tensor's pages.
        release_pages(&mmap, view.data());
    }
    if !non_finite.is_empty() {
        non_finite.sort();
        let shown: Vec<&str> = non_finite.iter().take(5).map(String::as_str).collect();
        let more = if non_finite.len() > 5 { format!(" and {} more", non_finite.len() - 5) } else { String::new() };
        return Err(Error::Input(format!("{}: {} tensors hold NaN or ±inf: {}{more}", path.display(), non_finite.len(), shown.join(", "))));
    }
    Ok(LoadedWeights { tensors, layout: header.layout, stored_dtypes: header.stored_dtypes, path: path.into(), overlaid: vec![] })
}

/// Stored name of a canonical tensor in `layout`.
pub fn stored_name(canonical: &str, layout: Layout) -> String {
    let name = if canonical == EMBED { TIED_LM_HEAD.to_string() } else { canonical.to_string() };
    match layout {
        Layout::OpenpiConverted => name,
        Layout::Lerobot => format!("model.{name}"),
        Layout::LerobotLegacy => {
            let mut n = name;
            for (old, new) in LEGACY_PREFIXES {
                if let Some(rest) = n.strip_prefix(new) {
                    n = format!("{old}{rest}");
                    break;
                }
            }
            format!("model.{n}")
        }
    }
}

/// One tensor to write: in memory, still in a mapped safetensors file (written without ever being loaded), or
/// zeros (never allocated).
pub enum Source<'a> {
    Tensor(&'a Tensor),
    Stored(safetensors::tensor::TensorView<'a>),
    Zeros(Vec<usize>),
    /// A weight with its LoRA adapter merged in (`W + scale · B A`), computed when it is written: one weight
    /// at a time in memory.
    Adapted {
        base: AdaptedBase<'a>,
        a: &'a Tensor,
        b: &'a Tensor,
        scale: f64,
    },
}

/// Where an adapted weight's `W` is.
pub enum AdaptedBase<'a> {
    Tensor(&'a Tensor),
    Stored(safetensors::tensor::TensorView<'a>),
}

impl Source<'_> {
    fn shape(&self) -> Vec<usize> {
        match self {
            Source::Tensor(t) => t.dims().to_vec(),
            Source::Stored(v) => v.shape().to_vec(),
            Source::Zeros(s) => s.clone(),
            Source::Adapted { base: AdaptedBase::Tensor(t), .. } => t.dims().to_vec(),
            Source::Adapted { base: AdaptedBase::Stored(v), .. } => v.shape().to_vec(),
        }
    }
}

/// Elements converted and written at a time: the only buffers a save allocates are this many elements' worth.
const CHUNK: usize = 1 << 22;

fn dtype_width(dtype: DType) -> Result<(&'static str, usize)> {
    Ok(match dtype {
        DType::F32 => ("F32", 4),
        DType::BF16 => ("BF16", 2),
        DType::F16 => ("F16", 2),
        other => return Err(Error::Input(format!("cannot save weights as {other:?}; use f32, bf16 or f16"))),
    })
}

/// Writes canonical tensors as `model.safetensors` in `layout`, atomically (temp file + rename).
pub fn save(tensors: &HashMap<String, Tensor>, path: &Path, layout: Layout, dtype: DType) -> Result<()> {
    let sources = tensors.iter().map(|(k, t)| (k.clone(), Source::Tensor(t))).collect();
    save_sources(sources, path, layout, dtype, None)
}

/// The weights of `base` (a weights file of `cfg`) with `overlay`'s tensors in place of theirs, written to `path`
/// in `layout`: the base's tensors go from its mapping to the new file a chunk at a time, so merging a 3.3B
/// model costs no more memory than the overlay already holds.
pub fn save_merged(
    base: &Path,
    cfg: &Pi0Config,
    overlay: &HashMap<String, Tensor>,
    lora_alpha: Option<f64>,
    path: &Path,
    layout: Layout,
    dtype: DType,
) -> Result<()> {
    let mmap = map_file(base)?;
    let st = safetensors::SafeTensors::deserialize(&mmap).map_err(|e| Error::Safetensors { path: base.into(), msg: e.to_string() })?;
    let header = validate(base, &st, cfg)?;
    let (plain, adapters) = crate::lora::split(overlay.clone())?;
    if let Some(stray) = plain.keys().chain(adapters.keys()).find(|k| !header.names.contains_key(*k)) {
        return Err(Error::Input(format!("cannot merge `{stray}` into {}: the architecture has no such tensor", base.display())));
    }
    let alpha = match (adapters.is_empty(), lora_alpha) {
        (true, _) => 1.0,
        (false, Some(a)) => a,
        (false, None) => return Err(Error::Input("LoRA adapters to merge without their α".into())),
    };
    let mut sources = Vec::with_capacity(header.names.len());
    for (canon, raw) in &header.names {
        let stored = || st.tensor(raw).map_err(|e| Error::Safetensors { path: base.into(), msg: format!("{raw}: {e}") });
        let src = match (plain.get(canon), adapters.get(canon)) {
            (Some(t), None) => Source::Tensor(t),
            (None, None) => Source::Stored(stored()?),
            (w, Some((a, b))) => {
                let base_w = match w {
                    Some(t) => AdaptedBase::Tensor(t),
                    None => AdaptedBase::Stored(stored()?),
                };
                let shape = match &base_w {
                    AdaptedBase::Tensor(t) => t.dims().to_vec(),
                    AdaptedBase::Stored(v) => v.shape().to_vec(),
                };
                let rank = crate::lora::check_pair(canon, &shape, a.dims(), b.dims())?;
                Source::Adapted { base: base_w, a, b, scale: crate::lora::scale(alpha, rank) }
            }
        };
        sources.push((canon.clone(), src));
    }
    save_sources(sources, path, layout, dtype, Some(&mmap))
}

/// Writes `(canonical name, source)` pairs as a safetensors file in `layout`, atomically, a chunk at a time;
/// `mapping` is the file the `Stored` sources are views of.
pub fn save_sources(sources: Vec<(String, Source)>, path: &Path, layout: Layout, dtype: DType, mapping: Option<&memmap2::Mmap>) -> Result<()> {
    let (st_dtype, width) = dtype_width(dtype)?;
    let mut named: Vec<(String, Source)> = Vec::with_capacity(sources.len() + 1);
    let (mut embed_rows, mut expert_width) = (None, None);
    for (canon, src) in sources {
        let shape = src.shape();
        if canon == EMBED {
            embed_rows = shape.first().copied();
        }
        if canon == "action_in_proj.weight" {
            expert_width = shape.first().copied();
        }
        named.push((stored_name(&canon, layout), src));
    }
    // lerobot's PI0Policy has a (never used) lm_head on the expert and loads strictly: write it as zeros.
    if let (true, Some(rows), Some(width)) = (matches!(layout, Layout::Lerobot | Layout::LerobotLegacy), embed_rows, expert_width) {
        named.push((stored_name(EXPERT_LM_HEAD, layout), Source::Zeros(vec![rows, width])));
    }
    named.sort_by(|a, b| a.0.cmp(&b.0));
    // Header: name → dtype, shape, byte range in the data section (the safetensors format).
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), serde_json::json!({"format": "pt"}));
    let mut offset = 0usize;
    for (name, src) in &named {
        let shape = src.shape();
        let n = shape.iter().product::<usize>() * width;
        header.insert(name.clone(), serde_json::json!({"dtype": st_dtype, "shape": shape, "data_offsets": [offset, offset + n]}));
        offset += n;
    }
    let mut header_bytes = serde_json::to_vec(&serde_json::Value::Object(header)).expect("serialisable");
    // The data section must start 8-byte aligned; pad the header with spaces as the reference writer does.
    while !(8 + header_bytes.len()).is_multiple_of(8) {
        header_bytes.push(b' ');
    }
    // A fresh temp name made exclusively: never a file or link that is already there.
    let (tmp, file) = crate::fsio::create_temp_beside(path)?;
    let write = || -> Result<()> {
        use std::io::Write;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        w.write_all(&(header_bytes.len() as u64).to_le_bytes()).map_err(io_err(&tmp))?;
        w.write_all(&header_bytes).map_err(io_err(&tmp))?;
        for (name, src) in &named {
            write_source(&mut w, name, src, dtype, mapping).map_err(|e| match e {
                Error::Io { io, .. } => Error::Io { path: tmp.clone(), io },
                e => e,
            })?;
        }
        w.into_inner().map_err(|e| Error::Io { path: tmp.clone(), io: e.into_error() })?.sync_all().map_err(io_err(&tmp))
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(io_err(path))?;
    Ok(())
}

/// Writes one source as little-endian `dtype`, converting at most [`CHUNK`] elements at a time.
fn write_source(w: &mut impl std::io::Write, name: &str, src: &Source, dtype: DType, mapping: Option<&memmap2::Mmap>) -> Result<()> {
    let io = |e: std::io::Error| Error::Io { path: PathBuf::new(), io: e };
    match src {
        Source::Zeros(shape) => {
            let total = shape.iter().product::<usize>() * dtype_width(dtype)?.1;
            let zeros = vec![0u8; total.min(CHUNK * 4)];
            let mut left = total;
            while left > 0 {
                let n = left.min(zeros.len());
                w.write_all(&zeros[..n]).map_err(io)?;
                left -= n;
            }
        }
        Source::Tensor(t) => {
            let flat = t.flatten_all()?;
            let n = flat.elem_count();
            let mut start = 0;
            while start < n {
                let len = CHUNK.min(n - start);
                let part = flat.narrow(0, start, len)?.to_device(&Device::Cpu)?.to_dtype(dtype)?;
                w.write_all(&tensor_bytes(&part)?).map_err(io)?;
                start += len;
            }
        }
        Source::Adapted { base, a, b, scale } => {
            let weight = match base {
                AdaptedBase::Tensor(t) => (*t).clone(),
                AdaptedBase::Stored(view) => {
                    let from = st_dtype_to_candle(view.dtype()).ok_or_else(|| Error::Input(format!("cannot convert stored {:?}", view.dtype())))?;
                    let t = Tensor::from_raw_buffer(view.data(), from, view.shape(), &Device::Cpu)?;
                    if let Some(m) = mapping {
                        release_pages(m, view.data());
                    }
                    t
                }
            };
            let merged = crate::lora::merged(&weight.to_device(&Device::Cpu)?, &a.to_device(&Device::Cpu)?, &b.to_device(&Device::Cpu)?, *scale)?;
            if !crate::params::all_finite(&merged)? {
                return Err(Error::Input(format!("`{name}` with its LoRA adapter merged holds NaN or ±inf; not written")));
            }
            write_source(w, name, &Source::Tensor(&merged), dtype, None)?;
        }
        Source::Stored(view) => {
            let from = st_dtype_to_candle(view.dtype()).ok_or_else(|| Error::Input(format!("cannot convert stored {:?}", view.dtype())))?;
            let data = view.data();
            for part in data.chunks(CHUNK * from.size_in_bytes()) {
                let t = Tensor::from_raw_buffer(part, from, &[part.len() / from.size_in_bytes()], &Device::Cpu)?;
                // A loaded model is checked for NaN; a streamed one is checked here, so none is ever written.
                if !crate::params::all_finite(&t)? {
                    return Err(Error::Input(format!("stored tensor `{name}` holds NaN or ±inf; not written")));
                }
                if from == dtype {
                    w.write_all(part).map_err(io)?;
                } else {
                    w.write_all(&tensor_bytes(&t.to_dtype(dtype)?)?).map_err(io)?;
                }
            }
            if let Some(m) = mapping {
                release_pages(m, data);
            }
        }
    }
    Ok(())
}

/// Drops the mapped pages of `data` (a slice of `mmap`) from this process: they stay in the page cache, but
/// streaming a whole file through its mapping then costs one tensor's pages, not the file.
pub(crate) fn release_pages(mmap: &memmap2::Mmap, data: &[u8]) {
    #[cfg(unix)]
    {
        let offset = data.as_ptr() as usize - mmap.as_ptr() as usize;
        // SAFETY: a read-only file mapping; DONTNEED only unmaps the pages, a later read refaults them from the
        // file, and nothing reads this range again.
        let _ = unsafe { mmap.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, offset, data.len()) };
    }
}

/// Little-endian raw bytes of a contiguous CPU tensor.
fn tensor_bytes(t: &Tensor) -> Result<Vec<u8>> {
    let flat = t.flatten_all()?;
    Ok(match t.dtype() {
        DType::F32 => flat.to_vec1::<f32>()?.iter().flat_map(|x| x.to_le_bytes()).collect(),
        DType::BF16 => flat.to_vec1::<half::bf16>()?.iter().flat_map(|x| x.to_le_bytes()).collect(),
        DType::F16 => flat.to_vec1::<half::f16>()?.iter().flat_map(|x| x.to_le_bytes()).collect(),
        other => return Err(Error::Input(format!("cannot serialise {other:?}"))),
    })
}

/// Parameter counts by block, for `robofft info`.
pub fn parameter_counts(cfg: &Pi0Config) -> Result<Vec<(&'static str, usize)>> {
    let mut counts: BTreeMap<&'static str, usize> = BTreeMap::new();
    for (name, shape) in expected_tensors(cfg)? {
        let n = element_count(&shape).ok_or_else(|| Error::Input(format!("tensor `{name}` {shape:?}: its element count overflows")))?;
        let block = if name.starts_with(VT) {
            "siglip vision tower"
        } else if name.starts_with(PROJECTOR) {
            "multimodal projector"
        } else if name == EMBED {
            "token embedding"
        } else if name.starts_with(LM) {
            "gemma prefix expert (layers)"
        } else if name.starts_with(EXPERT) {
            "gemma action expert"
        } else {
            "action/state/time projections"
        };
        let c = counts.entry(block).or_insert(0);
        *c = c.checked_add(n).ok_or_else(|| Error::Input(format!("the parameter count of {block} overflows")))?;
    }
    Ok(counts.into_iter().collect())
}
