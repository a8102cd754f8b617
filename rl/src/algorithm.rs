//! The seam between the shared RL loop and the algorithms: each algorithm is one `PolicyObjective` (in
//! `algorithms/`), which says what it needs from the rollout (its sampler), which extra heads it trains, and
//! its policy loss with ratio statistics for one micro-batch. The trainer, the config check and
//! `robofft bench rl` all go through it, so a benchmark times exactly the loss the trainer optimises.

use crate::algorithms::{drwr::Drwr, flow_noise::FlowNoise, flow_sde::FlowSde, surrogate_ppo::SurrogatePpo};
use crate::config::{Algorithm, RlConfig};
use crate::flow_policy::{Conditioning, FlowPolicy};
use crate::inputs::ModelInput;
use crate::pi_rl::NoiseHead;
use crate::ppo::RatioStats;
use crate::rollout::ChunkSample;
use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::rngs::StdRng;
use robofft_model::Observation;

/// One micro-batch of rollout samples as tensors, in model space.
pub struct MicroBatch {
    pub obs: Observation,
    /// a⁰ [B, H, A].
    pub actions: Tensor,
    /// Normalised advantages [B].
    pub advantages: Tensor,
    /// The rollout's log-prob [B] (π_RL; zeros otherwise).
    pub old_log_prob: Tensor,
    /// The recorded chain states, each [B, H, A] (Flow-SDE: x_k*, x_k*+1; Flow-Noise: all K + 1).
    pub chain: Vec<Tensor>,
    /// Flow-SDE: the stochastic step of each sample.
    pub sde_steps: Vec<usize>,
    /// Action width of the environment (the first dims of the padded action).
    pub env_dims: usize,
    /// Each chunk's index in the iteration's rollout (what an objective's per-sample state is keyed by).
    pub samples: Vec<usize>,
}

/// One scalar per sample → [B].
fn per_sample(batch: &[&ChunkSample], f: impl Fn(&ChunkSample) -> f32, dev: &Device) -> candle_core::Result<Tensor> {
    Tensor::from_vec(batch.iter().map(|s| f(s)).collect::<Vec<f32>>(), batch.len(), dev)
}

/// One [H·A] chunk per sample → [B, H, A].
fn per_sample_chunk(batch: &[&ChunkSample], f: impl Fn(&ChunkSample) -> &[f32], h: usize, a: usize, dev: &Device) -> candle_core::Result<Tensor> {
    Tensor::from_vec(batch.iter().flat_map(|s| f(s).to_vec()).collect::<Vec<f32>>(), (batch.len(), h, a), dev)
}

impl MicroBatch {
    /// The samples' model inputs are the rollout's, stacked: nothing is pre-processed again.
    /// `batch[j]` is sample `indices[j]` of the rollout.
    pub fn from_samples(batch: &[&ChunkSample], indices: &[usize], horizon: usize, action_dim: usize, env_dims: usize, dev: &Device) -> Result<Self> {
        let (h, a) = (horizon, action_dim);
        let inputs: Vec<&ModelInput> = batch.iter().map(|s| &s.input).collect();
        let chain_len = batch.first().map_or(0, |s| s.chain.len());
        Ok(Self {
            obs: ModelInput::stack(&inputs, dev)?,
            actions: per_sample_chunk(batch, |s| &s.actions, h, a, dev)?,
            advantages: per_sample(batch, |s| s.advantage, dev)?,
            old_log_prob: per_sample(batch, |s| s.old_log_prob, dev)?,
            chain: (0..chain_len).map(|j| per_sample_chunk(batch, |s| &s.chain[j], h, a, dev)).collect::<candle_core::Result<_>>()?,
            sde_steps: batch.iter().map(|s| s.sde_step).collect(),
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
    /// Whether the algorithm trains a learned noise head beside the policy.
    fn needs_noise_head(&self) -> bool {
        false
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
    /// Every problem with the values, each naming its key, the value and the valid range: the settings' own
    /// ranges, what the configured objective needs of them, and LoRA's in its scope. Here rather than in
    /// `config.rs`, so that the dependency runs one way (the objectives read the configuration; the
    /// configuration knows no objective).
    pub fn validate(&self) -> Result<(), String> {
        let (mut bad, lora) = self.setting_problems();
        bad.extend(objective(self.algorithm).check(self));
        bad.extend(lora);
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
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
    }
}
