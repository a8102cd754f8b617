//! π_RL Flow-Noise: PPO on the mean log-prob of the whole recorded chain under θ and its learned noise head
//! (all K steps in one batched suffix pass), minus an entropy bonus.

use crate::algorithm::{MicroBatch, Models, PolicyLoss, PolicyObjective, UpdateState};
use crate::config::{RlConfig, RolloutSampler};
use crate::flow_policy::Conditioning;
use crate::metrics as key;
use crate::pi_rl::flow_noise_log_prob;
use crate::ppo::{clipped_objective, ClipConfig};
use crate::rollout::executed_mask;
use anyhow::{ensure, Context, Result};
use rand::rngs::StdRng;

pub struct FlowNoise;

impl PolicyObjective for FlowNoise {
    fn check(&self, cfg: &RlConfig) -> Vec<String> {
        let mut bad = Vec::new();
        if cfg.rollout.sampler != RolloutSampler::FlowNoise {
            bad.push("the flow_noise algorithm needs rl.rollout.sampler = \"flow_noise\" (its log-prob is of that chain)".into());
        }
        let [lo, hi] = cfg.pi_rl.noise_std_range;
        if !(lo > 0.0 && lo <= hi) {
            bad.push(format!("rl.pi_rl.noise_std_range must be [σ_min, σ_max] with 0 < σ_min ≤ σ_max, got [{lo}, {hi}]"));
        }
        bad
    }

    fn needs_noise_head(&self) -> bool {
        true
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
        let head = models.noise_head.context("flow_noise trains a noise head, and none was built")?;
        ensure!(
            mb.chain.len() == cfg.rollout.denoise_steps + 1,
            "flow_noise samples carry the whole chain ({} states), got {}",
            cfg.rollout.denoise_steps + 1,
            mb.chain.len()
        );
        let (_, h, a) = mb.actions.dims3()?;
        let mask = executed_mask(h, a, cfg.rollout.replan_steps, mb.env_dims, mb.actions.device())?;
        let (lp, ent) = flow_noise_log_prob(models.theta, head, theta_cache, &mb.obs.state, &mb.chain, &mask)?;
        let clip = ClipConfig::from(&cfg.ppo);
        let (pg, stats) = clipped_objective(&(lp - &mb.old_log_prob)?, &mb.advantages, clip)?;
        let ent = ent.mean_all()?;
        let extra = vec![(key::ENTROPY.to_string(), robofft_model::host::scalar(&ent)?)];
        Ok(PolicyLoss { loss: (pg - (ent * cfg.pi_rl.entropy_bonus)?)?, stats, extra })
    }
}
