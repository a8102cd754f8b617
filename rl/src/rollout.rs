//! Data collection: every environment runs its episodes to the end, one policy call per executed chunk.
//! Each call records the observation's model inputs (pre-processed once, for every epoch of the update), the
//! sampled chunk a⁰ (model space), the critic's value, and whatever the configured objective keeps of the
//! sample (its `SampleRecord`: the π_RL baselines' chain states and log-prob). How a chunk is sampled is the
//! objective's (`PolicyObjective::sample_chunks`); `plain_chunks` here is the sampler of the objectives that
//! keep nothing.

use crate::algorithm::PolicyObjective;
use crate::config::{RolloutConfig, RolloutSampler, SdeForm};
use crate::critic::ValueHead;
use crate::flow_policy::{Conditioning, FlowPolicy};
use crate::gae::{chunk_advantage, ChunkStep};
use crate::inputs::ModelInput;
use crate::pi_rl::{flow_sde_rollout, reinflow_rollout, ChainStd, NoiseHead};
use crate::surrogate::element_weights;
use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use rand::rngs::StdRng;
pub use robofft_env::{success_rate, EpisodeRecord};
use robofft_env::{EnvObservation, VecEnv};
use robofft_model::flow::{gaussian, Sampler};
use robofft_policy::policy_io::PolicyIo;
use std::any::Any;
use std::sync::Arc;

/// What an objective keeps of one rollout sample for its loss, opaque to the shared loop (Flow-SDE: x_k*,
/// x_k*+1, k* and the log-prob; Flow-Noise: the chain and its log-prob); empty for the objectives whose loss
/// needs only a⁰ (RoboFFT, FPO, DRWR). Only the objective that made it reads it; cloning shares it.
#[derive(Clone, Default)]
pub struct SampleRecord(Option<Arc<dyn Any + Send + Sync>>);

impl SampleRecord {
    pub fn new<T: Any + Send + Sync>(record: T) -> Self {
        Self(Some(Arc::new(record)))
    }
    /// The objective's own record; an error when the sample was collected by another objective's sampler.
    pub fn get<T: Any>(&self) -> Result<&T> {
        self.0
            .as_ref()
            .and_then(|r| r.downcast_ref::<T>())
            .with_context(|| format!("a rollout sample carries no {} (it was collected by another objective's sampler)", std::any::type_name::<T>()))
    }
}

impl std::fmt::Debug for SampleRecord {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() { "SampleRecord(..)" } else { "SampleRecord(none)" })
    }
}

/// One policy call of one environment.
#[derive(Debug, Clone)]
pub struct ChunkSample {
    pub env: usize,
    /// The observation as the model took it (the update stacks these rows instead of pre-processing again).
    pub input: ModelInput,
    /// a⁰, model space, [H·A].
    pub actions: Vec<f32>,
    /// What the objective keeps of the sample (its `sample_chunks` made it).
    pub record: SampleRecord,
    /// The observation's prefix as the rollout computed it (π0: its row of the VLM's KV cache), kept for the
    /// update when `rl.update.prefix_cache` reuses it; `None` when the update recomputes it.
    pub prefix: Option<Conditioning>,
    pub value: f32,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub bootstrap_value: f32,
    pub advantage: f32,
    pub ret: f32,
}

/// The policy as the rollout sees it.
pub struct Policy<'a> {
    pub model: &'a dyn FlowPolicy,
    pub io: &'a PolicyIo,
    pub value_head: Option<&'a ValueHead>,
    pub noise_head: Option<&'a NoiseHead>,
    /// The configured objective: it samples the chunks (with the sampler its loss needs) and keeps its records.
    pub objective: &'a dyn PolicyObjective,
    /// Whether each sample keeps its prefix for the update, and within what budget.
    pub keep_prefix: Option<KeepPrefix>,
}

/// What the rollout keeps of each call's prefix for the update (`rl.update.prefix_cache`): the rows' storage
/// dtype, and the most bytes all kept rows may take (`None`: no limit). Past the budget every kept row is let go
/// and the iteration's update recomputes its prefixes: an iteration reuses all of them or none.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeepPrefix {
    pub dtype: candle_core::DType,
    pub budget_bytes: Option<u64>,
}

/// Mask [H, A] of the executed steps × env action dims (1/0), for log-probs.
pub fn executed_mask(horizon: usize, action_dim: usize, steps: usize, dims: usize, device: &Device) -> Result<Tensor> {
    Ok((element_weights(horizon, action_dim, steps, dims, device)? * dims as f64)?)
}

