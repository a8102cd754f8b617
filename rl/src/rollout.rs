//! Data collection: every environment runs its episodes to the end, one policy call per executed chunk.
//! Each call records the observation's model inputs (pre-processed once, for every epoch of the update), the sampled chunk a⁰ (model space), the critic's value, and — for the
//! π_RL baselines — the chain states their log-probs are recomputed from.

use crate::config::{RolloutConfig, RolloutSampler};
use crate::critic::ValueHead;
use crate::flow_policy::FlowPolicy;
use crate::gae::{chunk_advantage, ChunkStep};
use crate::inputs::ModelInput;
use crate::pi_rl::{flow_noise_rollout, flow_sde_rollout, NoiseHead};
use crate::surrogate::element_weights;
use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::Rng;
pub use robofft_env::{success_rate, EpisodeRecord};
use robofft_env::{EnvObservation, VecEnv};
use robofft_model::flow::{gaussian, Sampler};
use robofft_policy::policy_io::PolicyIo;

/// One policy call of one environment.
#[derive(Debug, Clone)]
pub struct ChunkSample {
    pub env: usize,
    /// The observation as the model took it (the update stacks these rows instead of pre-processing again).
    pub input: ModelInput,
    /// a⁰, model space, [H·A].
    pub actions: Vec<f32>,
    /// π_RL: Flow-SDE keeps [x_k*, x_k*+1], Flow-Noise the whole chain (K+1 states), each [H·A].
    pub chain: Vec<Vec<f32>>,
    pub sde_step: usize,
    pub old_log_prob: f32,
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
}

/// Mask [H, A] of the executed steps × env action dims (1/0), for log-probs.
pub fn executed_mask(horizon: usize, action_dim: usize, steps: usize, dims: usize, device: &Device) -> Result<Tensor> {
    Ok((element_weights(horizon, action_dim, steps, dims, device)? * dims as f64)?)
}

/// Chain steps [B, H, A] each → [step][b] flat rows, in one device → host copy for all the steps.
fn flat_steps(steps: &[&Tensor]) -> Result<Vec<Vec<Vec<f32>>>> {
    let b = steps[0].dim(0)?;
    Ok(robofft_model::host::to_vec3(&Tensor::stack(steps, 0)?.reshape((steps.len(), b, ()))?)?)
}

pub struct ChunkDecision {
    /// Each observation's model inputs, one row per observation.
    pub inputs: Vec<ModelInput>,
    pub chunks: Tensor,
    pub values: Vec<f32>,
    pub chain: Vec<Vec<Vec<f32>>>,
    pub sde_step: usize,
    pub log_prob: Vec<f32>,
}

/// One policy call for a batch of observations with the configured rollout sampler.
pub fn decide(policy: &Policy, cfg: &RolloutConfig, obs: &[&EnvObservation], env_dims: usize, rng: &mut impl Rng) -> Result<ChunkDecision> {
    let m = policy.model;
    let dev = m.device().clone();
    let o = policy.io.observation(obs, &dev)?;
    let cache = m.detach(&m.condition(&o)?)?;
    let b = obs.len();
    let (h, a) = (m.action_horizon(), m.action_dim());
    let values = match policy.value_head {
        Some(vh) => robofft_model::host::to_vec1(&vh.forward(&m.critic_features(&cache, &o.state)?)?)?,
        None => vec![0.0; b],
    };
    let noise = gaussian(rng, &[b, h, a], &dev)?;
    let mask = executed_mask(h, a, cfg.replan_steps, env_dims, &dev)?;
    let k = cfg.denoise_steps;
    let (chunks, chain, sde_step, log_prob) = match cfg.sampler {
        RolloutSampler::Ode => (m.sample(&cache, &o.state, &noise, Sampler::Ode { steps: k }, rng)?, vec![], 0, vec![0.0; b]),
        RolloutSampler::Sde { eta } => (m.sample(&cache, &o.state, &noise, Sampler::Sde { steps: k, eta }, rng)?, vec![], 0, vec![0.0; b]),
        RolloutSampler::FlowSde { noise_level } => {
            let s = flow_sde_rollout(m, &cache, &o.state, &noise, k, noise_level, &mask, rng)?;
            let ks = s.sde_step.unwrap_or(0);
            let mut pair = flat_steps(&[&s.chain[ks], &s.chain[ks + 1]])?.into_iter();
            let (xk, xn) = (pair.next().unwrap_or_default(), pair.next().unwrap_or_default());
            let chain = xk.into_iter().zip(xn).map(|(a, b)| vec![a, b]).collect();
            (s.actions, chain, ks, s.log_prob)
        }
        RolloutSampler::FlowNoise => {
            let head = policy.noise_head.ok_or_else(|| anyhow::anyhow!("the flow_noise sampler needs a noise head"))?;
            let s = flow_noise_rollout(m, head, &cache, &o.state, &noise, k, &mask, rng)?;
            let per_step = flat_steps(&s.chain.iter().collect::<Vec<_>>())?;
            let chain = (0..b).map(|i| per_step.iter().map(|st| st[i].clone()).collect()).collect();
            (s.actions, chain, 0, s.log_prob)
        }
    };
    let chain = if chain.is_empty() { vec![vec![]; b] } else { chain };
    Ok(ChunkDecision { inputs: ModelInput::rows(&o)?, chunks, values, chain, sde_step, log_prob })
}

