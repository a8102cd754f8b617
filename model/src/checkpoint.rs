//! A π0 checkpoint directory: `config.json` + `model.safetensors` (+ `tokenizer.json`, norm stats).
//! Norm stats are read from openpi's `assets/<asset_id>/norm_stats.json`, a top-level `norm_stats.json`,
//! or lerobot's `policy_preprocessor_step_*_normalizer_processor.safetensors`.

use crate::config::Pi0Config;
use crate::delta::{self, BaseRef};
use crate::error::{io_err, Error, Result};
use crate::fsio::write_atomic;
use crate::norm_stats::{NormMode, NormStats};
use crate::owned;
use crate::params::Params;
use crate::pi0::Pi0;
use crate::weights::{self, Layout, LoadedWeights};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub struct Checkpoint {
    pub dir: PathBuf,
    pub config: Pi0Config,
    /// `model.safetensors`, or for a run checkpoint that holds only what it trained, the base weights file.
    pub weights_path: PathBuf,
    /// A run checkpoint's `trained.safetensors` and the base it applies to (see `delta`).
    pub trained: Option<(PathBuf, BaseRef)>,
    /// α of the LoRA adapters among the trained tensors (`lora.json`), for a run trained in LoRA scope.
    pub lora: Option<crate::lora::LoraFile>,
    /// The tokenizer beside the weights (`tokenizer.json`, `paligemma_tokenizer.model`, `tokenizer.model`).
    pub tokenizer_path: Option<PathBuf>,
    pub norm_stats: Option<(PathBuf, NormStats)>,
    /// How the architecture was read from the weights when config.json does not say it (openpi's converter),
    /// for the policy's report; `None` when the config says it.
    pub detected: Option<String>,
}

/// Norm stats of openpi's LIBERO asset (`physical-intelligence/libero`): openpi's and RLinf's LIBERO checkpoints.
/// An architecture fact for openpi's converted π0.5 (`pi05_libero` has no discrete state) and, in the policy
/// crate, an I/O convention (`pi0_libero`'s delta actions).
pub fn is_openpi_libero_asset(norm_stats: &Path) -> bool {
    norm_stats.to_string_lossy().contains("physical-intelligence/libero")
}

/// Every place the sources put norm stats, in this order: `<dir>/norm_stats.json`; openpi's
/// `assets/<asset_id>/norm_stats.json` (the asset id may contain a slash); RLinf's
/// `<dir>/<org>/<dataset>/norm_stats.json` (`physical-intelligence/libero`); lerobot's
/// `policy_preprocessor_step_*_normalizer_processor.safetensors`. The first found is used and named.
fn find_norm_stats(dir: &Path) -> Result<Option<(PathBuf, NormStats)>> {
    let top = dir.join("norm_stats.json");
    if top.is_file() {
        return Ok(Some((top.clone(), NormStats::from_openpi_json(&top)?)));
    }
    let sorted_entries = |d: &Path| -> Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(d).map_err(io_err(d))?.filter_map(|e| e.ok()).map(|e| e.path()).collect();
        v.sort();
        Ok(v)
    };
    // Up to three directory levels below `dir` (assets/<org>/<name>/, <org>/<name>/), assets first.
    let mut roots = vec![dir.join("assets")];
    roots.extend(
        sorted_entries(dir)?
            .into_iter()
            .filter(|p| p.is_dir() && !p.ends_with("assets") && !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'))),
    );
    for root in roots.into_iter().filter(|r| r.is_dir()) {
        let mut stack = vec![(root, 0)];
        while let Some((d, depth)) = stack.pop() {
            for p in sorted_entries(&d)?.into_iter().rev() {
                if p.is_dir() && depth < 2 {
                    stack.push((p, depth + 1));
                } else if p.file_name().is_some_and(|n| n == "norm_stats.json") {
                    return Ok(Some((p.clone(), NormStats::from_openpi_json(&p)?)));
                }
            }
        }
    }
    let lerobot: Vec<PathBuf> = sorted_entries(dir)?
        .into_iter()
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("policy_preprocessor_step_") && n.ends_with("normalizer_processor.safetensors"))
        })
        .collect();
    if let Some(p) = lerobot.first() {
        return Ok(Some((p.clone(), NormStats::from_lerobot_safetensors(p)?)));
    }
    Ok(None)
}