/// What a rollout call hands the objective's sampler: the policy, the observations' conditioning (detached) and
/// state, the initial noise x_0 [B, H, A] (drawn before any of the sampler's own draws), and the mask [H, A] of
/// the executed elements that log-probs sum over.
pub struct ChunkCall<'a> {
    pub policy: &'a Policy<'a>,
    pub cache: &'a Conditioning,
    pub state: &'a Tensor,
    pub noise: &'a Tensor,
    pub mask: &'a Tensor,
}

/// A rollout call's chunks a⁰ [B, H, A] and the objective's record of each.
pub struct SampledChunks {
    pub actions: Tensor,
    pub records: Vec<SampleRecord>,
}

/// The configured sampler for the objectives that keep nothing per sample (RoboFFT, FPO, DRWR): ODE, the
/// paper's SDE (its Eq. 3, or ReinFlow's chain with a fixed σ as its Robomimic runs implement it), or π_RL's
/// Flow-SDE chain as exploration (its log-prob unused). Flow-Noise's sampler needs the Flow-Noise objective's noise
/// head and records.
pub fn plain_chunks(cfg: &RolloutConfig, call: &ChunkCall, rng: &mut StdRng) -> Result<Tensor> {
    plain_sample(cfg, call.policy.model, call.cache, call.state, call.noise, call.mask, rng)
}

/// `plain_chunks` on its parts (the update bench samples its chunks with it, without a rollout's policy).
pub fn plain_sample(
    cfg: &RolloutConfig,
    m: &dyn FlowPolicy,
    cache: &Conditioning,
    state: &Tensor,
    noise: &Tensor,
    mask: &Tensor,
    rng: &mut StdRng,
) -> Result<Tensor> {
    let k = cfg.denoise_steps;
    Ok(match cfg.sampler {
        RolloutSampler::Ode => m.sample(cache, state, noise, Sampler::Ode { steps: k }, rng)?,
        RolloutSampler::Sde { eta, form: SdeForm::EulerMaruyama } => m.sample(cache, state, noise, Sampler::Sde { steps: k, eta }, rng)?,
        RolloutSampler::Sde { eta, form: SdeForm::ReinflowChain } => reinflow_rollout(m, ChainStd::Fixed(eta), cache, state, noise, k, mask, rng)?.actions,
        RolloutSampler::FlowSde { noise_level } => flow_sde_rollout(m, cache, state, noise, k, noise_level, mask, rng)?.actions,
        RolloutSampler::FlowNoise => bail!("rl.rollout.sampler = \"flow_noise\" goes with the flow_noise algorithm only"),
        RolloutSampler::Ddpm { min_std } => m.sample(cache, state, noise, Sampler::Ddpm { min_std }, rng)?,
    })
}

pub struct ChunkDecision {
    /// Each observation's model inputs, one row per observation.
    pub inputs: Vec<ModelInput>,
    pub chunks: Tensor,
    pub values: Vec<f32>,
    /// The objective's record of each observation's sample.
    pub records: Vec<SampleRecord>,
    /// Each observation's row of the prefix, when the policy keeps them (`Policy::keep_prefix`).
    pub prefixes: Vec<Option<Conditioning>>,
    /// Seconds in the call's prefix (pre-processing and the VLM) and in its sampler (value head, denoising).
    pub prefix_seconds: f64,
    pub denoise_seconds: f64,
}

/// Where a rollout's time went (`time/rollout_*_s`): the prefixes (the policy calls' and the bootstrap values'
/// at a time limit), the calls' denoising, and the environments' resets and steps; the rest of
/// `time/rollout_s` is bookkeeping.
#[derive(Debug, Default, Clone, Copy)]
pub struct RolloutTimes {
    pub prefix: f64,
    pub denoise: f64,
    pub env: f64,
}

/// One policy call for a batch of observations with the configured objective's sampler; `keep` says whether
/// (and how) the observations' prefix rows are kept for the update (`Policy::keep_prefix` until the rollout's
/// budget lets them go).
pub fn decide(
    policy: &Policy,
    cfg: &RolloutConfig,
    obs: &[&EnvObservation],
    env_dims: usize,
    keep: Option<KeepPrefix>,
    rng: &mut StdRng,
) -> Result<ChunkDecision> {
    let m = policy.model;
    let dev = m.device().clone();
    let t0 = std::time::Instant::now();
    let o = policy.io.observation(obs, &dev)?;
    let cache = m.detach(&m.condition(&o)?)?;
    let prefix_seconds = t0.elapsed().as_secs_f64();
    let b = obs.len();
    let (h, a) = (m.action_horizon(), m.action_dim());
    let values = match policy.value_head {
        Some(vh) => robofft_model::host::to_vec1(&vh.forward(&m.critic_features(&cache, &o.state)?)?)?,
        None => vec![0.0; b],
    };
    let noise = gaussian(rng, &[b, h, a], &dev)?;
    let mask = executed_mask(h, a, cfg.replan_steps, env_dims, &dev)?;
    let call = ChunkCall { policy, cache: &cache, state: &o.state, noise: &noise, mask: &mask };
    let SampledChunks { actions: chunks, records } = policy.objective.sample_chunks(cfg, &call, rng)?;
    ensure!(records.len() == b, "the objective's sampler kept {} records for {b} observations", records.len());
    let prefixes = match keep {
        Some(k) => m.conditioning_rows(&cache, k.dtype)?.map(|rows| rows.into_iter().map(Some).collect()),
        None => None,
    };
    let prefixes = prefixes.unwrap_or_else(|| vec![None; b]);
    let denoise_seconds = t0.elapsed().as_secs_f64() - prefix_seconds;
    Ok(ChunkDecision { inputs: ModelInput::rows(&o)?, chunks, values, records, prefixes, prefix_seconds, denoise_seconds })
}

