//! The policy bundle: everything that travels with a policy — its weights and its observation/action I/O
//! (architecture, prompt tokenizer, norm stats) — with the one loader from a checkpoint directory and the one
//! writer back to one. RL, behaviour cloning, evaluation and export all hand this type around.

use crate::bundle::Bundle;
use crate::conventions::{conventions_out, IoSettings};
use crate::policy_io::PolicyIo;
use anyhow::{Context, Result};
use candle_core::{DType, Device};
use robofft_model::checkpoint::{write_checkpoint_dir, CheckpointFiles, WeightsOut};
use robofft_model::delta::BaseRef;
use robofft_model::flow_mlp::{BundleConfig, FlowMlpBundle};
use robofft_model::init::random_weights;
use robofft_model::norm_stats::{NormMode, NormStats};
use robofft_model::tokenizer::PromptTokenizer;
use robofft_model::weights::Layout;
use robofft_model::{Params, Pi0Config};
use std::path::Path;

pub struct LoadedPolicy {
    /// Which family and architecture (π0 / π0.5, or the Robomimic flow MLP with its bundle settings).
    pub arch: PolicyArch,
    pub params: Params,
    /// Architecture, tokenizer (with the bytes of its `tokenizer.json`) and norm stats.
    pub io: PolicyIo,
    /// Where it came from, for logs.
    pub source: String,
    /// Which norm stats file and I/O conventions are in force, and why (for logs and `robofft info`).
    pub io_report: String,
    /// The weights file the tensors came from (the base of a run checkpoint); `None` when made in memory.
    pub base_weights: Option<std::path::PathBuf>,
    /// Tensors that differ from `base_weights` (a run checkpoint's trained ones): a run started from this policy
    /// must keep them in its own checkpoints.
    pub overlaid: Vec<String>,
}

/// A bundle's family and architecture.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyArch {
    Pi0(Pi0Config),
    /// The Robomimic state policy (ReinFlow's FlowMLP) with its bundle's settings.
    FlowMlp(BundleConfig),
}

impl PolicyArch {
    /// (camera slots, image side) the policy reads: a state policy reads none.
    pub fn cameras(&self) -> (usize, usize) {
        match self {
            PolicyArch::Pi0(c) => (c.num_cameras, c.vision.image_size),
            PolicyArch::FlowMlp(_) => (0, 0),
        }
    }
    pub fn action_horizon(&self) -> usize {
        match self {
            PolicyArch::Pi0(c) => c.action_horizon,
            PolicyArch::FlowMlp(b) => b.architecture.action_horizon,
        }
    }
    /// The generative family (the models' own `FlowPolicy::family`, known before one is built).
    pub fn family(&self) -> crate::flow_policy::PolicyFamily {
        match self {
            PolicyArch::FlowMlp(b) if b.diffusion.is_some() => crate::flow_policy::PolicyFamily::Diffusion,
            _ => crate::flow_policy::PolicyFamily::Flow,
        }
    }
    /// For messages: "π0", "π0.5", "flow MLP", "diffusion MLP".
    pub fn name(&self) -> String {
        match self {
            PolicyArch::Pi0(c) => c.variant_name().to_string(),
            PolicyArch::FlowMlp(b) => b.family_name().into(),
        }
    }
}

impl LoadedPolicy {
    /// The π0 architecture; an error naming the family for a policy of another one (a π0-only command).
    pub fn pi0_cfg(&self) -> Result<&Pi0Config> {
        match &self.arch {
            PolicyArch::Pi0(c) => Ok(c),
            other => anyhow::bail!("{} holds a {} policy; this needs π0 / π0.5", self.source, other.name()),
        }
    }

    /// The bundle's π0 inputs (π0 bundles only).
    fn pi0_reads(&self) -> Result<&crate::policy_io::Pi0Reads> {
        self.io.pi0().with_context(|| format!("{} holds a {} policy; this needs π0 / π0.5", self.source, self.arch.name()))
    }

