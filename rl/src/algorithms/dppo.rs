//! DPPO (Ren et al. 2024; irom-princeton/dppo `model/diffusion/diffusion_ppo.py`, facts in `docs/dppo.md`): PPO
//! over the Gaussian transitions of a diffusion policy's K finetuned denoising steps, each transition a sample of
//! its own. Its rollouts run the DDPM chain with the std floor (`rl.rollout.sampler = { ddpm = … }`) and each
//! sample keeps its chain x_K … x_0; θ_old's likelihoods of it are computed in the update's first pass over the
//! sample and kept for the later epochs. The steps of one micro-batch, in order:
//! 1. θ's elementwise log-likelihoods of the recorded transitions (one batched pass over the K transitions), the
//!    std floored at `log_prob_std_floor`; θ's and θ_old's both clamped to `log_prob_clamp`;
//! 2. each transition's log-likelihood the mean over the executed steps × env dims (DPPO averages, not sums);
//! 3. the advantages — normalised over the iteration's batch by the trainer — × γ_denoise^(K−1−i) for
//!    transition i (i = 0 the noisiest, K−1 the one that yields the action);
//! 4. the clip of transition i: c_i = base + (clip − base)(e^{rate·τ} − 1)/(e^{rate} − 1), τ = i/(K−1), rising
//!    from `clip_base` to `rl.ppo.clip_high`;
//! 5. PPO's clipped objective over all B·K transitions, and its ratio statistics (approx KL, clip fraction).
//!
//! Left as robofft does them, and said so: DPPO draws its minibatches over (sample, transition) pairs — here a
//! minibatch holds whole chains (`rl.ppo.minibatch_size` counts chunks, each K transitions; the preset's 750 is
//! DPPO's 7 500 transitions); its advantages are normalised per minibatch, here over the iteration. Its running
//! reward scale and its two critic warm-up iterations are the trainer's (`rl.critic.reward_scale_running`,
//! `rl.critic.warmup_iters`, on in the Robomimic presets), shared with every method that trains a critic.

use crate::algorithm::{stack_chunks, MicroBatch, Models, PolicyLoss, PolicyObjective, UpdateState};
use crate::config::{RlConfig, RolloutConfig, RolloutSampler};
use crate::flow_policy::{Conditioning, PolicyFamily};
use crate::ppo::clipped_objective_per_row;
use crate::rollout::{executed_mask, ChunkCall, SampleRecord, SampledChunks};
use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use rand::rngs::StdRng;

pub struct Dppo;

/// What a DPPO rollout sample keeps: its chain's last K + 1 states, x_K … x_0 (each [H·A]).
pub struct DppoSample {
    pub chain: Vec<Vec<f32>>,
}

impl DppoSample {
    /// The record of each sample of a rollout call's chain (K + 1 states [B, H, A]), in one device → host copy.
    pub fn records(chain: &[Tensor]) -> Result<Vec<SampleRecord>> {
        let b = chain.first().context("an empty chain")?.dim(0)?;
        let states = robofft_model::host::to_vec3(&Tensor::stack(chain, 0)?.reshape((chain.len(), b, ()))?)?;
        Ok((0..b).map(|i| SampleRecord::new(Self { chain: states.iter().map(|s| s[i].clone()).collect() })).collect())
    }
}

/// θ_old's per-transition log-likelihoods of each rollout sample ([K] each), once a pass has computed them: the
/// later epochs read them instead of running θ_old again (DPPO computes them once per iteration, too).
struct OldLogProbs(Vec<Option<Vec<f32>>>);

/// The clip of each of the K transitions (DPPO's exponential interpolation from `base` to `last`).
pub fn transition_clips(k: usize, base: f64, last: f64, rate: f64) -> Vec<f64> {
    if k == 1 {
        // DPPO divides by K − 1 here (a NaN for K = 1); the single transition is the last one.
        return vec![last];
    }
    (0..k).map(|i| base + (last - base) * ((rate * i as f64 / (k - 1) as f64).exp() - 1.0) / (rate.exp() - 1.0)).collect()
}

impl PolicyObjective for Dppo {
    fn check(&self, cfg: &RlConfig) -> Vec<String> {
        let mut bad = Vec::new();
        if !matches!(cfg.rollout.sampler, RolloutSampler::Ddpm { .. }) {
            bad.push(format!(
                "the dppo algorithm needs rl.rollout.sampler = {{ ddpm = {{ min_std = 0.1 }} }} (its likelihoods are of the DDPM chain), got \"{}\"",
                cfg.rollout.sampler.name()
            ));
        }
        bad
    }

