//! RoboFFT (and FPO, the same objective with α = 1, no KL and ODE rollouts): PPO's clipped objective on the
//! forward-process surrogate ratio ρ = exp(α·(L_old − L_θ)), plus β·KL(π_θ‖π_ref) from the same draws.
//! The steps of one micro-batch, in order:
//! 1. the N_mc pairs (t_i, ε_i) of each chunk, shared by θ, θ_old and θ_ref: by default fixed for the
//!    iteration (each chunk's from its own seed), or drawn afresh each epoch (`rl.surrogate.redraw`);
//! 2. L_θ with graph;
//! 3. L_old and L_ref without: taken from an earlier epoch when the draws are fixed and it computed them;
//!    otherwise L_old is θ's own, detached, before the first optimiser step of the iteration, else θ_old's
//!    pass, and L_ref the reference's pass (with β > 0);
//! 4. s = surrogate_log_ratio(L_old, L_θ), the clipped objective on s and Â;
//! 5. with β > 0, the KL term from L_θ and L_ref.

use crate::algorithm::{MicroBatch, Models, PolicyLoss, PolicyObjective};
use crate::config::{Redraw, RlConfig};
use crate::metrics as key;
use crate::ppo::{clipped_objective, ClipConfig};
use crate::surrogate::{element_weights, kl_to_reference, surrogate_log_ratio, surrogate_loss, FrozenLosses, McDraws};
use anyhow::Result;
use candle_core::Tensor;
use rand::rngs::StdRng;
use robofft_model::PrefixCache;

pub struct SurrogatePpo;

/// Salt of the draw seeds of θ_old's and θ_ref's side when they do not share θ's draws.
const INDEPENDENT_SALT: u64 = 0x6f6c_645f_6472_6177;

/// The per-element weights of L: executed steps × env dims, or the whole padded chunk; averaged over the
/// counted dims (per-dimension normalisation) or summed over them.
pub(crate) fn loss_weights(cfg: &RlConfig, mb: &MicroBatch) -> Result<Tensor> {
    let (_, h, a) = mb.actions.dims3()?;
    let (steps, dims) = if cfg.surrogate.loss_on_executed_only { (cfg.rollout.replan_steps, mb.env_dims) } else { (h, a) };
    let w = element_weights(h, a, steps, dims, mb.actions.device())?;
    Ok(if cfg.surrogate.per_dim_norm { w } else { (w * dims as f64)? })
}

/// N_mc draws for the micro-batch: from its chunks' seeds when they are fixed for the iteration, else from
/// `rng`. `salt` ≠ 0 gives the independent draw of the frozen side.
pub(crate) fn draws(cfg: &RlConfig, mb: &MicroBatch, salt: u64, rng: &mut StdRng) -> Result<McDraws> {
    let (b, h, a) = mb.actions.dims3()?;
    let sc = &cfg.surrogate;
    match &mb.draw_seeds {
        Some(seeds) => {
            let seeds: Vec<u64> = seeds.iter().map(|s| s ^ salt).collect();
            McDraws::from_seeds(&seeds, sc.n_mc, h, a, sc.t_sampling, mb.actions.device())
        }
        None => McDraws::sample(rng, b, sc.n_mc, h, a, sc.t_sampling, mb.actions.device()),
    }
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

    fn draws_per_iteration(&self, cfg: &RlConfig) -> bool {
        cfg.surrogate.redraw == Redraw::PerIteration
    }

    fn policy_loss(&self, cfg: &RlConfig, models: &Models, theta_cache: &PrefixCache, mb: &MicroBatch, rng: &mut StdRng) -> Result<PolicyLoss> {
        let sc = &cfg.surrogate;
        let state = &mb.obs.state;
        let draws = draws(cfg, mb, 0, rng)?;
        let w = loss_weights(cfg, mb)?;
        let l_theta = surrogate_loss(models.theta, theta_cache, state, &mb.actions, &draws, &w)?;
        let (frozen, computed) = match &mb.frozen {
            Some(f) => (f.clone(), false),
            None => {
                // The frozen side's draws: θ's own, or an independent set (fixed per iteration too when θ's are).
                let other;
                let frozen_draws = if sc.shared_draws {
                    &draws
                } else {
                    other = self::draws(cfg, mb, INDEPENDENT_SALT, rng)?;
                    &other
                };
                let l_old = if models.theta_is_old && sc.shared_draws {
                    l_theta.detach()
                } else {
                    surrogate_loss(models.old, &models.frozen_cache(models.old, theta_cache, &mb.obs)?, state, &mb.actions, frozen_draws, &w)?
                };
                let l_ref = if sc.kl_beta > 0.0 {
                    let ref_cache = models.frozen_cache(models.reference, theta_cache, &mb.obs)?;
                    Some(surrogate_loss(models.reference, &ref_cache, state, &mb.actions, frozen_draws, &w)?)
                } else {
                    None
                };
                (FrozenLosses { l_old, l_ref }, true)
            }
        };
        let s = surrogate_log_ratio(&frozen.l_old, &l_theta, sc.alpha_ratio, sc.log_ratio_clamp)?;
        let clip = ClipConfig { clip_low: cfg.ppo.clip_low, clip_high: cfg.ppo.clip_high, beta_neg: cfg.ppo.beta_neg };
        let (mut loss, stats) = clipped_objective(&s, &mb.advantages, clip)?;
        let mut extra = vec![(key::SURROGATE_LOSS.to_string(), robofft_model::host::scalar(&l_theta.mean_all()?)?)];
        if sc.kl_beta > 0.0 {
            let l_ref = frozen.l_ref.as_ref().ok_or_else(|| anyhow::anyhow!("the KL term needs L_ref, and the frozen losses carry none"))?;
            let kl = kl_to_reference(&l_theta, l_ref, sc.alpha_ratio, sc.kl_estimator)?.mean_all()?;
            extra.push((key::KL_REF.into(), robofft_model::host::scalar(&kl)?));
            loss = (loss + (kl * sc.kl_beta)?)?;
        }
        Ok(PolicyLoss { loss, stats, extra, frozen: computed.then_some(frozen) })
    }
}
