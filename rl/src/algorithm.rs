//! The seam between the shared RL loop and the algorithms: each algorithm is one `PolicyObjective` (in
//! `algorithms/`), which samples the rollout's chunks (with the sampler its loss needs) and keeps what it needs
//! of each sample (an opaque `SampleRecord`), says which extra heads it trains and what it needs of the
//! configuration, and gives its policy loss with ratio statistics for one micro-batch. The trainer, the rollout,
//! the config check and `robofft bench rl` all go through it, so a benchmark times exactly the loss the trainer
//! optimises.

use crate::algorithms::{dppo::Dppo, drwr::Drwr, flow_noise::FlowNoise, flow_sde::FlowSde, reinflow::ReinFlow, surrogate_ppo::SurrogatePpo};
use crate::config::{Algorithm, RlConfig, RolloutConfig};
use crate::flow_policy::{Conditioning, FlowPolicy, PolicyFamily};
use crate::inputs::ModelInput;
use crate::pi_rl::NoiseHead;
use crate::ppo::RatioStats;
use crate::rollout::{plain_chunks, ChunkCall, ChunkSample, SampleRecord, SampledChunks};
use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::rngs::StdRng;
use robofft_model::Observation;
use serde::{Deserialize, Serialize};

/// One micro-batch of rollout samples as tensors, in model space: what every objective reads, and each
/// sample's record for the objective to stack what it keeps (the π_RL chains) in its own file.
pub struct MicroBatch {
    pub obs: Observation,
    /// a⁰ [B, H, A].
    pub actions: Tensor,
    /// Normalised advantages [B].
    pub advantages: Tensor,
    /// The objective's record of each sample (`PolicyObjective::sample_chunks` made them).
    pub records: Vec<SampleRecord>,
    /// Action width of the environment (the first dims of the padded action).
    pub env_dims: usize,
    /// Each chunk's index in the iteration's rollout (what an objective's per-sample state is keyed by).
    pub samples: Vec<usize>,
}

/// One scalar per sample → [B].
fn per_sample(batch: &[&ChunkSample], f: impl Fn(&ChunkSample) -> f32, dev: &Device) -> candle_core::Result<Tensor> {
    Tensor::from_vec(batch.iter().map(|s| f(s)).collect::<Vec<f32>>(), batch.len(), dev)
}

/// One [H·A] chunk per item → [B, H, A] (a⁰ here; the objectives' kept chain states in their files).
pub fn stack_chunks<T>(items: &[T], f: impl Fn(&T) -> &[f32], h: usize, a: usize, dev: &Device) -> candle_core::Result<Tensor> {
    Tensor::from_vec(items.iter().flat_map(|s| f(s).to_vec()).collect::<Vec<f32>>(), (items.len(), h, a), dev)
}

impl MicroBatch {
    /// The samples' model inputs are the rollout's, stacked: nothing is pre-processed again.
    /// `batch[j]` is sample `indices[j]` of the rollout.
    pub fn from_samples(batch: &[&ChunkSample], indices: &[usize], horizon: usize, action_dim: usize, env_dims: usize, dev: &Device) -> Result<Self> {
        let (h, a) = (horizon, action_dim);
        let inputs: Vec<&ModelInput> = batch.iter().map(|s| &s.input).collect();
        Ok(Self {
            obs: ModelInput::stack(&inputs, dev)?,
            actions: stack_chunks(batch, |s| &s.actions, h, a, dev)?,
            advantages: per_sample(batch, |s| s.advantage, dev)?,
            records: batch.iter().map(|s| s.record.clone()).collect(),
            env_dims,
            samples: indices.to_vec(),
        })
    }

