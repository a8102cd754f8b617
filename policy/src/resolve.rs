//! Where a policy comes from: a checkpoint directory, a Hugging Face hub id (resolved in the standard HF
//! cache), `builtin:tiny`, or `builtin:arena_bc` (the committed 44 % BC checkpoint, compiled in).
//! Each resolves to one `LoadedPolicy` (weights, architecture, tokenizer, norm stats).

use crate::loaded_policy::LoadedPolicy;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use robofft_model::checkpoint::Checkpoint;
use robofft_model::weights::Precision;
use robofft_model::{Params, Pi0Config};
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
        // The directory is new and private (`scratch`); its sub-directories are made here, refusing links.
        let parent = Path::new(name).parent().unwrap_or(Path::new(""));
        robofft_model::fsio::create_dirs_below(&dir, parent)
            .map_err(anyhow::Error::from)
            .and_then(|_| robofft_model::fsio::write_new(&path, bytes).map_err(anyhow::Error::from))
            .with_context(|| format!("writing the built-in checkpoint to {}", path.display()))?;
    }
    let loaded = LoadedPolicy::from_dir(&dir, device);
    let _ = std::fs::remove_dir_all(&dir);
    // Its files are gone: the policy lives in memory, like one made by behaviour cloning.
    Ok(LoadedPolicy { source: "builtin:arena_bc (checkpoints/arena_bc)".into(), base_weights: None, ..loaded? })
}

/// A checkpoint directory, a hub id, `builtin:tiny` (random weights from `seed`) or `builtin:arena_bc`;
/// `tokenizer` replaces the checkpoint's tokenizer file (`policy.tokenizer`, `eval --tokenizer`).
/// Each tensor is kept in `storage(name, shape)` (`Precision::storage`); [`load`] is the call from outside.
fn resolve_policy(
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

/// How a policy is loaded: which revision and tokenizer, where it runs, in which precision. Precision is
/// applied here and nowhere else: each tensor kept in `precision.storage`, the compute mode set, once.
pub struct LoadOptions<'a> {
    /// A hub id's branch, tag or commit (`main`).
    pub revision: &'a str,
    /// A tokenizer file instead of the checkpoint's (`policy.tokenizer`, `eval --tokenizer`).
    pub tokenizer: Option<&'a Path>,
    /// The seed of `builtin:tiny`'s random weights.
    pub seed: u64,
    pub device: &'a Device,
    pub precision: Precision,
    /// Tensors kept in f32 under any precision: the ones a run trains (the optimiser's master weights).
    pub trains: &'a dyn Fn(&str) -> bool,
}

impl<'a> LoadOptions<'a> {
    /// Revision `main`, the checkpoint's tokenizer, seed 0, f32, nothing trained.
    pub fn new(device: &'a Device) -> Self {
        Self { revision: "main", tokenizer: None, seed: 0, device, precision: Precision::F32, trains: &|_| false }
    }

    fn storage(&self, name: &str, shape: &[usize]) -> DType {
        self.precision.storage(name, shape, self.trains)
    }
}

/// The one load call: a checkpoint directory, a hub id, `builtin:tiny` or `builtin:arena_bc` as a
/// [`LoadedPolicy`] (weights, tokenizer, norm stats, I/O conventions) under `o`'s device and precision.
pub fn load(spec: &str, o: &LoadOptions) -> Result<LoadedPolicy> {
    let mut policy = resolve_policy(spec, o.revision, o.tokenizer, o.seed, o.device, &|n, s| o.storage(n, s))?;
    policy.params.set_bf16_compute(o.precision.computes_in_bf16());
    Ok(policy)
}

/// [`load`] of a directory given as a path (a run's `initial_policy/`), whatever its name looks like.
pub fn load_dir(dir: &Path, o: &LoadOptions) -> Result<LoadedPolicy> {
    let mut policy = LoadedPolicy::from_dir_stored(dir, o.tokenizer, o.device, &|n, s| o.storage(n, s))?;
    policy.params.set_bf16_compute(o.precision.computes_in_bf16());
    Ok(policy)
}

/// The weights of the checkpoint directory `dir` alone, under `o`'s device and precision, with the opened
/// checkpoint (architecture, files): for `sample`, whose inputs are already the model's, so a checkpoint
/// without a tokenizer or norm stats serves.
pub fn load_weights(dir: &Path, o: &LoadOptions) -> Result<(Checkpoint, Params)> {
    let ck = Checkpoint::open(dir)?;
    let mut params = Params::new(ck.load_weights_stored(o.device, &|n, s| o.storage(n, s))?.tensors);
    params.set_bf16_compute(o.precision.computes_in_bf16());
    Ok((ck, params))
}

