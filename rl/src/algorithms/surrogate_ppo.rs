//! RoboFFT (and FPO, the same objective with α = 1, no KL and ODE rollouts): PPO's clipped objective on the
//! forward-process surrogate ratio ρ = exp(α·(L_old − L_θ)), plus β·KL(π_θ‖π_ref) from the same draws.
//! Its rollouts take the plain samplers (`PolicyObjective::sample_chunks`' default: ODE, SDE, or the Flow-SDE
//! chain as exploration) and keep nothing per sample: the loss needs only a⁰ (DRWR's likewise).
//! The steps of one micro-batch, in order:
//! 1. the N_mc pairs (t_i, ε_i) of each chunk, shared by θ, θ_old and θ_ref: by default fixed for the
//!    iteration (each chunk's from its own seed, kept in this objective's `FixedDraws`), or drawn afresh each
//!    epoch (`rl.surrogate.redraw`);
//! 2. L_θ with graph;
//! 3. L_old and L_ref without: taken from an earlier epoch when the draws are fixed and it computed them
//!    (kept on the host in `FixedDraws`, so the later epochs pay only θ's pass);
//!    otherwise L_old is θ's own, detached, before the first optimiser step of the iteration, else θ_old's
//!    pass, and L_ref the reference's pass (with β > 0);
//! 4. s = surrogate_log_ratio(L_old, L_θ), the clipped objective on s and Â;
//! 5. with β > 0, the KL term from L_θ and L_ref;
//! 6. with λ_anchor > 0 (RoboFFT-D's best-evaluation anchor), λ_anchor·L_θ on chunks the frozen anchor samples for
//!    the micro-batch's observations (its evaluation sampler, fresh draws): score matching toward the best policy
//!    evaluated so far.

use crate::algorithm::{MicroBatch, Models, PolicyLoss, PolicyObjective, UpdateState};
use crate::config::{Redraw, RlConfig};
use crate::flow_policy::Conditioning;
use crate::metrics as key;
use crate::ppo::{clipped_objective, ClipConfig};
use crate::surrogate::{element_weights, kl_to_reference, surrogate_log_ratio, surrogate_loss, FrozenLosses, McDraws};
use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::rngs::StdRng;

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

/// The Monte-Carlo draws fixed for an iteration (`rl.surrogate.redraw = "per_iteration"`): one seed per
/// rollout sample, and its L_old / L_ref once the first epoch has computed them on those draws.
pub(crate) struct FixedDraws {
    base: u64,
    frozen: Vec<Option<(f32, Option<f32>)>>,
}