/// Where openpi and RLinf keep PaliGemma's SentencePiece model when it is not beside the weights
/// (`~/.cache/openpi/paligemma_tokenizer.model`; `$OPENPI_DATA_HOME` moves openpi's cache).
pub fn openpi_cache_tokenizer() -> Option<PathBuf> {
    let home = std::env::var_os("OPENPI_DATA_HOME").map(PathBuf::from).or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/openpi")))?;
    Some(home.join("paligemma_tokenizer.model"))
}

impl Checkpoint {
    /// The tokenizer to use: `explicit` when given, else the one beside the weights, else openpi's cache.
    /// The error says every place looked.
    pub fn find_tokenizer(&self, explicit: Option<&Path>) -> Result<PathBuf> {
        if let Some(p) = explicit {
            return match std::fs::metadata(p) {
                Err(_) => Err(Error::Io { path: p.into(), io: std::io::Error::new(std::io::ErrorKind::NotFound, "tokenizer not found") }),
                // A FIFO, a device or a directory is named as such (and never opened).
                Ok(_) => crate::fsio::check_regular(p).map(|_| p.to_path_buf()),
            };
        }
        if let Some(p) = &self.tokenizer_path {
            return Ok(p.clone());
        }
        let cache = openpi_cache_tokenizer();
        if let Some(c) = cache.as_ref().filter(|c| c.is_file()) {
            return Ok(c.clone());
        }
        let looked: Vec<String> =
            crate::tokenizer::TOKENIZER_FILES.iter().map(|n| self.dir.join(n).display().to_string()).chain(cache.map(|c| c.display().to_string())).collect();
        Err(Error::Tokenizer {
            path: self.dir.clone(),
            msg: format!(
                "no prompt tokenizer found (looked for {}); PaliGemma's is `paligemma_tokenizer.model` (openpi's assets, RLinf's RLinf/openpi_tokenizer) or google/paligemma-3b-pt-224's tokenizer.json — put it beside the weights or set policy.tokenizer",
                looked.join(", ")
            ),
        })
    }

