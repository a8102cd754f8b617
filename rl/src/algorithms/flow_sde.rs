//! π_RL Flow-SDE: PPO on the exact log-prob of the one stochastic step k* of each rollout chain,
//! recomputed under θ (one expert pass per sample), against the rollout's log-prob. Its rollout sampler is
//! the Flow-SDE chain (`pi_rl::flow_sde_rollout`), and each sample keeps x_k*, x_k*+1, k* and that log-prob.

use crate::algorithm::{stack_chunks, MicroBatch, Models, PolicyLoss, PolicyObjective, UpdateState};
use crate::config::{RlConfig, RolloutConfig, RolloutSampler};
use crate::flow_policy::Conditioning;
use crate::pi_rl::{flow_sde_log_prob, flow_sde_rollout, ChainSample};
use crate::ppo::{clipped_objective, ClipConfig};
use crate::rollout::{executed_mask, ChunkCall, SampleRecord, SampledChunks};
use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use rand::rngs::StdRng;

pub struct FlowSde;

/// What a Flow-SDE rollout sample keeps: the chain states around its stochastic step, each [H·A], the step
/// k*, and the rollout's log-prob of x_k*+1 given x_k*.
pub struct FlowSdeSample {
    pub x_k: Vec<f32>,
    pub x_next: Vec<f32>,
    pub step: usize,
    pub log_prob: f32,
}

impl FlowSdeSample {
    /// The record of each sample of a Flow-SDE rollout call, in one device → host copy.
    pub fn records(s: &ChainSample) -> Result<Vec<SampleRecord>> {
        let k = s.sde_step.context("a Flow-SDE chain has its stochastic step")?;
        let mut pair = s.host_rows(&[k, k + 1])?.into_iter();
        let (xk, xn) = (pair.next().unwrap_or_default(), pair.next().unwrap_or_default());
        Ok(xk.into_iter().zip(xn).zip(&s.log_prob).map(|((x_k, x_next), &log_prob)| SampleRecord::new(Self { x_k, x_next, step: k, log_prob })).collect())
    }
}

/// A micro-batch's kept Flow-SDE samples as tensors: x_k*, x_k*+1 [B, H, A], k* per sample, the log-prob [B].
struct Stacked {
    x_k: Tensor,
    x_next: Tensor,
    steps: Vec<usize>,
    old_log_prob: Tensor,
}

fn stack(mb: &MicroBatch) -> Result<Stacked> {
    let (b, h, a) = mb.actions.dims3()?;
    let dev = mb.actions.device();
    let kept: Vec<&FlowSdeSample> = mb.records.iter().map(SampleRecord::get::<FlowSdeSample>).collect::<Result<_>>()?;
    Ok(Stacked {
        x_k: stack_chunks(&kept, |s| &s.x_k, h, a, dev)?,
        x_next: stack_chunks(&kept, |s| &s.x_next, h, a, dev)?,
        steps: kept.iter().map(|s| s.step).collect(),
        old_log_prob: Tensor::from_vec(kept.iter().map(|s| s.log_prob).collect::<Vec<f32>>(), b, dev)?,
    })
}

impl PolicyObjective for FlowSde {
    fn policy_family(&self, _cfg: &RlConfig) -> Option<crate::flow_policy::PolicyFamily> {
        Some(crate::flow_policy::PolicyFamily::Flow)
    }

    fn check(&self, cfg: &RlConfig) -> Vec<String> {
        match cfg.rollout.sampler {
            RolloutSampler::FlowSde { .. } => vec![],
            _ => vec!["the flow_sde algorithm needs rl.rollout.sampler = flow_sde (its log-prob is of that chain)".into()],
        }
    }

    fn sample_chunks(&self, cfg: &RolloutConfig, call: &ChunkCall, rng: &mut StdRng) -> Result<SampledChunks> {
        let RolloutSampler::FlowSde { noise_level } = cfg.sampler else { bail!("flow_sde needs the flow_sde rollout sampler") };
        let s = flow_sde_rollout(call.policy.model, call.cache, call.state, call.noise, cfg.denoise_steps, noise_level, call.mask, rng)?;
        Ok(SampledChunks { records: FlowSdeSample::records(&s)?, actions: s.actions })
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
        let kept = stack(mb)?;
        let (_, h, a) = mb.actions.dims3()?;
        let mask = executed_mask(h, a, cfg.rollout.replan_steps, mb.env_dims, mb.actions.device())?;
        let lp =
            flow_sde_log_prob(models.theta, theta_cache, &mb.obs.state, &kept.x_k, &kept.x_next, &kept.steps, cfg.rollout.denoise_steps, noise_level, &mask)?;
        let clip = ClipConfig::from(&cfg.ppo);
        let (loss, stats) = clipped_objective(&(lp - &kept.old_log_prob)?, &mb.advantages, clip)?;
        Ok(PolicyLoss { loss, stats, extra: vec![] })
    }
}
