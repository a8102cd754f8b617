//! A finetuning run's configuration: one TOML file (`configs/*.toml`) plus `--set section.key=value`
//! overrides (hydra/draccus style). The `[rl]` table starts from a named preset (`preset = "robofft"`) and
//! its keys override the preset's. Unknown keys anywhere are errors that name the key. The resolved config
//! (preset expanded, overrides applied) is what the run directory keeps and what `--resume` reads.

use anyhow::{bail, Context, Result};
pub use robofft_libero_bridge::factory::EnvSection;
use robofft_libero_bridge::factory::RunFacts;
use robofft_rl::{CheckedRlConfig, RlConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The largest run config `RunConfig::parse` reads.
pub const MAX_CONFIG_BYTES: usize = 16 << 20;

/// The `[rl] preset` value written into resolved configs: every field is present, no preset applies.
pub const RESOLVED: &str = "none";

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Run name; the run directory is `<run.out_dir>/<name>-<UTC timestamp>`.
    pub name: String,
    pub policy: PolicySection,
    /// Behaviour cloning on the built-in task before RL (the quickstart's SFT stand-in).
    pub pretrain: Option<PretrainSection>,
    pub env: EnvSection,
    /// Checked as it is read (`RlConfig::checked`): a loaded run config's `[rl]` is ready for the trainer.
    pub rl: CheckedRlConfig,
    #[serde(default)]
    pub eval: EvalSection,
    #[serde(default)]
    pub run: RunSection,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySection {
    /// A checkpoint directory, a Hugging Face hub id (`org/name`), `builtin:tiny` (random tiny π0 with the
    /// built-in tokenizer and neutral norm stats) or `builtin:arena_bc` (`checkpoints/arena_bc`, compiled in).
    pub checkpoint: String,
    /// Hub revision (branch, tag or commit).
    #[serde(default = "default_revision")]
    pub revision: String,
    /// Overrides the checkpoint's normalisation: `zscore` (π0) or `quantile` (π0.5).
    #[serde(default)]
    pub normalization: Option<robofft_model::norm_stats::NormMode>,
    /// Overrides the checkpoint's action convention: `true` = openpi's `extra_delta_transform` (the first 6
    /// action dims relative to the state, as RLinf's and openpi's `pi0_libero` were trained), `false` =
    /// absolute actions. Default: what the checkpoint says (`robofft info` shows it).
    #[serde(default)]
    pub delta_actions: Option<bool>,
    /// A tokenizer file to use instead of the checkpoint's (`tokenizer.json` or PaliGemma's
    /// `paligemma_tokenizer.model`); default: beside the weights, else `~/.cache/openpi/`.
    #[serde(default)]
    pub tokenizer: Option<PathBuf>,
    /// `f32` (default); `bf16`: frozen weight matrices kept in bf16 as openpi keeps them (half the real π0's
    /// resident memory), their products in f32; `bf16-compute`: their products in bf16 too, as openpi runs them.
    /// Trainable tensors, their optimiser state, norms, softmax, RoPE, the time embedding and the loss stay f32.
    #[serde(default)]
    pub precision: robofft_model::weights::Precision,
}

impl PolicySection {
    /// Applies the overrides to a loaded policy's I/O.
    pub fn apply(&self, io: &mut robofft_policy::policy_io::PolicyIo) {
        if let Some(n) = self.normalization {
            io.norm_mode = n;
        }
        if let Some(d) = self.delta_actions {
            io.delta_action_mask = robofft_policy::conventions::delta_mask(d);
        }
    }
}

fn default_revision() -> String {
    "main".into()
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainSection {
    pub steps: usize,
    pub demos: usize,
    #[serde(default = "default_bc_batch")]
    pub batch_size: usize,
    #[serde(default = "default_bc_lr")]
    pub lr: f64,
}

impl PretrainSection {
    pub fn validate(&self) -> Result<()> {
        check_bc_values(self.steps, self.demos, self.batch_size, self.lr).map_err(|e| anyhow::anyhow!("pretrain.{e}"))
    }
}

fn default_bc_batch() -> usize {
    32
}
fn default_bc_lr() -> f64 {
    3e-3
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSection {
    /// Evaluate every this many iterations (0 = only at the end).
    pub every: usize,
    /// Arena: held-out episodes. LIBERO: trials per task (openpi: 50).
    pub episodes: usize,
    /// LIBERO tasks evaluated (empty = the training tasks).
    pub tasks: Vec<usize>,
    /// Videos kept per task at each LIBERO evaluation.
    pub videos: usize,
    /// LIBERO: episode limit of evaluations (default: openpi's per-suite limit).
    pub max_steps: Option<usize>,
}

impl Default for EvalSection {
    fn default() -> Self {
        Self { every: 0, episodes: 50, tasks: vec![], videos: 0, max_steps: None }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    pub out_dir: PathBuf,
    /// Save a checkpoint every this many iterations (the last iteration is always saved).
    pub save_every: usize,
    /// Keep at most this many iteration checkpoints (0 = all).
    pub keep: usize,
    /// Where the model runs: `cpu`, `cuda` or `cuda:N` (a build with `--features cuda`).
    pub device: String,
}

impl Default for RunSection {
    fn default() -> Self {
        Self { out_dir: "runs".into(), save_every: 1, keep: 0, device: "cpu".into() }
    }
}

/// Parses `a.b.c=value`: the value as a TOML literal (number, bool, string, array, inline table), or as a
/// bare string when it is not one.
fn parse_override(s: &str) -> Result<(Vec<String>, toml::Value)> {
    let (path, value) = s.split_once('=').with_context(|| format!("--set `{s}`: expected section.key=value"))?;
    let keys: Vec<String> = path.trim().split('.').map(|k| k.trim().to_string()).collect();
    if keys.iter().any(|k| k.is_empty()) {
        bail!("--set `{s}`: empty key in `{path}`");
    }
    let v = match toml::from_str::<toml::Table>(&format!("v = {}", value.trim())) {
        Ok(mut t) => t.remove("v").expect("parsed"),
        Err(_) => toml::Value::String(value.trim().to_string()),
    };
    Ok((keys, v))
}

fn set_path(t: &mut toml::Table, keys: &[String], v: toml::Value) -> Result<()> {
    let (last, parents) = keys.split_last().expect("non-empty");
    let mut cur = t;
    for k in parents {
        let entry = cur.entry(k.clone()).or_insert_with(|| toml::Value::Table(Default::default()));
        cur = match entry {
            toml::Value::Table(t) => t,
            _ => bail!("--set {}: `{k}` is not a table", keys.join(".")),
        };
    }
    cur.insert(last.clone(), v);
    Ok(())
}

/// Applies the `[rl]` keys of a config over its preset: a top-level value replaces the preset's, a section
/// table (`[rl.ppo]`, …) is merged key by key, and every value inside a section — an enum like
/// `rollout.sampler = {sde = {eta = 0.5}}` included — replaces the preset's whole.
fn merge_over_preset(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(section)), toml::Value::Table(o)) => section.extend(o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Refuses the keys of the flat `[rl]` table that moved into sections, naming their new place.
fn check_moved_keys(rl: &toml::Table) -> Result<()> {
    let moved: Vec<String> = rl
        .keys()
        .filter_map(|k| robofft_rl::config::MOVED_KEYS.iter().find(|(old, _)| old == k).map(|(old, new)| format!("rl.{old} is now rl.{new}")))
        .collect();
    if !moved.is_empty() {
        bail!("{} (the [rl] table has sections: [rl.rollout], [rl.surrogate], [rl.ppo], [rl.pi_rl], [rl.drwr], [rl.critic], [rl.optim])", moved.join(", "));
    }
    Ok(())
}

impl RunConfig {
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self> {
        let text = robofft_model::fsio::read_text(path, robofft_model::fsio::MAX_TEXT_BYTES).with_context(|| format!("reading config {}", path.display()))?;
        Self::parse(&text, overrides).with_context(|| format!("config {}", path.display()))
    }

    pub fn parse(text: &str, overrides: &[String]) -> Result<Self> {
        // Run configs are a few KB; a huge file (a list of millions of layers) is refused before TOML builds
        // its tree of it.
        if text.len() > MAX_CONFIG_BYTES {
            bail!("the config is {} bytes, more than {MAX_CONFIG_BYTES} (run configs are a few KB): is it the right file?", text.len());
        }
        let mut t: toml::Table = toml::from_str(text).context("not valid TOML")?;
        for o in overrides {
            let (keys, v) = parse_override(o)?;
            set_path(&mut t, &keys, v)?;
        }
        let rl = match t.remove("rl") {
            Some(toml::Value::Table(rl)) => rl,
            Some(_) => bail!("`rl` must be a table"),
            None => toml::Table::new(),
        };
        let mut rl = rl;
        let preset = match rl.remove("preset") {
            Some(toml::Value::String(p)) => p,
            Some(v) => bail!("rl.preset must be a string, not {v}"),
            None => "robofft".into(),
        };
        check_moved_keys(&rl)?;
        let resolved_rl = if preset == RESOLVED {
            rl
        } else {
            let base = RlConfig::preset(&preset).with_context(|| format!("unknown rl.preset `{preset}`; choose one of {}", RlConfig::PRESETS.join(", ")))?;
            let mut b = toml::Table::try_from(&base).context("serialising the rl preset")?;
            merge_over_preset(&mut b, rl);
            b
        };
        t.insert("rl".into(), toml::Value::Table(resolved_rl));
        let cfg: RunConfig = serde_path_to_error::deserialize(toml::Value::Table(t)).map_err(|e| {
            let path = e.path().to_string();
            let msg = e.inner().message().to_string();
            if path == "." || msg.contains("unknown field") {
                anyhow::anyhow!("{msg}{}", if path == "." { String::new() } else { format!(" (in `{path}`)") })
            } else {
                anyhow::anyhow!("`{path}`: {msg}")
            }
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        if self.name.is_empty() || self.name.contains('/') {
            bail!("name `{}` must be non-empty and contain no `/`", self.name);
        }
        let facts = RunFacts {
            num_envs: self.rl.rollout.num_envs,
            eval_tasks: &self.eval.tasks,
            eval_episodes: self.eval.episodes,
            pretrain: self.pretrain.is_some(),
            replan_steps: self.rl.rollout.replan_steps,
        };
        self.env.validate(&facts)?;
        if let Some(p) = &self.pretrain {
            p.validate()?;
        }
        if self.eval.episodes == 0 {
            bail!("eval.episodes = 0 is out of range (≥ 1: held-out episodes on the arena, trials per task on LIBERO)");
        }
        if self.run.save_every == 0 {
            bail!("run.save_every must be at least 1");
        }
        crate::device::check(&self.run.device)?;
        self.check_memory()
    }

    /// The model this config's policy has, when it is known without loading anything: the built-in policies
    /// (the tiny π0) and a local checkpoint directory's `config.json`. `None` for a hub id (the trainer checks
    /// once it is loaded) or a directory that does not read (its loading reports that).
    fn known_model(&self) -> Option<robofft_model::Pi0Config> {
        let spec = &self.policy.checkpoint;
        if spec.starts_with("builtin:") {
            return Some(robofft_model::Pi0Config::tiny());
        }
        let config = Path::new(spec).join("config.json");
        config.is_file().then(|| robofft_model::Pi0Config::from_checkpoint_config(&config).ok()).flatten()
    }

    /// Refuses, before any work (behaviour cloning, loading the weights, starting simulators), a run that
    /// cannot fit the memory available: `robofft_rl::memory`'s estimate for the policy's model, weights
    /// included (f32, or 2 B per parameter with bf16-stored matrices), one chunk per episode at least.
    fn check_memory(&self) -> Result<()> {
        let Some(model) = self.known_model() else { return Ok(()) };
        let frozen = if matches!(self.policy.precision, robofft_model::weights::Precision::F32) { 4.0 } else { 2.0 };
        robofft_rl::memory::check(&self.rl, &model, frozen, 1).map_err(|e| anyhow::anyhow!("{e}"))
    }

    /// The resolved config as TOML: `[rl]` complete, `preset = "none"`.
    pub fn to_resolved_toml(&self) -> Result<String> {
        let mut t = toml::Table::try_from(self).context("serialising the config")?;
        if let Some(toml::Value::Table(rl)) = t.get_mut("rl") {
            rl.insert("preset".into(), toml::Value::String(RESOLVED.into()));
        }
        Ok(format!("# Resolved robofft run config (preset expanded, --set applied). `robofft finetune --resume` reads it.\n{}", toml::to_string_pretty(&t)?))
    }
}

/// The behaviour-cloning values both `robofft pretrain` and a run's `[pretrain]` take; the error starts with
/// the key.
pub fn check_bc_values(steps: usize, demos: usize, batch_size: usize, lr: f64) -> std::result::Result<(), String> {
    if steps == 0 {
        return Err("steps = 0 is out of range (≥ 1)".into());
    }
    if demos == 0 {
        return Err("demos = 0 is out of range (≥ 1)".into());
    }
    if !(1..=4096).contains(&batch_size) {
        return Err(format!("batch_size = {batch_size} is out of range (1 to 4096)"));
    }
    if !(lr > 0.0 && lr.is_finite()) {
        return Err(format!("lr = {lr} is out of range (> 0)"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use robofft_rl::config::RolloutSampler;

    const ARENA: &str = "name = \"t\"\n[policy]\ncheckpoint = \"builtin:tiny\"\n[env]\nkind = \"arena\"\n[rl]\npreset = \"arena_robofft\"\n";

    #[test]
    fn an_enum_value_replaces_the_presets_whole() {
        // The preset's sampler is `flow_sde = {noise_level = 0.5}`: merging into it would leave two variants.
        let cfg = RunConfig::parse(ARENA, &["rl.rollout.sampler={sde={eta=0.5}}".into()]).unwrap();
        assert_eq!(cfg.rl.rollout.sampler, RolloutSampler::Sde { eta: 0.5, form: Default::default() });
        // The SDE's form is its own key; left out, it is the paper's Eq. 3.
        let cfg = RunConfig::parse(ARENA, &["rl.rollout.sampler={sde={eta=0.25,form=\"reinflow_chain\"}}".into()]).unwrap();
        assert_eq!(cfg.rl.rollout.sampler, RolloutSampler::Sde { eta: 0.25, form: robofft_rl::config::SdeForm::ReinflowChain });
        let e = RunConfig::parse(ARENA, &["rl.rollout.sampler={sde={eta=0.25,form=\"ito\"}}".into()]).unwrap_err().to_string();
        assert!(e.contains("ito") && e.contains("reinflow_chain"), "{e}");
        let cfg = RunConfig::parse(ARENA, &["rl.rollout.sampler=\"ode\"".into()]).unwrap();
        assert_eq!(cfg.rl.rollout.sampler, RolloutSampler::Ode);
    }

    #[test]
    fn section_keys_override_one_by_one_and_moved_keys_say_where() {
        let cfg = RunConfig::parse(ARENA, &["rl.ppo.clip_low=0.1".into()]).unwrap();
        let preset = RlConfig::arena_robofft();
        assert_eq!((cfg.rl.ppo.clip_low, cfg.rl.ppo.clip_high, cfg.rl.ppo.update_epochs), (0.1, preset.ppo.clip_high, preset.ppo.update_epochs));
        let e = RunConfig::parse(ARENA, &["rl.critic_hidden=[32]".into(), "rl.gamma=0.9".into()]).unwrap_err().to_string();
        assert!(e.contains("rl.critic_hidden is now rl.critic.hidden") && e.contains("rl.gamma is now rl.critic.gamma"), "{e}");
    }

    #[test]
    fn the_resolved_config_reads_back_the_same() {
        let cfg = RunConfig::parse(ARENA, &["rl.rollout.sampler={sde={eta=0.3}}".into(), "rl.surrogate.n_mc=2".into()]).unwrap();
        let again = RunConfig::parse(&cfg.to_resolved_toml().unwrap(), &[]).unwrap();
        assert_eq!(toml::to_string(&again).unwrap(), toml::to_string(&cfg).unwrap());
    }

    #[test]
    fn every_shipped_config_parses_and_the_pi05_ones_take_rlinfs_rollout() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let stem = path.file_stem().unwrap().to_string_lossy().to_string();
            if path.extension().is_some_and(|e| e == "toml") && stem.starts_with("study_") {
                // A study file: every arm's run config resolves and validates.
                let arms = crate::study::check_file(&path, &dir.join("..")).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                // A study compares arms, or (study_robomimic_lift_lr: one setting against the runs of another
                // study) repeats one arm over seeds.
                assert!(arms >= 1, "{}: {arms} arms", path.display());
            } else if path.extension().is_some_and(|e| e == "toml") {
                let cfg = RunConfig::load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                n += 1;
                if path.file_stem().unwrap().to_string_lossy().ends_with("_pi05") {
                    // RLinf libero_*_ppo_openpi_pi05: 3 denoising steps, 5 actions per chunk, 1 update epoch.
                    assert_eq!((cfg.rl.rollout.denoise_steps, cfg.rl.rollout.replan_steps, cfg.rl.ppo.update_epochs), (3, 5, 1), "{}", path.display());
                }
            }
        }
        assert!(n >= 10, "{n} configs");
    }
}
