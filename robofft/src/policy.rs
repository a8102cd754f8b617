//! Where a policy comes from: a checkpoint directory, a Hugging Face hub id (resolved in the standard HF
//! cache), `builtin:tiny`, or `builtin:arena_bc` (the committed 44 % BC checkpoint, compiled in).
//! Each resolves to one `LoadedPolicy` (weights, architecture, tokenizer, norm stats).

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use robofft_model::Pi0Config;
use robofft_rl::loaded_policy::LoadedPolicy;
use std::path::{Path, PathBuf};

const ARENA_BC_FILES: [(&str, &[u8]); 5] = [
    ("config.json", include_bytes!("../../checkpoints/arena_bc/config.json")),
    ("robofft_architecture.json", include_bytes!("../../checkpoints/arena_bc/robofft_architecture.json")),
    ("model.safetensors", include_bytes!("../../checkpoints/arena_bc/model.safetensors")),
    ("tokenizer.json", include_bytes!("../../checkpoints/arena_bc/tokenizer.json")),
    ("assets/robofft/arena/norm_stats.json", include_bytes!("../../checkpoints/arena_bc/assets/robofft/arena/norm_stats.json")),
];

/// `checkpoints/arena_bc` compiled into the binary, so that the embedded default job needs no file.
fn builtin_arena_bc(device: &Device) -> Result<LoadedPolicy> {
    let dir = crate::scratch::temp_dir("arena_bc")?;
    for (name, bytes) in ARENA_BC_FILES {
        let path = dir.join(name);
        std::fs::create_dir_all(path.parent().expect("relative file name"))
            .and_then(|_| std::fs::write(&path, bytes))
            .with_context(|| format!("writing the built-in checkpoint to {}", path.display()))?;
    }
    let loaded = LoadedPolicy::from_dir(&dir, device);
    let _ = std::fs::remove_dir_all(&dir);
    // Its files are gone: the policy lives in memory, like one made by behaviour cloning.
    Ok(LoadedPolicy { source: "builtin:arena_bc (checkpoints/arena_bc)".into(), base_weights: None, ..loaded? })
}

/// A checkpoint directory, a hub id, `builtin:tiny` (random weights from `seed`) or `builtin:arena_bc`;
/// `tokenizer` replaces the checkpoint's tokenizer file (`policy.tokenizer`, `eval --tokenizer`).
/// Each tensor is kept in `storage(name, shape)` (`Precision::storage`).
pub fn resolve_policy(
    spec: &str,
    revision: &str,
    tokenizer: Option<&Path>,
    seed: u64,
    device: &Device,
    storage: &dyn Fn(&str, &[usize]) -> DType,
) -> Result<LoadedPolicy> {
    let mut builtin = match spec {
        "builtin:tiny" => LoadedPolicy { source: "builtin:tiny".into(), ..LoadedPolicy::random(Pi0Config::tiny(), seed, None, device)? },
        "builtin:arena_bc" => builtin_arena_bc(device)?,
        _ if spec.starts_with("builtin:") => bail!("unknown built-in policy `{spec}` (there are builtin:tiny and builtin:arena_bc)"),
        _ => {
            let dir = resolve_checkpoint_dir(spec, revision)?;
            return LoadedPolicy::from_dir_stored(&dir, tokenizer, device, storage);
        }
    };
    builtin.params.store_as(storage)?;
    Ok(builtin)
}

/// `--precision f32|bf16|bf16-compute`.
pub fn parse_precision(s: &str) -> Result<robofft_model::weights::Precision> {
    robofft_model::weights::Precision::parse(s).with_context(|| format!("--precision `{s}` is not one of f32, bf16, bf16-compute"))
}

/// The HF hub cache root: `$HF_HUB_CACHE`, `$HUGGINGFACE_HUB_CACHE`, `$HF_HOME/hub`, `$XDG_CACHE_HOME/huggingface/hub`,
/// `~/.cache/huggingface/hub` (huggingface_hub's order).
pub fn hf_cache_root() -> PathBuf {
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(PathBuf::from);
    if let Some(p) = var("HF_HUB_CACHE").or_else(|| var("HUGGINGFACE_HUB_CACHE")) {
        return p;
    }
    if let Some(h) = var("HF_HOME") {
        return h.join("hub");
    }
    let cache = var("XDG_CACHE_HOME").unwrap_or_else(|| var("HOME").unwrap_or_else(|| PathBuf::from("/root")).join(".cache"));
    cache.join("huggingface").join("hub")
}