    pub fn len(&self) -> usize {
        self.obs.batch()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The policies an update step sees.
pub struct Models<'a> {
    /// θ, with the graph of its trainable tensors.
    pub theta: &'a dyn FlowPolicy,
    /// θ_old: the policy that collected the rollout (frozen snapshot of this iteration's start).
    pub old: &'a dyn FlowPolicy,
    /// The frozen initial policy (KL reference).
    pub reference: &'a dyn FlowPolicy,
    /// Flow-Noise's learned noise head.
    pub noise_head: Option<&'a NoiseHead>,
    /// RoboFFT-D's best-evaluation anchor (`rl.surrogate.anchor_weight` > 0).
    pub anchor: Option<&'a dyn FlowPolicy>,
    /// Until θ takes its first optimiser step of the iteration it *is* θ_old: no separate θ_old pass.
    pub theta_is_old: bool,
    /// Whether the update trains something in the prefix (`RlConfig::prefix_trains`).
    pub prefix_trains: bool,
}

impl Models<'_> {
    /// θ's prefix cache for a micro-batch: with the VLM frozen (expert scope, LoRA on the action expert only)
    /// it has no graph, and θ_old and θ_ref reuse it; when the prefix trains it keeps θ's graph.
    pub fn theta_cache(&self, obs: &Observation) -> Result<Conditioning> {
        let cache = self.theta.condition(obs)?;
        Ok(if self.prefix_trains { cache } else { self.theta.detach(&cache)? })
    }

    /// The prefix cache of a frozen model (θ_old, θ_ref): with the VLM frozen it is θ's own, detached;
    /// otherwise that model's own prefix, without a graph.
    pub fn frozen_cache(&self, model: &dyn FlowPolicy, theta_cache: &Conditioning, obs: &Observation) -> Result<Conditioning> {
        Ok(if self.prefix_trains { model.detach(&model.condition(obs)?)? } else { theta_cache.clone() })
    }
}

/// What an objective returns for a micro-batch.
pub struct PolicyLoss {
    /// The scalar to minimise (policy term only; the trainer adds the critic's).
    pub loss: Tensor,
    pub stats: RatioStats,
    /// Extra metrics (name, value), averaged over the iteration by the trainer.
    pub extra: Vec<(String, f64)>,
}

/// What an objective keeps over one iteration's update, in its own file (RoboFFT: the per-iteration
/// Monte-Carlo draw seeds and the frozen θ_old / θ_ref losses computed on them); `()` when it keeps nothing.
pub type UpdateState = Box<dyn std::any::Any + Send>;

pub trait PolicyObjective: Sync {
    /// Problems with `cfg` for this algorithm (e.g. the rollout sampler its log-prob is of), each naming its key.
    fn check(&self, cfg: &RlConfig) -> Vec<String>;
    /// The one policy family the algorithm works on (the chain objectives: their likelihoods are of one family's
    /// sampler); `None` when any family's matching error serves (the forward-process surrogate, DRWR).
    fn policy_family(&self, _cfg: &RlConfig) -> Option<PolicyFamily> {
        None
    }
    /// One rollout call's chunks a⁰ from `call.noise`, with this objective's record of each sample; `rng` is
    /// the rollout's stream, after the noise was drawn from it. The default runs the configured plain sampler
    /// and keeps nothing (RoboFFT, FPO, DRWR: their losses need only a⁰).
    fn sample_chunks(&self, cfg: &RolloutConfig, call: &ChunkCall, rng: &mut StdRng) -> Result<SampledChunks> {
        Ok(SampledChunks { actions: plain_chunks(cfg, call, rng)?, records: vec![SampleRecord::default(); call.noise.dim(0)?] })
    }
    /// Whether the algorithm trains a learned noise head beside the policy.
    fn needs_noise_head(&self) -> bool {
        false
    }
    /// The noise head of an objective that `needs_noise_head`, for a policy of `width` features and chunks
    /// [horizon, action_dim]: π_RL's per-step head by default.
    fn build_noise_head(
        &self,
        width: usize,
        _horizon: usize,
        action_dim: usize,
        cfg: &RlConfig,
        rng: &mut StdRng,
        device: &Device,
    ) -> Result<Option<NoiseHead>> {
        Ok(match self.needs_noise_head() {
            true => Some(NoiseHead::new(width, action_dim, cfg.pi_rl.noise_std_range, rng, device)?),
            false => None,
        })
    }
    /// The objective's state for the update of an iteration of `samples` rollout samples, made once before its
    /// first epoch; `rng` is the update's stream (RoboFFT draws its per-iteration draw seed from it).
    fn begin_update(&self, _cfg: &RlConfig, _samples: usize, _rng: &mut StdRng) -> Result<UpdateState> {
        Ok(Box::new(()))
    }
    /// The policy loss of one micro-batch. `theta_cache` is θ's prefix cache (detached in expert scope);
    /// `state` is what `begin_update` made; `rng` draws whatever the objective samples (the surrogate's (t, ε)).
    fn policy_loss(
        &self,
        cfg: &RlConfig,
        models: &Models,
        theta_cache: &Conditioning,
        mb: &MicroBatch,
        state: &mut UpdateState,
        rng: &mut StdRng,
    ) -> Result<PolicyLoss>;
}

