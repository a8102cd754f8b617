//! RoboFFT (and FPO, the same objective with α = 1, no KL and ODE rollouts): PPO's clipped objective on the
//! forward-process surrogate ratio ρ = exp(α·(L_old − L_θ)), plus β·KL(π_θ‖π_ref) from the same draws.
//! The steps of one micro-batch, in order:
//! 1. draw N_mc pairs (t_i, ε_i) per chunk, shared by θ, θ_old and θ_ref;
//! 2. L_θ with graph; L_old without (θ's own, detached, before the first optimiser step of the iteration);
//! 3. s = surrogate_log_ratio(L_old, L_θ), the clipped objective on s and Â;
//! 4. with β > 0, L_ref and the KL term.

use crate::algorithm::{MicroBatch, Models, PolicyLoss, PolicyObjective};
use crate::config::RlConfig;
use crate::metrics as key;
use crate::ppo::{clipped_objective, ClipConfig};
use crate::surrogate::{element_weights, kl_to_reference, surrogate_log_ratio, surrogate_loss, McDraws};
use anyhow::Result;
use candle_core::Tensor;
use rand::rngs::StdRng;
use robofft_model::PrefixCache;

pub struct SurrogatePpo;

/// The per-element weights of L: executed steps × env dims, or the whole padded chunk.
pub(crate) fn loss_weights(cfg: &RlConfig, mb: &MicroBatch) -> Result<Tensor> {
    let (_, h, a) = mb.actions.dims3()?;
    let (steps, dims) = if cfg.surrogate.loss_on_executed_only { (cfg.rollout.replan_steps, mb.env_dims) } else { (h, a) };
    element_weights(h, a, steps, dims, mb.actions.device())
}

/// N_mc draws for the micro-batch.
pub(crate) fn draws(cfg: &RlConfig, mb: &MicroBatch, rng: &mut StdRng) -> Result<McDraws> {
    let (b, h, a) = mb.actions.dims3()?;
    McDraws::sample(rng, b, cfg.surrogate.n_mc, h, a, cfg.surrogate.t_sampling, mb.actions.device())
}

impl PolicyObjective for SurrogatePpo {
    fn check(&self, cfg: &RlConfig) -> Vec<String> {
        let mut bad = Vec::new();
        if cfg.surrogate.n_mc == 0 {
            bad.push(format!("rl.surrogate.n_mc = {} is out of range (≥ 1)", cfg.surrogate.n_mc));
        }
        if matches!(cfg.rollout.sampler, crate::config::RolloutSampler::FlowNoise) {
            bad.push("rl.rollout.sampler = \"flow_noise\" goes with the flow_noise algorithm only".into());
        }
        bad
    }

    fn policy_loss(&self, cfg: &RlConfig, models: &Models, theta_cache: &PrefixCache, mb: &MicroBatch, rng: &mut StdRng) -> Result<PolicyLoss> {
        let sc = &cfg.surrogate;
        let state = &mb.obs.state;
        let draws = draws(cfg, mb, rng)?;
        let w = loss_weights(cfg, mb)?;
        let l_theta = surrogate_loss(models.theta, theta_cache, state, &mb.actions, &draws, &w)?;
        let l_old = if models.theta_is_old {
            l_theta.detach()
        } else {
            surrogate_loss(models.old, &models.frozen_cache(models.old, theta_cache, &mb.obs)?, state, &mb.actions, &draws, &w)?
        };
        let s = surrogate_log_ratio(&l_old, &l_theta, sc.alpha_ratio, sc.log_ratio_clamp)?;
        let clip = ClipConfig { clip_low: cfg.ppo.clip_low, clip_high: cfg.ppo.clip_high, beta_neg: cfg.ppo.beta_neg };
        let (mut loss, stats) = clipped_objective(&s, &mb.advantages, clip)?;
        let mut extra = vec![(key::SURROGATE_LOSS.to_string(), robofft_model::host::scalar(&l_theta.mean_all()?)?)];
        if sc.kl_beta > 0.0 {
            let ref_cache = models.frozen_cache(models.reference, theta_cache, &mb.obs)?;
            let l_ref = surrogate_loss(models.reference, &ref_cache, state, &mb.actions, &draws, &w)?;
            let kl = kl_to_reference(&l_theta, &l_ref, sc.alpha_ratio, sc.kl_estimator)?.mean_all()?;
            extra.push((key::KL_REF.into(), robofft_model::host::scalar(&kl)?));
            loss = (loss + (kl * sc.kl_beta)?)?;
        }
        Ok(PolicyLoss { loss, stats, extra })
    }
}