fn looks_like_hub_id(s: &str) -> bool {
    let parts: Vec<&str> = s.split('/').collect();
    parts.len() == 2 && parts.iter().all(|p| !p.is_empty() && p.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)) && !p.starts_with('.'))
}

/// Files of a hub repo that make a robofft/lerobot/openpi checkpoint (weights, config, tokenizer, norm stats).
fn wanted(name: &str) -> bool {
    let base = name.rsplit('/').next().unwrap_or(name);
    name == "config.json"
        || name == "model.safetensors"
        || base == "tokenizer.json"
        || base == "norm_stats.json" && name.starts_with("assets/")
        || name.starts_with("policy_preprocessor")
        || name.starts_with("policy_postprocessor")
}

/// Downloads a hub checkpoint into the HF cache through hf-hub; returns its snapshot directory.
fn download(spec: &str, revision: &str, root: &Path) -> Result<PathBuf> {
    use hf_hub::api::sync::ApiBuilder;
    use hf_hub::{Repo, RepoType};
    let api = ApiBuilder::from_env().with_cache_dir(root.to_path_buf()).with_progress(std::io::IsTerminal::is_terminal(&std::io::stderr())).build()?;
    let repo = api.repo(Repo::with_revision(spec.to_string(), RepoType::Model, revision.to_string()));
    let info = repo.info()?;
    let files: Vec<String> = info.siblings.iter().map(|s| s.rfilename.clone()).filter(|f| wanted(f)).collect();
    if !files.iter().any(|f| f == "model.safetensors") {
        bail!(
            "hub repo {spec}@{revision} has no model.safetensors (files: {})",
            info.siblings.iter().map(|s| s.rfilename.as_str()).collect::<Vec<_>>().join(", ")
        );
    }
    let mut snapshot = None;
    for f in &files {
        tracing::info!("downloading {spec}/{f}");
        let p = repo.get(f)?;
        if f == "config.json" {
            snapshot = p.parent().map(Path::to_path_buf);
        }
    }
    snapshot.with_context(|| format!("hub repo {spec}@{revision} has no config.json"))
}

/// A local directory as is; a hub id through the HF cache (`models--org--name/refs/<revision>` → commit →
/// `snapshots/<commit>/`), downloaded through hf-hub when it is not cached and `HF_HUB_OFFLINE` is not set.
/// Otherwise the error says where it looked and what to do.
pub fn resolve_checkpoint_dir(spec: &str, revision: &str) -> Result<PathBuf> {
    let p = Path::new(spec);
    if p.is_dir() {
        return Ok(p.to_path_buf());
    }
    if p.exists() {
        bail!("checkpoint `{spec}` is a file; a checkpoint is the directory that holds config.json and model.safetensors (give its parent directory)");
    }
    if spec.starts_with(['/', '.', '~']) || spec.ends_with(".safetensors") || spec.ends_with(".json") {
        bail!("checkpoint `{spec}`: no such directory");
    }
    if !looks_like_hub_id(spec) {
        bail!("checkpoint `{spec}` is neither a directory nor a hub id (org/name)");
    }
    let root = hf_cache_root();
    let repo = root.join(format!("models--{}", spec.replace('/', "--")));
    let commit = if revision.len() == 40 && revision.chars().all(|c| c.is_ascii_hexdigit()) {
        revision.to_string()
    } else {
        let r = repo.join("refs").join(revision);
        match std::fs::read_to_string(&r) {
            Ok(c) => c.trim().to_string(),
            Err(_) => {
                let offline = std::env::var("HF_HUB_OFFLINE").is_ok_and(|v| v == "1" || v.eq_ignore_ascii_case("true"));
                let why = if offline {
                    "HF_HUB_OFFLINE is set, so nothing was downloaded".to_string()
                } else {
                    match download(spec, revision, &root) {
                        Ok(dir) => return Ok(dir),
                        Err(e) => format!("downloading it failed: {e}"),
                    }
                };
                bail!(
                    "hub checkpoint {spec}@{revision} is not in the Hugging Face cache (looked for {}) and {why}. Fetch it where there is network (`huggingface-cli download {spec}`) and set HF_HUB_CACHE or HF_HOME to that cache, or pass a local directory",
                    r.display()
                )
            }
        }
    };
    let snap = repo.join("snapshots").join(&commit);
    if !snap.join("model.safetensors").exists() {
        bail!("hub checkpoint {spec}@{revision}: snapshot {} has no model.safetensors (incomplete download?)", snap.display());
    }
    Ok(snap)
}
