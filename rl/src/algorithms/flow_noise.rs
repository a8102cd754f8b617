//! π_RL Flow-Noise: PPO on the mean log-prob of the whole recorded chain under θ and its learned noise head
//! (all K steps in one batched suffix pass), minus an entropy bonus. Its rollout sampler is the Flow-Noise
//! chain (`pi_rl::flow_noise_rollout`, every step stochastic with the head's σ), and each sample keeps the
//! whole chain and its log-prob.

use crate::algorithm::{stack_chunks, MicroBatch, Models, PolicyLoss, PolicyObjective, UpdateState};
use crate::config::{RlConfig, RolloutConfig, RolloutSampler};
use crate::flow_policy::Conditioning;
use crate::metrics as key;
use crate::pi_rl::{flow_noise_log_prob, flow_noise_rollout, ChainSample};
use crate::ppo::{clipped_objective, ClipConfig};
use crate::rollout::{executed_mask, ChunkCall, SampleRecord, SampledChunks};
use anyhow::{bail, ensure, Context, Result};
use candle_core::Tensor;
use rand::rngs::StdRng;

pub struct FlowNoise;

/// What a Flow-Noise rollout sample keeps: its whole chain (K + 1 states, each [H·A]) and the rollout's
/// log-prob of it.
pub struct FlowNoiseSample {
    pub chain: Vec<Vec<f32>>,
    pub log_prob: f32,
}

impl FlowNoiseSample {
    /// The record of each sample of a Flow-Noise rollout call, in one device → host copy.
    pub fn records(s: &ChainSample) -> Result<Vec<SampleRecord>> {
        let per_step = s.host_rows(&(0..s.chain.len()).collect::<Vec<_>>())?;
        Ok(s.log_prob
            .iter()
            .enumerate()
            .map(|(i, &log_prob)| SampleRecord::new(Self { chain: per_step.iter().map(|st| st[i].clone()).collect(), log_prob }))
            .collect())
    }
}

/// A micro-batch's kept chains as K + 1 tensors [B, H, A], and the rollout's log-prob [B].
pub(crate) fn stack(mb: &MicroBatch, states: usize) -> Result<(Vec<Tensor>, Tensor)> {
    let (b, h, a) = mb.actions.dims3()?;
    let dev = mb.actions.device();
    let kept: Vec<&FlowNoiseSample> = mb.records.iter().map(SampleRecord::get::<FlowNoiseSample>).collect::<Result<_>>()?;
    if let Some(s) = kept.iter().find(|s| s.chain.len() != states) {
        bail!("flow_noise samples carry the whole chain ({states} states), got {}", s.chain.len());
    }
    let chain = (0..states).map(|j| stack_chunks(&kept, |s| &s.chain[j], h, a, dev)).collect::<candle_core::Result<_>>()?;
    Ok((chain, Tensor::from_vec(kept.iter().map(|s| s.log_prob).collect::<Vec<f32>>(), b, dev)?))
}

/// What a learned-noise objective (`algorithm`: flow_noise, reinflow) needs of the config: the learned-noise
/// chain as its rollout sampler (its log-prob is of that chain) and a σ range.
pub(crate) fn learned_noise_problems(cfg: &RlConfig, algorithm: &str) -> Vec<String> {
    let mut bad = Vec::new();
    if cfg.rollout.sampler != RolloutSampler::FlowNoise {
        bad.push(format!("the {algorithm} algorithm needs rl.rollout.sampler = \"flow_noise\" (its log-prob is of the learned-noise chain)"));
    }
    let [lo, hi] = cfg.pi_rl.noise_std_range;
    if !(lo > 0.0 && lo <= hi) {
        bad.push(format!("rl.pi_rl.noise_std_range must be [σ_min, σ_max] with 0 < σ_min ≤ σ_max, got [{lo}, {hi}]"));
    }
    bad
}

impl PolicyObjective for FlowNoise {
    fn policy_family(&self, _cfg: &RlConfig) -> Option<crate::flow_policy::PolicyFamily> {
        Some(crate::flow_policy::PolicyFamily::Flow)
    }

    fn check(&self, cfg: &RlConfig) -> Vec<String> {
        learned_noise_problems(cfg, "flow_noise")
    }

    fn needs_noise_head(&self) -> bool {
        true
    }

    fn sample_chunks(&self, cfg: &RolloutConfig, call: &ChunkCall, rng: &mut StdRng) -> Result<SampledChunks> {
        ensure!(cfg.sampler == RolloutSampler::FlowNoise, "the flow_noise algorithm needs the flow_noise rollout sampler");
        let head = call.policy.noise_head.context("the flow_noise sampler needs a noise head")?;
        let s = flow_noise_rollout(call.policy.model, head, call.cache, call.state, call.noise, cfg.denoise_steps, call.mask, rng)?;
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
        let head = models.noise_head.context("flow_noise trains a noise head, and none was built")?;
        let (chain, old_log_prob) = stack(mb, cfg.rollout.denoise_steps + 1)?;
        let (_, h, a) = mb.actions.dims3()?;
        let mask = executed_mask(h, a, cfg.rollout.replan_steps, mb.env_dims, mb.actions.device())?;
        let (lp, ent) = flow_noise_log_prob(models.theta, head, theta_cache, &mb.obs.state, &chain, &mask)?;
        let clip = ClipConfig::from(&cfg.ppo);
        let (pg, stats) = clipped_objective(&(lp - &old_log_prob)?, &mb.advantages, clip)?;
        let ent = ent.mean_all()?;
        let extra = vec![(key::ENTROPY.to_string(), robofft_model::host::scalar(&ent)?)];
        Ok(PolicyLoss { loss: (pg - (ent * cfg.pi_rl.entropy_bonus)?)?, stats, extra })
    }
}