impl RlConfig {
    /// The one check of a configuration: every problem with the values, each naming its key, the value and the
    /// valid range — the settings' own ranges (`setting_problems`), then what the configured objective needs of
    /// them — in one message, or the configuration as a `CheckedRlConfig`. Here rather than in `config.rs`, so
    /// that the dependency runs one way (the objectives read the configuration; the configuration knows no
    /// objective).
    pub fn checked(self) -> Result<CheckedRlConfig> {
        let mut bad = self.setting_problems();
        bad.extend(objective(self.algorithm).check(&self));
        anyhow::ensure!(bad.is_empty(), "{}", bad.join("; "));
        Ok(CheckedRlConfig(self))
    }
}

/// An `RlConfig` that passed `RlConfig::checked`: the trainer takes only this, so no unchecked configuration
/// trains and none is checked twice. It reads as the `RlConfig` it wraps; a run config deserialises straight
/// into it (the check runs once, as the `[rl]` table is read) and serialises as the plain table.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "RlConfig", into = "RlConfig")]
pub struct CheckedRlConfig(RlConfig);

impl std::ops::Deref for CheckedRlConfig {
    type Target = RlConfig;
    fn deref(&self) -> &RlConfig {
        &self.0
    }
}

impl TryFrom<RlConfig> for CheckedRlConfig {
    type Error = String;
    fn try_from(cfg: RlConfig) -> Result<Self, String> {
        cfg.checked().map_err(|e| e.to_string())
    }
}

impl From<CheckedRlConfig> for RlConfig {
    fn from(c: CheckedRlConfig) -> Self {
        c.0
    }
}

/// The one place an `Algorithm` name becomes its implementation.
pub fn objective(algorithm: Algorithm) -> &'static dyn PolicyObjective {
    match algorithm {
        // FPO is RoboFFT's objective with FPO's settings (α = 1, no KL, ODE rollouts): one implementation.
        Algorithm::Robofft | Algorithm::Fpo => &SurrogatePpo,
        Algorithm::Drwr => &Drwr,
        Algorithm::FlowSde => &FlowSde,
        Algorithm::FlowNoise => &FlowNoise,
        Algorithm::Reinflow => &ReinFlow,
        Algorithm::Dppo => &Dppo,
    }
}

/// Whether a policy of `family` (from `source`, for the message) can be trained with `cfg`: the objective's family
/// and the rollout sampler's, each mismatch naming the key, checked before any simulator starts.
pub fn check_policy_family(cfg: &RlConfig, family: PolicyFamily, source: &str) -> Result<()> {
    let mut bad = Vec::new();
    if let Some(f) = objective(cfg.algorithm).policy_family(cfg).filter(|&f| f != family) {
        bad.push(format!("rl.algorithm = \"{}\" trains a {} policy", cfg.algorithm.name(), f.name()));
    }
    let s = cfg.rollout.sampler;
    if s.family() != family {
        bad.push(format!("rl.rollout.sampler = \"{}\" samples a {} policy", s.name(), s.family().name()));
    }
    anyhow::ensure!(
        bad.is_empty(),
        "{source} is a {} policy, but {} (a {} checkpoint given to a {} config?)",
        family.name(),
        bad.join(" and "),
        family.name(),
        if family == PolicyFamily::Flow { "diffusion" } else { "flow" }
    );
    Ok(())
}