    /// A flow MLP bundle's weights, statistics and I/O (its state normalised as the bundle says, actions
    /// unnormalised back, no delta dims).
    fn from_flow_mlp_dir(dir: &Path, device: &Device) -> Result<Self> {
        let b = FlowMlpBundle::open(dir)?;
        let params = b.load(device)?;
        let a = &b.config.architecture;
        let mut io = PolicyIo::state_only(a.obs_dim, a.action_dim, b.norm.clone());
        io.norm_mode = b.config.normalization;
        Ok(Self {
            io_report: format!(
                "norm stats {}; normalisation {}, absolute actions",
                dir.join(robofft_model::flow_mlp::NORM_STATS).display(),
                io.norm_mode.name()
            ),
            arch: PolicyArch::FlowMlp(b.config.clone()),
            params,
            io,
            source: dir.display().to_string(),
            base_weights: Some(b.weights_path.clone()),
            overlaid: vec![],
        })
    }

    /// A flow MLP policy made in memory (behaviour cloning): its bundle settings, weights and statistics.
    pub fn flow_mlp(config: BundleConfig, params: Params, norm: NormStats, source: impl Into<String>) -> Self {
        let a = &config.architecture;
        let mut io = PolicyIo::state_only(a.obs_dim, a.action_dim, norm);
        io.norm_mode = config.normalization;
        Self {
            io_report: format!("norm stats made from the demonstrations; normalisation {}, absolute actions", io.norm_mode.name()),
            arch: PolicyArch::FlowMlp(config),
            params,
            io,
            source: source.into(),
            base_weights: None,
            overlaid: vec![],
        }
    }

    /// A checkpoint directory (robofft, lerobot or openpi-converted): weights, tokenizer, norm stats.
    /// The directory is opened once.
    pub fn from_dir(dir: &Path, device: &Device) -> Result<Self> {
        Self::from_dir_with(dir, None, device)
    }

    /// [`LoadedPolicy::from_dir`] with an explicit tokenizer file (`policy.tokenizer`); without one the
    /// tokenizer beside the weights, else openpi's cache (`~/.cache/openpi/paligemma_tokenizer.model`).
    pub fn from_dir_with(dir: &Path, tokenizer: Option<&Path>, device: &Device) -> Result<Self> {
        Self::from_dir_stored(dir, tokenizer, device, &|_, _| DType::F32)
    }

    /// [`LoadedPolicy::from_dir_with`] keeping each tensor in `storage(name, shape)` (`Precision::storage`).
    pub(crate) fn from_dir_stored(dir: &Path, tokenizer: Option<&Path>, device: &Device, storage: &dyn Fn(&str, &[usize]) -> DType) -> Result<Self> {
        if robofft_model::flow_mlp::non_pi0_family(dir)?.is_some() {
            anyhow::ensure!(tokenizer.is_none(), "{} holds a flow MLP policy, which reads no prompt: drop policy.tokenizer / --tokenizer", dir.display());
            return Self::from_flow_mlp_dir(dir, device);
        }
        let Bundle { checkpoint: ck, conventions } = Bundle::open(dir)?;
        let tok_path = ck.find_tokenizer(tokenizer)?;
        let tokenizer = PromptTokenizer::from_file(&tok_path)?;
        let (_, norm) = ck.norm_stats.clone().with_context(|| {
            format!(
                "{} has no norm stats (assets/<id>/norm_stats.json as openpi writes them, or lerobot's normaliser safetensors); compute them on the finetuning data first",
                dir.display()
            )
        })?;
        let loaded = ck.load_weights_stored(device, storage)?;
        let overlaid = loaded.overlaid;
        let params = Params::new(loaded.tensors);
        let mut io = PolicyIo::new(ck.config.clone(), tokenizer, norm);
        io.norm_mode = conventions.normalization;
        io.delta_action_mask = conventions.delta_action_mask;
        let norm_path = ck.norm_stats.as_ref().map(|(p, _)| p.display().to_string()).unwrap_or_default();
        Ok(Self {
            arch: PolicyArch::Pi0(ck.config.clone()),
            params,
            io,
            source: dir.display().to_string(),
            io_report: format!("tokenizer {}; norm stats {norm_path}; {}", tok_path.display(), conventions.why),
            base_weights: Some(ck.weights_path.clone()),
            overlaid,
        })
    }