/// `params` (made in memory: random, behaviour-cloned) kept and computed in `precision`, with what `trains`
/// selects in f32 — the same rule [`load`] applies.
pub fn apply_precision(params: &mut Params, precision: Precision, trains: &dyn Fn(&str) -> bool) -> Result<()> {
    params.store_as(&|n, s| precision.storage(n, s, trains))?;
    params.set_bf16_compute(precision.computes_in_bf16());
    Ok(())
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

/// Why a hub request failed, plainly: the hub could not be reached (no network, a proxy, `HF_ENDPOINT`), or it
/// answered that the repo or revision is not there or not public.
fn hub_failure(spec: &str, revision: &str, e: hf_hub::api::sync::ApiError) -> anyhow::Error {
    let raw = e.to_string();
    // ureq words a refusal "status code 401" (2.x) or "http status: 401" (3.x).
    let code = ["401", "403", "404"].into_iter().find(|c| raw.contains(&format!("status code {c}")) || raw.contains(&format!("http status: {c}")));
    match code {
        Some(c @ ("401" | "403")) => anyhow::anyhow!(
            "the Hugging Face hub has no public repo {spec} at revision {revision}: it answered {c} (a gated or private repo needs a token: set HF_TOKEN, or HF_TOKEN_PATH to a token file, or run `huggingface-cli login`) ({raw})"
        ),
        Some(c) => anyhow::anyhow!("the Hugging Face hub has no public repo {spec} at revision {revision}: it answered {c} ({raw})"),
        None => anyhow::anyhow!("the Hugging Face hub could not be reached (no network? {raw})"),
    }
}

/// Whether an environment flag is on as huggingface_hub reads one: `1`, `ON`, `YES` or `TRUE`, in any case.
pub fn env_flag(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| ["1", "ON", "YES", "TRUE"].contains(&v.trim().to_ascii_uppercase().as_str()))
}

/// The hub token as huggingface_hub finds it: `HF_TOKEN` when set and not empty, else the token file at
/// `HF_TOKEN_PATH`, else `$HF_HOME/token` (`~/.cache/huggingface/token`, what `huggingface-cli login` writes).
/// hf-hub 0.5 reads only that last file itself.
pub fn hub_token() -> Option<String> {
    if let Some(t) = std::env::var("HF_TOKEN").ok().map(|t| t.trim().to_string()).filter(|t| !t.is_empty()) {
        return Some(t);
    }
    let path = match std::env::var_os("HF_TOKEN_PATH") {
        Some(p) => PathBuf::from(p),
        None => hf_hub::Cache::from_env().token_path(),
    };
    robofft_model::fsio::read_text(&path, 64 * 1024).ok().map(|t| t.trim().to_string()).filter(|t| !t.is_empty())
}

/// Downloads a hub checkpoint into the HF cache through hf-hub; returns its snapshot directory.
fn download(spec: &str, revision: &str, root: &Path) -> Result<PathBuf> {
    use hf_hub::api::sync::ApiBuilder;
    use hf_hub::{Repo, RepoType};
    let api = ApiBuilder::from_env()
        .with_token(hub_token())
        .with_cache_dir(root.to_path_buf())
        .with_progress(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .build()?;
    let repo = api.repo(Repo::with_revision(spec.to_string(), RepoType::Model, revision.to_string()));
    let info = repo.info().map_err(|e| hub_failure(spec, revision, e))?;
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
        let p = repo.get(f).map_err(|e| hub_failure(spec, revision, e))?;
        if f == "config.json" {
            snapshot = p.parent().map(Path::to_path_buf);
        }
    }
    snapshot.with_context(|| format!("hub repo {spec}@{revision} has no config.json"))
}