    pub fn open(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::Io { path: dir.into(), io: std::io::Error::new(std::io::ErrorKind::NotFound, "checkpoint directory not found") });
        }
        let config_path = dir.join("config.json");
        if !config_path.is_file() {
            return Err(Error::Config { path: config_path, msg: "missing: a checkpoint directory needs config.json next to model.safetensors".into() });
        }
        if let Some(family) = crate::flow_mlp::non_pi0_family(dir)? {
            return Err(Error::Config {
                path: config_path,
                msg: format!("this bundle holds a {family}, not π0 / π0.5: this command reads π0 bundles (finetune, eval, info and export read both)"),
            });
        }
        let mut config = Pi0Config::from_checkpoint_config(&config_path)?;
        let mut weights_path = dir.join("model.safetensors");
        let mut trained = None;
        if !weights_path.is_file() && dir.join(delta::BASE_FILE).is_file() {
            let base = BaseRef::read(dir)?;
            if !base.weights.is_file() {
                base.verify(dir)?;
            }
            weights_path = base.weights.clone();
            trained = Some((dir.join(delta::TRAINED_FILE), base));
        }
        let lora = crate::lora::LoraFile::read(dir)?;
        if !weights_path.is_file() {
            return Err(Error::Io { path: weights_path, io: std::io::Error::new(std::io::ErrorKind::NotFound, "model weights not found") });
        }
        let tok = crate::tokenizer::TOKENIZER_FILES.iter().map(|n| dir.join(n)).find(|p| p.is_file());
        let norm_stats = find_norm_stats(dir)?;
        let openpi_libero = norm_stats.as_ref().is_some_and(|(p, _)| is_openpi_libero_asset(p));
        let mut detected = None;
        if !Self::config_names_variant(&config_path)? && weights::holds_pi05(&weights_path)? {
            // openpi's JAX→PyTorch converter (and so RLinf's SFT checkpoints) writes no `pi05` flag: the weights say
            // it. Its π0.5 defaults are `Pi0Config(pi05=True)`'s; `pi05_libero` turns the discrete state off.
            if config_path.with_file_name(crate::config::ARCH_FILE).is_file() {
                // An architecture file from before π0.5 joined: its sizes stand.
                (config.pi05, config.discrete_state_input) = (true, !openpi_libero);
            } else {
                let text = crate::fsio::read_text(&config_path, crate::fsio::MAX_TEXT_BYTES)?;
                let mut value: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Config { path: config_path.clone(), msg: e.to_string() })?;
                value["pi05"] = serde_json::Value::Bool(true);
                if openpi_libero {
                    value["discrete_state_input"] = serde_json::Value::Bool(false);
                }
                config = Pi0Config::from_checkpoint_json(&value).map_err(|msg| Error::Config { path: config_path.clone(), msg })?;
            }
            detected = Some(format!(
                "π0.5 from the weights' adaRMSNorm names (config.json has no `pi05`/`type`), discrete state {}",
                if config.discrete_state_input { "on (openpi's default)" } else { "off (pi05_libero: LIBERO norm stats)" }
            ));
        }
        Ok(Self { dir: dir.into(), config, weights_path, trained, lora, tokenizer_path: tok, norm_stats, detected })
    }

    /// Whether the checkpoint says π0 or π0.5 itself: lerobot's `type`, openpi's `pi05`, robofft's
    /// architecture (file or key).
    fn config_names_variant(config_path: &Path) -> Result<bool> {
        let read = |path: &Path| -> Result<serde_json::Value> {
            let text = crate::fsio::read_text(path, crate::fsio::MAX_TEXT_BYTES)?;
            serde_json::from_str(&text).map_err(|e| Error::Config { path: path.into(), msg: e.to_string() })
        };
        let arch = config_path.with_file_name(crate::config::ARCH_FILE);
        if arch.is_file() {
            // Architecture files from before π0.5 have no `pi05` key.
            return Ok(read(&arch)?.get("pi05").is_some());
        }
        let value = read(config_path)?;
        Ok(["type", "pi05"].iter().any(|k| value.get(k).is_some()) || value.get(crate::config::ARCH_KEY).is_some_and(|a| a.get("pi05").is_some()))
    }

    /// Validates the weights against the config from the file header only.
    pub fn inspect_weights(&self) -> Result<weights::WeightsHeader> {
        weights::inspect(&self.weights_path, &self.config)
    }

    /// The weights by canonical name; for a run checkpoint, the base's with the trained tensors in their place
    /// (after checking the base is the file the run trained from).
    pub fn load_weights(&self, device: &Device) -> Result<LoadedWeights> {
        self.load_weights_stored(device, &|_, _| DType::F32)
    }

    /// [`Checkpoint::load_weights`] keeping each tensor in `storage(name, shape)` (see `weights::Precision`).
    pub fn load_weights_stored(&self, device: &Device, storage: &dyn Fn(&str, &[usize]) -> DType) -> Result<LoadedWeights> {
        let Some((path, base)) = &self.trained else { return weights::load_stored(&self.weights_path, &self.config, device, storage) };
        base.verify(&self.dir)?;
        let (mut trained, adapters) = crate::lora::split(self.load_trained(path, device)?)?;
        for (name, t) in trained.iter_mut() {
            *t = t.to_dtype(storage(name, t.dims()))?;
        }
        let mut loaded = weights::load_stored(&self.weights_path, &self.config, device, storage)?;
        // LoRA adapters are merged into their weights for inference: the model then runs at the base's cost.
        if !adapters.is_empty() {
            let alpha =
                self.lora.ok_or_else(|| Error::Input(format!("{}: LoRA adapters without {} (their α)", self.dir.display(), crate::lora::LORA_FILE)))?.alpha;
            for (w, (a, b)) in adapters {
                let base_w =
                    trained.get(&w).or_else(|| loaded.tensors.get(&w)).ok_or_else(|| Error::Input(format!("no weight `{w}` to merge its adapter into")))?;
                let rank = crate::lora::check_pair(&w, base_w.dims(), a.dims(), b.dims())?;
                let m = crate::lora::merged(base_w, &a, &b, crate::lora::scale(alpha, rank))?;
                trained.insert(w, m);
            }
        }
        loaded.overlaid = trained.keys().cloned().collect();
        loaded.overlaid.sort();
        loaded.tensors.extend(trained);
        Ok(loaded)
    }

    /// A run checkpoint's trained tensors alone (empty for a full checkpoint), without reading the base.
    pub fn trained_tensors(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        match &self.trained {
            Some((path, _)) => self.load_trained(path, device),
            None => Ok(HashMap::new()),
        }
    }

    fn load_trained(&self, path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
        let t = delta::read_trained(path, &self.config, device)?;
        if let Some((_, base)) = &self.trained {
            base.check_trained_names(path, t.keys())?;
        }
        Ok(t)
    }

    pub fn load_model(&self, device: &Device) -> Result<(Pi0, Params, LoadedWeights)> {
        let mut loaded = self.load_weights(device)?;
        let params = Params::new(std::mem::take(&mut loaded.tensors));
        let model = Pi0::new(&self.config, &params, device)?;
        Ok((model, params, loaded))
    }
}