    /// Random weights for `cfg` with the built-in tiny tokenizer; `norm` defaults to the neutral stats.
    pub fn random(cfg: Pi0Config, seed: u64, norm: Option<NormStats>, device: &Device) -> Result<Self> {
        let tokenizer = PromptTokenizer::tiny(cfg.vocab_size)?;
        let norm = norm.unwrap_or_else(|| NormStats::neutral(cfg.state_dim, cfg.action_dim));
        let params = Params::new(random_weights(&cfg, seed, device)?);
        Ok(Self {
            arch: PolicyArch::Pi0(cfg.clone()),
            params,
            io_report: format!("built-in tokenizer and norm stats; normalisation {}, absolute actions", NormMode::default_for(&cfg).name()),
            io: PolicyIo::new(cfg, tokenizer, norm),
            source: "random weights".into(),
            base_weights: None,
            overlaid: vec![],
        })
    }

    /// This policy's weights carried into another architecture that shares its vision tower and prefix
    /// Gemma: the other variant (π0 → π0.5 or back, as openpi starts π0.5 from PaliGemma's weights) and/or an
    /// action expert of another width or MLP size (as π0 starts a fresh action expert on a pretrained VLM).
    /// Every tensor whose name and shape both have is kept, the rest (π0.5's time MLP and adaRMSNorm
    /// modulations, a resized expert's tensors) are random from `seed`. The tokenizer is kept; `norm` replaces
    /// the norm stats (the new expert learns a new action space), normalised as `cfg`'s variant does.
    /// Returns the new policy and how many tensors were kept and made fresh.
    pub fn transplant(self, cfg: Pi0Config, norm: NormStats, seed: u64, device: &Device) -> Result<(Self, usize, usize)> {
        // The prompt length holds no tensor: the discrete state needs a longer one. The expert's width and MLP
        // are free; its depth and heads are the prefix's (one shared attention), which `validate` enforces.
        let mut expert = self.pi0_cfg()?.action_expert.clone();
        (expert.width, expert.mlp_dim) = (cfg.action_expert.width, cfg.action_expert.mlp_dim);
        let same_vlm = Pi0Config {
            pi05: cfg.pi05,
            discrete_state_input: cfg.discrete_state_input,
            max_token_len: cfg.max_token_len,
            action_expert: expert,
            ..self.pi0_cfg()?.clone()
        };
        anyhow::ensure!(
            same_vlm == cfg,
            "cannot carry {} weights into this architecture: only its other variant (π0 ↔ π0.5) and action experts of \
             another width or MLP size share its vision tower and prefix Gemma",
            self.pi0_cfg()?.variant_name()
        );
        let old = self.params.snapshot()?.into_tensors();
        let mut tensors = random_weights(&cfg, seed, device)?;
        let mut kept = 0;
        for (name, t) in tensors.iter_mut() {
            if let Some(o) = old.get(name).filter(|o| o.dims() == t.dims()) {
                *t = o.clone();
                kept += 1;
            }
        }
        let fresh = tensors.len() - kept;
        let source = format!("{} carried into {} ({kept} tensors kept, {fresh} fresh)", self.source, cfg.variant_name());
        let io_report = format!("tokenizer kept; norm stats replaced; normalisation {}, absolute actions", NormMode::default_for(&cfg).name());
        let crate::policy_io::ModelReads::Pi0(reads) = self.io.reads else { anyhow::bail!("only a π0 bundle carries over into another π0 variant") };
        let policy = Self {
            arch: PolicyArch::Pi0(cfg.clone()),
            params: Params::new(tensors),
            io: PolicyIo::new(cfg, reads.tokenizer, norm),
            source,
            io_report,
            base_weights: None,
            overlaid: vec![],
        };
        Ok((policy, kept, fresh))
    }

