//! π_RL Flow-SDE: PPO on the exact log-prob of the one stochastic step k* of each rollout chain,
//! recomputed under θ (one expert pass per sample), against the rollout's log-prob.

use crate::algorithm::{MicroBatch, Models, PolicyLoss, PolicyObjective, UpdateState};
use crate::config::{RlConfig, RolloutSampler};
use crate::flow_policy::Conditioning;
use crate::pi_rl::flow_sde_log_prob;
use crate::ppo::{clipped_objective, ClipConfig};
use crate::rollout::executed_mask;
use anyhow::{bail, Result};
use rand::rngs::StdRng;

pub struct FlowSde;

impl PolicyObjective for FlowSde {
    fn check(&self, cfg: &RlConfig) -> Vec<String> {
        match cfg.rollout.sampler {
            RolloutSampler::FlowSde { .. } => vec![],
            _ => vec!["the flow_sde algorithm needs rl.rollout.sampler = flow_sde (its log-prob is of that chain)".into()],
        }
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
        let RolloutSampler::FlowSde { noise_level } = cfg.rollout.sampler else { bail!("flow_sde needs the flow_sde rollout sampler") };
        let [x_k, x_next] = mb.chain.as_slice() else { bail!("flow_sde samples carry [x_k*, x_k*+1], got {} chain states", mb.chain.len()) };
        let (_, h, a) = mb.actions.dims3()?;
        let mask = executed_mask(h, a, cfg.rollout.replan_steps, mb.env_dims, mb.actions.device())?;
        let lp = flow_sde_log_prob(models.theta, theta_cache, &mb.obs.state, x_k, x_next, &mb.sde_steps, cfg.rollout.denoise_steps, noise_level, &mask)?;
        let clip = ClipConfig::from(&cfg.ppo);
        let (loss, stats) = clipped_objective(&(lp - &mb.old_log_prob)?, &mb.advantages, clip)?;
        Ok(PolicyLoss { loss, stats, extra: vec![] })
    }
}