/// Where the weights of a checkpoint directory being written come from.
pub enum WeightsOut<'a> {
    /// Every tensor, in memory.
    Tensors(&'a HashMap<String, Tensor>),
    /// A weights file with some tensors replaced, streamed from the file into `model.safetensors`.
    /// `lora`: α when `overlay` holds LoRA adapters, merged into their weights as they stream.
    Merged { base: &'a Path, overlay: &'a HashMap<String, Tensor>, lora: Option<f64> },
    /// Only the tensors that differ from `base` (`trained.safetensors` + `base_weights.json`): a run checkpoint.
    /// `lora`: α when `trained` holds LoRA adapters (written as `lora.json`).
    Delta { base: &'a BaseRef, trained: &'a HashMap<String, Tensor>, lora: Option<f64> },
}

/// What to put beside the weights when writing a checkpoint directory.
pub struct CheckpointFiles<'a> {
    pub config: &'a Pi0Config,
    pub weights: WeightsOut<'a>,
    pub layout: Layout,
    pub dtype: DType,
    /// (file name, bytes): `tokenizer.json` or `paligemma_tokenizer.model`.
    pub tokenizer: Option<(&'a str, &'a [u8])>,
    /// The policy's I/O conventions, so that they travel with the weights (the policy crate's file, and what
    /// lerobot's processor files state); `None`: no file, the variant's normalisation and absolute actions.
    pub conventions: Option<ConventionsOut<'a>>,
    pub norm_stats: Option<&'a NormStats>,
    /// openpi asset id under which norm stats are written (`assets/<id>/norm_stats.json`).
    pub asset_id: &'a str,
    pub n_action_steps: usize,
}

/// The I/O conventions written beside the weights. Their meaning is the policy crate's (`robofft_policy::conventions`):
/// here they are a file to write and the two values lerobot's processor files state.
pub struct ConventionsOut<'a> {
    /// (file name, bytes): `robofft_io.json`.
    pub file: (&'a str, &'a [u8]),
    pub normalization: NormMode,
    pub delta_action_mask: &'a [bool],
}

pub use crate::owned::remove_dead_temps;

/// Writes a checkpoint directory whole: into a sibling temp directory, then renamed into place. `replace`
/// (`--force`) allows replacing a checkpoint robofft wrote there and nothing else (see `owned`); without it
/// an existing checkpoint is refused, and a directory that appears meanwhile is never replaced (no-clobber
/// rename). A failure — a full disk — leaves `dir` as it was. An output that holds the weights it is made from
/// is refused: replacing it would delete them.
pub fn write_checkpoint_dir(dir: &Path, files: &CheckpointFiles, replace: bool) -> Result<()> {
    let sources: Vec<&Path> = match &files.weights {
        WeightsOut::Tensors(_) => vec![],
        WeightsOut::Merged { base, .. } => vec![base],
        WeightsOut::Delta { base, .. } => vec![base.weights.as_path()],
    };
    write_bundle_dir(dir, replace, &sources, &|tmp| write_checkpoint_files(tmp, files))
}