    /// The same I/O with other weights (a finetuned or behaviour-cloned policy of this one).
    pub fn with_params(self, params: Params, source: impl Into<String>) -> Self {
        Self { params, source: source.into(), base_weights: None, overlaid: vec![], ..self }
    }

    /// Writes `params` (the current values of this policy's weights) with this policy's tokenizer and norm
    /// stats as an inference checkpoint directory.
    #[allow(clippy::too_many_arguments)]
    pub fn write(&self, dir: &Path, params: &Params, layout: Layout, dtype: DType, asset_id: &str, n_action_steps: usize, replace: bool) -> Result<()> {
        if let PolicyArch::FlowMlp(b) = &self.arch {
            // One layout, f32 (the network is small; its master weights are what a run resumes from).
            return self.write_flow_mlp(dir, b, params, n_action_steps, replace);
        }
        // A trainable tensor's values are read where they are: no snapshot copy of the model.
        self.write_weights(dir, WeightsOut::Tensors(params.tensors()), layout, dtype, asset_id, n_action_steps, replace)
    }

    /// A run checkpoint of this policy: the tensors named in `changed` (what the run trains, plus what this
    /// policy already holds apart from its base) and a reference to `base`, the file every other tensor is in.
    pub fn write_delta(&self, dir: &Path, params: &Params, changed: &[String], base: &BaseRef, n_action_steps: usize) -> Result<()> {
        if let PolicyArch::FlowMlp(b) = &self.arch {
            // Every tensor of the flow MLP trains: its run checkpoints are whole bundles.
            return self.write_flow_mlp(dir, b, params, n_action_steps, false);
        }
        let mut trained = std::collections::HashMap::with_capacity(changed.len());
        for name in changed.iter().chain(&self.overlaid) {
            let t = params.tensors().get(name).with_context(|| format!("no tensor `{name}` to save"))?;
            trained.insert(name.clone(), t.clone());
        }
        let lora = params.lora_alpha().filter(|_| trained.keys().any(|n| robofft_model::lora::adapted_weight(n).is_some()));
        // The names are recorded beside the reference: reading checks every one is there (a lost tensor must not
        // silently become the base's untrained one).
        let mut names: Vec<String> = trained.keys().cloned().collect();
        names.sort();
        let base = BaseRef { trained: Some(names), ..base.clone() };
        self.write_weights(
            dir,
            WeightsOut::Delta { base: &base, trained: &trained, lora },
            Layout::OpenpiConverted,
            DType::F32,
            "robofft",
            n_action_steps,
            false,
        )
    }

    fn write_flow_mlp(&self, dir: &Path, b: &BundleConfig, params: &Params, n_action_steps: usize, replace: bool) -> Result<()> {
        let config = BundleConfig { n_action_steps, normalization: self.io.norm_mode, ..b.clone() };
        let tensors: std::collections::HashMap<String, candle_core::Tensor> =
            params.tensors().iter().map(|(k, t)| t.to_dtype(DType::F32).map(|t| (k.clone(), t))).collect::<candle_core::Result<_>>()?;
        robofft_model::flow_mlp::write_bundle(dir, &config, &tensors, &self.io.norm, replace)?;
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn write_weights(&self, dir: &Path, weights: WeightsOut, layout: Layout, dtype: DType, asset_id: &str, n_action_steps: usize, replace: bool) -> Result<()> {
        let settings = IoSettings { normalization: Some(self.io.norm_mode), delta_action_mask: Some(self.io.delta_action_mask.clone()) };
        let bytes = settings.to_bytes();
        let cfg = self.pi0_cfg()?;
        let reads = self.pi0_reads()?;
        write_checkpoint_dir(
            dir,
            &CheckpointFiles {
                config: cfg,
                weights,
                layout,
                dtype,
                tokenizer: Some((reads.tokenizer.file_name(), reads.tokenizer.file_bytes())),
                conventions: Some(conventions_out(&settings, &bytes, cfg)),
                norm_stats: Some(&self.io.norm),
                asset_id,
                n_action_steps,
            },
            replace,
        )?;
        Ok(())
    }
}