impl FixedDraws {
    fn seed(&self, k: usize) -> u64 {
        self.base ^ (k as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
    }

    /// The micro-batch's kept frozen losses, when every one of its chunks has them.
    fn known(&self, mb: &MicroBatch, dev: &Device) -> Result<Option<FrozenLosses>> {
        let known: Option<Vec<(f32, Option<f32>)>> = mb.samples.iter().map(|&k| self.frozen[k]).collect();
        known.map(|k| frozen_losses(&k, dev)).transpose()
    }

    /// Keeps a micro-batch's frozen losses on the host, in one device → host copy.
    fn keep(&mut self, mb: &MicroBatch, f: &FrozenLosses) -> Result<()> {
        let n = f.l_old.dim(0)?;
        let values: Vec<(f32, Option<f32>)> = match &f.l_ref {
            None => robofft_model::host::to_vec1::<f32>(&f.l_old)?.into_iter().map(|o| (o, None)).collect(),
            Some(r) => {
                let both = robofft_model::host::to_vec1::<f32>(&Tensor::cat(&[&f.l_old, r], 0)?)?;
                (0..n).map(|i| (both[i], Some(both[n + i]))).collect()
            }
        };
        for (&k, v) in mb.samples.iter().zip(values) {
            self.frozen[k] = Some(v);
        }
        Ok(())
    }
}

/// Kept per-sample losses → the tensors of a micro-batch.
fn frozen_losses(known: &[(f32, Option<f32>)], dev: &Device) -> Result<FrozenLosses> {
    let n = known.len();
    let l_old = Tensor::from_vec(known.iter().map(|k| k.0).collect::<Vec<f32>>(), n, dev)?;
    let l_ref = match known.iter().map(|k| k.1).collect::<Option<Vec<f32>>>() {
        Some(r) => Some(Tensor::from_vec(r, n, dev)?),
        None => None,
    };
    Ok(FrozenLosses { l_old, l_ref })
}

/// N_mc draws for the micro-batch: from its chunks' seeds when they are fixed for the iteration, else from
/// `rng`. `salt` ≠ 0 gives the independent draw of the frozen side.
pub(crate) fn draws(cfg: &RlConfig, mb: &MicroBatch, fixed: Option<&FixedDraws>, salt: u64, rng: &mut StdRng) -> Result<McDraws> {
    let (b, h, a) = mb.actions.dims3()?;
    let sc = &cfg.surrogate;
    match fixed {
        Some(f) => {
            let seeds: Vec<u64> = mb.samples.iter().map(|&k| f.seed(k) ^ salt).collect();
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

    fn begin_update(&self, cfg: &RlConfig, samples: usize, rng: &mut StdRng) -> Result<UpdateState> {
        Ok(if cfg.surrogate.redraw == Redraw::PerIteration {
            Box::new(FixedDraws { base: rand::RngCore::next_u64(rng), frozen: vec![None; samples] })
        } else {
            Box::new(())
        })
    }

    fn policy_loss(
        &self,
        cfg: &RlConfig,
        models: &Models,
        theta_cache: &Conditioning,
        mb: &MicroBatch,
        state: &mut UpdateState,
        rng: &mut StdRng,
    ) -> Result<PolicyLoss> {
        let sc = &cfg.surrogate;
        let state_in = &mb.obs.state;
        let fixed = state.downcast_mut::<FixedDraws>();
        let known = match &fixed {
            Some(f) => Some(f.known(mb, mb.actions.device())?),
            None => None,
        };
        let reused = known.as_ref().map(Option::is_some);
        let draws = draws(cfg, mb, fixed.as_deref(), 0, rng)?;
        let w = loss_weights(cfg, mb)?;
        let l_theta = surrogate_loss(models.theta, theta_cache, state_in, &mb.actions, &draws, &w)?;
        let frozen = match known.flatten() {
            Some(f) => f,
            None => {
                // The frozen side's draws: θ's own, or an independent set (fixed per iteration too when θ's are).
                let other;
                let frozen_draws = if sc.shared_draws {
                    &draws
                } else {
                    other = self::draws(cfg, mb, fixed.as_deref(), INDEPENDENT_SALT, rng)?;
                    &other
                };
                let l_old = if models.theta_is_old && sc.shared_draws {
                    l_theta.detach()
                } else {
                    surrogate_loss(models.old, &models.frozen_cache(models.old, theta_cache, &mb.obs)?, state_in, &mb.actions, frozen_draws, &w)?
                };
                let l_ref = if sc.kl_beta > 0.0 {
                    let ref_cache = models.frozen_cache(models.reference, theta_cache, &mb.obs)?;
                    Some(surrogate_loss(models.reference, &ref_cache, state_in, &mb.actions, frozen_draws, &w)?)
                } else {
                    None
                };
                let f = FrozenLosses { l_old, l_ref };
                if let Some(fd) = fixed {
                    fd.keep(mb, &f)?;
                }
                f
            }
        };
        let s = surrogate_log_ratio(&frozen.l_old, &l_theta, sc.alpha_ratio, sc.log_ratio_clamp)?;
        let clip = ClipConfig::from(&cfg.ppo);
        let (mut loss, stats) = clipped_objective(&s, &mb.advantages, clip)?;
        let mut extra = vec![(key::SURROGATE_LOSS.to_string(), robofft_model::host::scalar(&l_theta.mean_all()?)?)];
        if sc.kl_beta > 0.0 {
            let l_ref = frozen.l_ref.as_ref().ok_or_else(|| anyhow::anyhow!("the KL term needs L_ref, and the frozen losses carry none"))?;
            let kl = kl_to_reference(&l_theta, l_ref, sc.alpha_ratio, sc.kl_estimator)?.mean_all()?;
            extra.push((key::KL_REF.into(), robofft_model::host::scalar(&kl)?));
            loss = (loss + (kl * sc.kl_beta)?)?;
        }
        if let Some(r) = reused {
            extra.push((key::FROZEN_REUSED.into(), if r { 1.0 } else { 0.0 }));
        }
        if sc.anchor_weight > 0.0 {
            let anchor = models.anchor.ok_or_else(|| anyhow::anyhow!("rl.surrogate.anchor_weight > 0 needs the anchor policy, and none was built"))?;
            let anchor_cache = models.frozen_cache(anchor, theta_cache, &mb.obs)?;
            let (b, h, a) = mb.actions.dims3()?;
            let noise = robofft_model::flow::gaussian(rng, &[b, h, a], mb.actions.device())?;
            let sampler = robofft_model::flow::Sampler::Ode { steps: cfg.rollout.denoise_steps };
            let anchor_actions = anchor.sample(&anchor_cache, state_in, &noise, sampler, rng)?.detach();
            let anchor_draws = McDraws::sample(rng, b, sc.n_mc, h, a, sc.t_sampling, mb.actions.device())?;
            let l_anchor = surrogate_loss(models.theta, theta_cache, state_in, &anchor_actions, &anchor_draws, &w)?.mean_all()?;
            extra.push((key::ANCHOR_LOSS.into(), robofft_model::host::scalar(&l_anchor)?));
            loss = (loss + (l_anchor * sc.anchor_weight)?)?;
        }
        Ok(PolicyLoss { loss, stats, extra })
    }
}