    fn policy_family(&self, _cfg: &RlConfig) -> Option<PolicyFamily> {
        Some(PolicyFamily::Diffusion)
    }

    fn sample_chunks(&self, cfg: &RolloutConfig, call: &ChunkCall, rng: &mut StdRng) -> Result<SampledChunks> {
        let RolloutSampler::Ddpm { min_std } = cfg.sampler else { bail!("the dppo algorithm needs the ddpm rollout sampler") };
        let chain_of = call.policy.model.denoising_chain().context("the dppo algorithm needs a diffusion policy")?;
        let (actions, chain) = chain_of.sample_chain(call.cache, call.noise, min_std, rng)?;
        Ok(SampledChunks { records: DppoSample::records(&chain)?, actions })
    }

    fn begin_update(&self, _cfg: &RlConfig, samples: usize, _rng: &mut StdRng) -> Result<UpdateState> {
        Ok(Box::new(OldLogProbs(vec![None; samples])))
    }

    fn policy_loss(
        &self,
        cfg: &RlConfig,
        models: &Models,
        theta_cache: &Conditioning,
        mb: &MicroBatch,
        state: &mut UpdateState,
        _rng: &mut StdRng,
    ) -> Result<PolicyLoss> {
        let d = &cfg.dppo;
        let chain_of = models.theta.denoising_chain().context("the dppo algorithm needs a diffusion policy")?;
        let k = chain_of.finetuned_steps();
        let (b, h, a) = mb.actions.dims3()?;
        let dev = mb.actions.device();
        let kept: Vec<&DppoSample> = mb.records.iter().map(SampleRecord::get::<DppoSample>).collect::<Result<_>>()?;
        if let Some(s) = kept.iter().find(|s| s.chain.len() != k + 1) {
            bail!("dppo samples carry the chain's last K + 1 = {} states, got {}", k + 1, s.chain.len());
        }
        let chain: Vec<Tensor> = (0..=k).map(|j| stack_chunks(&kept, |s| &s.chain[j], h, a, dev)).collect::<candle_core::Result<_>>()?;
        // Mean over the executed steps × env dims of each transition's clamped elementwise log-likelihood: [B, K].
        let [lo, hi] = d.log_prob_clamp;
        let mask = executed_mask(h, a, cfg.rollout.replan_steps, mb.env_dims, dev)?;
        let count = (cfg.rollout.replan_steps.min(h) * mb.env_dims.min(a)) as f64;
        let per_transition = |x: Tensor| -> Result<Tensor> { Ok((x.clamp(lo, hi)?.broadcast_mul(&mask)?.flatten_from(2)?.sum(2)? / count)?) };
        let lp = per_transition(chain_of.chain_log_prob(theta_cache, &chain, d.log_prob_std_floor)?)?;
        let kept_old = state.downcast_mut::<OldLogProbs>().context("dppo's update state")?;
        let known: Option<Vec<f32>> = mb.samples.iter().map(|&i| kept_old.0[i].clone()).collect::<Option<Vec<Vec<f32>>>>().map(|v| v.concat());
        let old = match known {
            Some(v) => Tensor::from_vec(v, (b, k), dev)?,
            None => {
                let old = if models.theta_is_old {
                    lp.detach()
                } else {
                    let old_chain = models.old.denoising_chain().context("θ_old is no diffusion policy")?;
                    let cache = models.frozen_cache(models.old, theta_cache, &mb.obs)?;
                    per_transition(old_chain.chain_log_prob(&cache, &chain, d.log_prob_std_floor)?)?.detach()
                };
                for (&i, row) in mb.samples.iter().zip(robofft_model::host::to_vec2::<f32>(&old)?) {
                    kept_old.0[i] = Some(row);
                }
                old
            }
        };
        let log_ratio = (lp - old)?.flatten_all()?;
        let discount: Vec<f32> = (0..k).map(|i| d.denoising_discount.powi((k - 1 - i) as i32) as f32).collect();
        let adv = mb.advantages.unsqueeze(1)?.broadcast_mul(&Tensor::from_vec(discount, (1, k), dev)?)?.flatten_all()?;
        let clips: Vec<f64> = transition_clips(k, d.clip_base, cfg.ppo.clip_high, d.clip_rate);
        let row_clips: Vec<f64> = (0..b).flat_map(|_| clips.iter().copied()).collect();
        let (loss, stats) = clipped_objective_per_row(&log_ratio, &adv, &row_clips, cfg.ppo.beta_neg)?;
        Ok(PolicyLoss { loss, stats, extra: vec![] })
    }
}