/// [`write_checkpoint_dir`]'s whole-directory write for any policy bundle: `fill` writes the files into a fresh
/// marked scratch directory, which then replaces `dir` (a checkpoint robofft wrote, with `replace`) or takes its
/// place. `sources` are the files the bundle is made from, which `dir` must not hold.
pub fn write_bundle_dir(dir: &Path, replace: bool, sources: &[&Path], fill: &dyn Fn(&Path) -> Result<()>) -> Result<()> {
    let existing = owned::check_writable(dir, owned::Kind::Checkpoint, replace, "--force", &owned::checkpoint_foreign)?;
    if let Some(src) = sources.iter().find(|s| existing != owned::Existing::Absent && owned::contains(dir, s)) {
        return Err(Error::Input(format!("the output {} holds {}, which this checkpoint is made from; write it elsewhere", dir.display(), src.display())));
    }
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "checkpoint".into());
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    let (tmp_prefix, old_prefix) = (format!(".{name}.tmp"), format!(".{name}.old"));
    remove_dead_temps(parent, &tmp_prefix);
    // A fresh name made exclusively and marked as scratch from the start: nothing already there is reused or
    // deleted, and a kill leaves a directory a later run can prove is its own.
    let tmp = owned::make_fresh_scratch(parent, &tmp_prefix, false)?;
    let written = fill(&tmp).and_then(|_| owned::write_marker(&tmp, owned::Kind::Checkpoint));
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let fail = |e: std::io::Error| {
        let _ = std::fs::remove_dir_all(&tmp);
        if e.kind() == std::io::ErrorKind::AlreadyExists || e.raw_os_error() == Some(libc::ENOTEMPTY) {
            Error::Input(format!("{} appeared while the checkpoint was being written (another robofft writing there?); nothing was replaced", dir.display()))
        } else {
            Error::Io { path: dir.into(), io: e }
        }
    };
    match existing {
        owned::Existing::Absent => owned::rename_noreplace(&tmp, dir).map_err(fail)?,
        owned::Existing::Empty => {
            // `remove_dir` removes only an empty directory: one that filled up meanwhile stays.
            std::fs::remove_dir(dir).map_err(fail)?;
            owned::rename_noreplace(&tmp, dir).map_err(fail)?;
        }
        owned::Existing::Owned => {
            let old = (0..)
                .map(|k| parent.join(format!("{old_prefix}{}-{k}", std::process::id())))
                .find(|p| std::fs::symlink_metadata(p).is_err())
                .expect("a free name");
            owned::rename_noreplace(dir, &old).map_err(io_err(dir))?;
            if let Err(e) = owned::rename_noreplace(&tmp, dir) {
                let _ = owned::rename_noreplace(&old, dir);
                return Err(fail(e));
            }
            // Only what the old checkpoint's marker lists is deleted; anything that appeared in it meanwhile stays.
            let left = owned::remove_checkpoint(&old)?;
            if !left.is_empty() {
                eprintln!(
                    "warning: the replaced checkpoint gained files robofft did not write ({}); they are kept in {}",
                    owned::describe(&left),
                    old.display()
                );
            }
        }
    }
    Ok(())
}

fn write_checkpoint_files(dir: &Path, files: &CheckpointFiles) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    match &files.weights {
        WeightsOut::Tensors(t) => weights::save(t, &dir.join("model.safetensors"), files.layout, files.dtype)?,
        WeightsOut::Merged { base, overlay, lora } => {
            weights::save_merged(base, files.config, overlay, *lora, &dir.join("model.safetensors"), files.layout, files.dtype)?
        }
        WeightsOut::Delta { base, trained, lora } => {
            // Canonical names and f32: these are master weights, read back only by robofft.
            weights::save(trained, &dir.join(delta::TRAINED_FILE), Layout::OpenpiConverted, DType::F32)?;
            base.write(dir)?;
            if let Some(alpha) = lora {
                let json = serde_json::to_string_pretty(&crate::lora::LoraFile { alpha: *alpha }).expect("serialisable");
                write_atomic(&dir.join(crate::lora::LORA_FILE), json.as_bytes())?;
            }
        }
    }
    let cfg = serde_json::to_string_pretty(&files.config.to_checkpoint_json(files.n_action_steps)).expect("serialisable");
    let arch_path = dir.join(crate::config::ARCH_FILE);
    match files.config.architecture_json() {
        Some(arch) => write_atomic(&arch_path, serde_json::to_string_pretty(&arch).expect("serialisable").as_bytes())?,
        None if arch_path.exists() => std::fs::remove_file(&arch_path).map_err(io_err(&arch_path))?,
        None => {}
    }
    write_atomic(&dir.join("config.json"), cfg.as_bytes())?;
    if let Some(ConventionsOut { file: (name, bytes), .. }) = &files.conventions {
        write_atomic(&dir.join(name), bytes)?;
    }
    if let Some((name, tok)) = files.tokenizer {
        write_atomic(&dir.join(name), tok)?;
    }
    if let Some(ns) = files.norm_stats {
        let d = dir.join("assets").join(files.asset_id);
        std::fs::create_dir_all(&d).map_err(io_err(&d))?;
        ns.to_openpi_json(&d.join("norm_stats.json"))?;
        if matches!(files.layout, Layout::Lerobot | Layout::LerobotLegacy) {
            let (mode, mask) = files.conventions.as_ref().map_or((NormMode::default_for(files.config), &[][..]), |c| (c.normalization, c.delta_action_mask));
            crate::lerobot_processor::write(dir, files.config, ns, mode, mask)?;
        }
    }
    Ok(())
}
