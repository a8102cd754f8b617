//! ReinFlow (Zhang et al. 2025; ReinFlow/ReinFlow `model/flow/ft_ppo/ppoflow.py`): PPO over the flow's Euler
//! chain made stochastic by a learned noise net. What makes it ReinFlow and not π_RL's Flow-Noise (`flow_noise.rs`):
//! - the noise net reads one vector per chunk — the policy's [time embedding, state] — and gives one σ per element
//!   of the chunk (`NoiseHead::reinflow`, hidden [128, 128], Tanh; σ in [σ_min, σ_max] by a tanh squash of log σ²);
//! - every intermediate mean and the final action are clamped to the normalised range ±1, each draw at ±3σ;
//! - the chain's log-prob (x₀'s N(0, I) term and all K transitions) is averaged over the K + 1 terms AND over the
//!   action elements, and both θ's and θ_old's are clamped to [−1, 1] before the ratio (`logprob_min/max`);
//! - the entropy bonus is the same average of the Gaussians' entropies (ent_coef), so only σ moves it.
//!
//! Its rollout sampler is `rl.rollout.sampler = "flow_noise"` (learned noise at every step), each sample keeping its
//! chain and log-prob. Left as robofft does them, and said so: advantages normalised over the iteration's batch
//! (ReinFlow: per minibatch), the critic's loss and clipping from `[rl.critic]`, one `lr_min_ratio` for both
//! learning-rate cycles (the preset's, `robomimic_reinflow`: its actor's 2e-5 floor exactly, its critic's 3e-4 as
//! 2.9e-4). ReinFlow's `learn_decay` σ_max schedule is `rl.pi_rl.max_std_decay` (the trainer sets each
//! iteration's range, `PiRlConfig::noise_std_range_at`).

use crate::algorithm::{MicroBatch, Models, PolicyLoss, PolicyObjective, UpdateState};
use crate::algorithms::flow_noise::{learned_noise_problems, stack, FlowNoiseSample};
use crate::config::{RlConfig, RolloutConfig, RolloutSampler};
use crate::flow_policy::Conditioning;
use crate::metrics as key;
use crate::pi_rl::{reinflow_log_prob, reinflow_rollout, ChainStd, NoiseHead};
use crate::ppo::{clipped_objective, ClipConfig};
use crate::rollout::{executed_mask, ChunkCall, SampledChunks};
use anyhow::{ensure, Context, Result};
use candle_core::Device;
use rand::rngs::StdRng;

pub struct ReinFlow;

/// ReinFlow's clamp of the normalised log-probs (`logprob_min`, `logprob_max`).
pub const LOG_PROB_CLAMP: f64 = 1.0;

impl PolicyObjective for ReinFlow {
    fn policy_family(&self, _cfg: &RlConfig) -> Option<crate::flow_policy::PolicyFamily> {
        Some(crate::flow_policy::PolicyFamily::Flow)
    }

    fn check(&self, cfg: &RlConfig) -> Vec<String> {
        learned_noise_problems(cfg, "reinflow")
    }

    fn needs_noise_head(&self) -> bool {
        true
    }

    fn build_noise_head(
        &self,
        width: usize,
        horizon: usize,
        action_dim: usize,
        cfg: &RlConfig,
        rng: &mut StdRng,
        device: &Device,
    ) -> Result<Option<NoiseHead>> {
        Ok(Some(NoiseHead::reinflow(width, horizon, action_dim, cfg.pi_rl.noise_std_range, rng, device)?))
    }

    fn sample_chunks(&self, cfg: &RolloutConfig, call: &ChunkCall, rng: &mut StdRng) -> Result<SampledChunks> {
        ensure!(cfg.sampler == RolloutSampler::FlowNoise, "the reinflow algorithm needs the flow_noise rollout sampler");
        let head = call.policy.noise_head.context("the reinflow sampler needs its noise net")?;
        let s = reinflow_rollout(call.policy.model, ChainStd::Learned(head), call.cache, call.state, call.noise, cfg.denoise_steps, call.mask, rng)?;
        Ok(SampledChunks { records: FlowNoiseSample::records(&s)?, actions: s.actions })
    }

    fn policy_loss(
        &self,
        cfg: &RlConfig,
        models: &Models,
        theta_cache: &Conditioning,
        mb: &MicroBatch,
        _state: &mut UpdateState,
        _rng: &mut StdRng,
    ) -> Result<PolicyLoss> {
        let head = models.noise_head.context("reinflow trains a noise net, and none was built")?;
        let (chain, old_log_prob) = stack(mb, cfg.rollout.denoise_steps + 1)?;
        let (_, h, a) = mb.actions.dims3()?;
        let mask = executed_mask(h, a, cfg.rollout.replan_steps, mb.env_dims, mb.actions.device())?;
        let (lp, ent) = reinflow_log_prob(models.theta, head, theta_cache, &mb.obs.state, &chain, &mask)?;
        let (lp, old) = (lp.clamp(-LOG_PROB_CLAMP, LOG_PROB_CLAMP)?, old_log_prob.clamp(-LOG_PROB_CLAMP, LOG_PROB_CLAMP)?);
        let (pg, stats) = clipped_objective(&(lp - &old)?, &mb.advantages, ClipConfig::from(&cfg.ppo))?;
        let ent = ent.mean_all()?;
        let extra = vec![(key::ENTROPY.to_string(), robofft_model::host::scalar(&ent)?)];
        Ok(PolicyLoss { loss: (pg - (ent * cfg.pi_rl.entropy_bonus)?)?, stats, extra })
    }
}