/// Runs `cfg.episodes_per_env` rounds of one episode per environment; `next_episode` gives each reset's
/// episode id, or `None` to leave that environment idle for the round (an evaluation's last, partial round).
/// `on_episode_end` sees each episode's record as it ends (progress display).
pub fn collect(
    policy: &Policy,
    cfg: &RolloutConfig,
    env: &mut dyn VecEnv,
    next_episode: &mut dyn FnMut() -> Option<u64>,
    rng: &mut StdRng,
    on_episode_end: &mut dyn FnMut(&EpisodeRecord),
) -> Result<(Vec<ChunkSample>, Vec<EpisodeRecord>, RolloutTimes)> {
    let mut times = RolloutTimes::default();
    let n = env.num_envs();
    let dims = env.action_dim();
    let mut samples: Vec<ChunkSample> = Vec::new();
    let mut episodes = Vec::new();
    // The kept prefixes' bytes so far, against the budget.
    let mut keep = policy.keep_prefix;
    let row_bytes = keep.map_or(0, |k| policy.model.conditioning_row_bytes(k.dtype) as u64);
    let mut kept_bytes = 0u64;
    for _round in 0..cfg.episodes_per_env {
        let ids: Vec<Option<u64>> = (0..n).map(|_| next_episode()).collect();
        let resets: Vec<(usize, u64)> = ids.iter().enumerate().filter_map(|(i, id)| id.map(|id| (i, id))).collect();
        if resets.is_empty() {
            break;
        }
        // Idle environments keep a placeholder observation that is never shown to the policy.
        let mut obs: Vec<EnvObservation> = vec![EnvObservation { images: vec![], image_masks: vec![], prompt: String::new(), state: vec![] }; n];
        let t_env = std::time::Instant::now();
        for ((i, _), o) in resets.iter().zip(env.reset_batch(&resets)?) {
            obs[*i] = o;
        }
        times.env += t_env.elapsed().as_secs_f64();
        let mut records: Vec<EpisodeRecord> = ids.iter().map(|id| EpisodeRecord { episode: id.unwrap_or(u64::MAX), ..Default::default() }).collect();
        let mut active: Vec<usize> = resets.iter().map(|&(i, _)| i).collect();
        let mut truncated_last: Vec<(usize, EnvObservation)> = Vec::new();
        while !active.is_empty() {
            // A stop request is honoured before each policy call: the rollout is discarded, nothing is trained on it.
            crate::interrupt::check()?;
            let batch: Vec<&EnvObservation> = active.iter().map(|&i| &obs[i]).collect();
            let mut d = decide(policy, cfg, &batch, dims, keep, rng)?;
            times.prefix += d.prefix_seconds;
            times.denoise += d.denoise_seconds;
            let states: Vec<&[f32]> = batch.iter().map(|o| o.state.as_slice()).collect();
            // One copy of the chunks serves the env actions and the stored samples.
            let rows: Vec<Vec<Vec<f32>>> = robofft_model::host::to_vec3(&d.chunks)?;
            let chunks: Vec<Vec<f32>> = rows.iter().map(|c| c.concat()).collect();
            let plan = policy.io.env_actions_from_rows(rows, &states, cfg.replan_steps, dims)?;
            let mut reward = vec![0f32; active.len()];
            let mut ended = vec![None; active.len()];
            // `step` indexes the inner (time) axis of every live env's plan.
            #[allow(clippy::needless_range_loop)]
            for step in 0..cfg.replan_steps {
                let live: Vec<usize> = (0..active.len()).filter(|&j| ended[j].is_none()).collect();
                if live.is_empty() {
                    break;
                }
                let ids: Vec<usize> = live.iter().map(|&j| active[j]).collect();
                let acts: Vec<Vec<f32>> = live.iter().map(|&j| plan[j][step].clone()).collect();
                let t_env = std::time::Instant::now();
                let stepped = env.step(&ids, &acts)?;
                times.env += t_env.elapsed().as_secs_f64();
                for (&j, (o, out)) in live.iter().zip(stepped) {
                    let i = active[j];
                    reward[j] += out.reward;
                    let r = &mut records[i];
                    r.record_step(&out);
                    obs[i] = o;
                    if out.done() {
                        ended[j] = Some(out);
                        on_episode_end(r);
                    }
                }
            }
            let mut still = Vec::new();
            for (j, &i) in active.iter().enumerate() {
                let out = ended[j];
                let terminated = out.is_some_and(|o| o.terminated);
                let truncated = out.is_some_and(|o| o.truncated || o.infra_failure);
                samples.push(ChunkSample {
                    env: i,
                    input: std::mem::take(&mut d.inputs[j]),
                    actions: chunks[j].clone(),
                    record: std::mem::take(&mut d.records[j]),
                    // A row of this call after the budget let the others go is dropped too.
                    prefix: if keep.is_some() { d.prefixes[j].take() } else { None },
                    value: d.values[j],
                    reward: reward[j],
                    terminated,
                    truncated,
                    bootstrap_value: 0.0,
                    advantage: 0.0,
                    ret: 0.0,
                });
                if samples.last().is_some_and(|s| s.prefix.is_some()) {
                    kept_bytes += row_bytes;
                    if keep.is_some_and(|k| k.budget_bytes.is_some_and(|b| kept_bytes > b)) {
                        // Over the budget: let every kept row go; this iteration's update recomputes.
                        keep = None;
                        for s in samples.iter_mut() {
                            s.prefix = None;
                        }
                    }
                }
                if truncated {
                    truncated_last.push((samples.len() - 1, obs[i].clone()));
                }
                if out.is_none() {
                    still.push(i);
                }
            }
            active = still;
        }
        // A time limit is not a failure of the state: bootstrap with V(last observation).
        if let (Some(vh), false) = (policy.value_head, truncated_last.is_empty()) {
            let batch: Vec<&EnvObservation> = truncated_last.iter().map(|(_, o)| o).collect();
            let t_prefix = std::time::Instant::now();
            let o = policy.io.observation(&batch, policy.model.device())?;
            let cache = policy.model.detach(&policy.model.condition(&o)?)?;
            times.prefix += t_prefix.elapsed().as_secs_f64();
            let v: Vec<f32> = robofft_model::host::to_vec1(&vh.forward(&policy.model.critic_features(&cache, &o.state)?)?)?;
            for ((idx, _), v) in truncated_last.iter().zip(v) {
                samples[*idx].bootstrap_value = v;
            }
        }
        episodes.extend(records.into_iter().zip(&ids).filter(|(_, id)| id.is_some()).map(|(r, _)| r));
    }
    Ok((samples, episodes, times))
}