/// Runs `cfg.episodes_per_env` rounds of one episode per environment; `next_episode` gives each reset's
/// episode id, or `None` to leave that environment idle for the round (an evaluation's last, partial round).
/// `on_episode_end` sees each episode's record as it ends (progress display).
pub fn collect(
    policy: &Policy,
    cfg: &RolloutConfig,
    env: &mut dyn VecEnv,
    next_episode: &mut dyn FnMut() -> Option<u64>,
    rng: &mut impl Rng,
    on_episode_end: &mut dyn FnMut(&EpisodeRecord),
) -> Result<(Vec<ChunkSample>, Vec<EpisodeRecord>)> {
    let n = env.num_envs();
    let dims = env.action_dim();
    let mut samples: Vec<ChunkSample> = Vec::new();
    let mut episodes = Vec::new();
    for _round in 0..cfg.episodes_per_env {
        let ids: Vec<Option<u64>> = (0..n).map(|_| next_episode()).collect();
        let resets: Vec<(usize, u64)> = ids.iter().enumerate().filter_map(|(i, id)| id.map(|id| (i, id))).collect();
        if resets.is_empty() {
            break;
        }
        // Idle environments keep a placeholder observation that is never shown to the policy.
        let mut obs: Vec<EnvObservation> = vec![EnvObservation { images: vec![], image_masks: vec![], prompt: String::new(), state: vec![] }; n];
        for ((i, _), o) in resets.iter().zip(env.reset_batch(&resets)?) {
            obs[*i] = o;
        }
        let mut records: Vec<EpisodeRecord> = ids.iter().map(|id| EpisodeRecord { episode: id.unwrap_or(u64::MAX), ..Default::default() }).collect();
        let mut active: Vec<usize> = resets.iter().map(|&(i, _)| i).collect();
        let mut truncated_last: Vec<(usize, EnvObservation)> = Vec::new();
        while !active.is_empty() {
            // A stop request is honoured before each policy call: the rollout is discarded, nothing is trained on it.
            crate::interrupt::check()?;
            let batch: Vec<&EnvObservation> = active.iter().map(|&i| &obs[i]).collect();
            let mut d = decide(policy, cfg, &batch, dims, rng)?;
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
                for (&j, (o, out)) in live.iter().zip(env.step(&ids, &acts)?) {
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
                    chain: d.chain[j].clone(),
                    sde_step: d.sde_step,
                    old_log_prob: d.log_prob[j],
                    value: d.values[j],
                    reward: reward[j],
                    terminated,
                    truncated,
                    bootstrap_value: 0.0,
                    advantage: 0.0,
                    ret: 0.0,
                });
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
            let o = policy.io.observation(&batch, policy.model.device())?;
            let cache = policy.model.detach(&policy.model.condition(&o)?)?;
            let v: Vec<f32> = robofft_model::host::to_vec1(&vh.forward(&policy.model.critic_features(&cache, &o.state)?)?)?;
            for ((idx, _), v) in truncated_last.iter().zip(v) {
                samples[*idx].bootstrap_value = v;
            }
        }
        episodes.extend(records.into_iter().zip(&ids).filter(|(_, id)| id.is_some()).map(|(r, _)| r));
    }
    Ok((samples, episodes))
}

/// Fills `advantage` and `ret` per environment trajectory (samples of one env are in time order).
pub fn compute_advantages(samples: &mut [ChunkSample], gamma: f32, lambda: f32) {
    let mut by_env: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for (k, s) in samples.iter().enumerate() {
        by_env.entry(s.env).or_default().push(k);
    }
    for idx in by_env.values() {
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

/// The records of the deterministic (ODE) policy on the given episodes; `steps` denoising steps (the
/// environment layer's evaluation loop, driving the trainer's policy).
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    model: &dyn FlowPolicy,
    io: &PolicyIo,
    env: &mut dyn VecEnv,
    episodes: &[u64],
    steps: usize,
    replan: usize,
    rng: &mut impl Rng,
    on_episode_end: &mut dyn FnMut(&EpisodeRecord),
) -> Result<Vec<EpisodeRecord>> {
    let mut actor = crate::eval_actor::trainer_actor(model, io, steps, replan);
    robofft_env::evaluation::run_episodes(&mut actor, env, episodes, rng, on_episode_end)
}