fn is_commit_hash(s: &str) -> bool {
    s.len() == 40 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

/// The closest existing directory at or above `p` (the working directory for a relative path with none).
fn closest_existing_parent(p: &Path) -> PathBuf {
    p.ancestors().skip(1).find(|a| !a.as_os_str().is_empty() && a.is_dir()).map_or_else(|| PathBuf::from("."), Path::to_path_buf)
}

/// Checks that everything in a cached snapshot (the directory and, through symlinks, every entry a few levels
/// down) resolves inside the cache `root`: a planted cache must not hand over files from elsewhere.
fn check_inside_cache(snap: &Path, root: &Path, spec: &str) -> Result<PathBuf> {
    let root = std::fs::canonicalize(root).with_context(|| format!("the Hugging Face cache {}", root.display()))?;
    let outside =
        |p: &Path| anyhow::anyhow!("hub checkpoint {spec}: {} resolves outside the Hugging Face cache {}; refusing to load it", p.display(), root.display());
    let canon = std::fs::canonicalize(snap).with_context(|| format!("hub checkpoint {spec}: snapshot {}", snap.display()))?;
    if !canon.starts_with(&root) {
        return Err(outside(snap));
    }
    let mut stack = vec![(snap.to_path_buf(), 0)];
    while let Some((d, depth)) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("reading {}", d.display()))?.filter_map(|e| e.ok()) {
            let p = e.path();
            // A dangling link fails where it is read, with its name; what resolves must resolve inside.
            if let Ok(c) = std::fs::canonicalize(&p) {
                if !c.starts_with(&root) {
                    return Err(outside(&p));
                }
                if depth < 4 && c.is_dir() {
                    stack.push((p, depth + 1));
                }
            }
        }
    }
    Ok(snap.to_path_buf())
}

/// A local directory as is; a hub id through the HF cache (`models--org--name/refs/<revision>` → commit →
/// `snapshots/<commit>/`), downloaded through hf-hub when it is not cached and `HF_HUB_OFFLINE` is not set.
/// A spec that looks like a path, or whose parent directory exists, is a local path that does not exist, never
/// a hub id; a ref must hold a commit hash, and the snapshot must resolve inside the cache.
/// Otherwise the error says where it looked and what to do.
pub fn resolve_checkpoint_dir(spec: &str, revision: &str) -> Result<PathBuf> {
    let p = Path::new(spec);
    if p.is_dir() {
        return Ok(p.to_path_buf());
    }
    if p.exists() {
        bail!("checkpoint `{spec}` is a file; a checkpoint is the directory that holds config.json and model.safetensors (give its parent directory)");
    }
    let parent = p.parent().filter(|q| !q.as_os_str().is_empty());
    let path_like = spec.starts_with(['/', '.', '~']) || spec.ends_with(".safetensors") || spec.ends_with(".json") || spec.matches('/').count() > 1;
    if path_like || parent.is_some_and(Path::is_dir) {
        let near = closest_existing_parent(p);
        let why = match parent.filter(|q| q.is_dir()) {
            Some(q) if !path_like => format!(
                " (`{}` is a local directory, so this is a path, not a hub id; for the hub repo of that name, run robofft from another directory)",
                q.display()
            ),
            _ => String::new(),
        };
        bail!("checkpoint `{spec}`: no such directory{why}; the closest existing directory is {}", near.display());
    }
    if !looks_like_hub_id(spec) {
        bail!("checkpoint `{spec}` is neither a directory nor a hub id (org/name)");
    }
    // A revision is a branch, tag or commit name inside the repo's refs: never a way out of it.
    if revision.is_empty() || Path::new(revision).components().any(|c| !matches!(c, std::path::Component::Normal(_))) {
        bail!("revision `{revision}` is not a branch, tag or commit hash");
    }
    let root = hf_cache_root();
    let repo = root.join(format!("models--{}", spec.replace('/', "--")));
    let commit = if is_commit_hash(revision) {
        revision.to_string()
    } else {
        let r = repo.join("refs").join(revision);
        match robofft_model::fsio::read_text(&r, 4096) {
            Ok(c) if is_commit_hash(c.trim()) => c.trim().to_string(),
            Ok(c) => bail!(
                "hub checkpoint {spec}@{revision}: {} holds {:?}, not a commit hash (40 hex digits); the cache is corrupt or was tampered with",
                r.display(),
                c.trim()
            ),
            Err(_) => {
                let offline = env_flag("HF_HUB_OFFLINE");
                let why = if offline {
                    "HF_HUB_OFFLINE is set, so nothing was downloaded".to_string()
                } else {
                    match download(spec, revision, &root) {
                        Ok(dir) => return check_inside_cache(&dir, &root, spec),
                        Err(e) => format!("downloading it failed: {e:#}"),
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
    check_inside_cache(&snap, &root, spec)
}