/// Fills `advantage` and `ret` per environment trajectory (samples of one env are in time order).
pub fn compute_advantages(samples: &mut [ChunkSample], gamma: f32, lambda: f32) {
    for idx in &by_env(samples) {
        let steps: Vec<ChunkStep> = idx
            .iter()
            .map(|&k| {
                let s = &samples[k];
                ChunkStep { reward: s.reward, value: s.value, terminated: s.terminated, truncated: s.truncated, bootstrap_value: s.bootstrap_value }
            })
            .collect();
        let (adv, ret) = chunk_advantage(&steps, gamma, lambda);
        for (j, &k) in idx.iter().enumerate() {
            samples[k].advantage = adv[j];
            samples[k].ret = ret[j];
        }
    }
}

/// The indices of `samples` per environment, each list in collection order (an environment's steps in time).
fn by_env(samples: &[ChunkSample]) -> Vec<Vec<usize>> {
    let mut by_env: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for (k, s) in samples.iter().enumerate() {
        by_env.entry(s.env).or_default().push(k);
    }
    by_env.into_values().collect()
}

/// The rewards of `samples` through DPPO's running reward scale, in place: per environment in time order, an
/// episode starting at the environment's first step and after any terminated or truncated one (GAE's boundaries).
pub fn scale_rewards(samples: &mut [ChunkSample], scale: &mut crate::gae::RunningRewardScale) {
    let idx = by_env(samples);
    let mut rewards: Vec<Vec<f32>> = idx.iter().map(|ks| ks.iter().map(|&k| samples[k].reward).collect()).collect();
    let first: Vec<Vec<bool>> =
        idx.iter().map(|ks| (0..ks.len()).map(|j| j == 0 || samples[ks[j - 1]].terminated || samples[ks[j - 1]].truncated).collect()).collect();
    scale.scale(&mut rewards, &first);
    for (ks, rs) in idx.iter().zip(rewards) {
        for (&k, r) in ks.iter().zip(rs) {
            samples[k].reward = r;
        }
    }
}
