//! The π_RL baselines (RLinf `openpi_action_model.py`): the denoising chain as an MDP with Gaussian
//! transitions, whose exact log-probabilities feed PPO.
//!
//! Grid t_k = linspace(1, 1/K, K) then 0; step k at t = t_k with δ = 1/K and v = v_θ(x_k, t_k, o):
//!   x0_pred = x − v·t,  x1_pred = x + v·(1 − t)
//!   mean    = x0_pred·(1 − (t − δ)) + x1_pred·w1,  x_{k+1} = mean + std·ε
//! - Flow-SDE: w1 = t − δ − σ_k²·δ/(2t), std = √δ·σ_k, σ_k = a·√(t_k / (1 − t'_k)) (t'_k = t_1 at t_k = 1);
//!   one random step k* per rollout call is stochastic, the others are ODE; the log-prob is that step's.
//! - Flow-Noise: w1 = t − δ (Euler mean), std from a learned head on the expert output, every step
//!   stochastic; the log-prob is the mean over [log N(x_0; 0, I)] + the K transitions.
//!   Each log-prob is summed over the executed elements (steps × env dims).

use crate::critic::{Activation, Mlp};
use crate::flow_policy::{Conditioning, FlowPolicy};
use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::Rng;
use robofft_model::flow::gaussian;

/// t_0 = 1 … t_{K−1} = 1/K, t_K = 0.
pub fn flow_grid(steps: usize) -> Vec<f64> {
    let mut g: Vec<f64> = (0..steps).map(|k| 1.0 - k as f64 / steps as f64).collect();
    g.push(0.0);
    g
}

/// σ_k of Flow-SDE.
pub fn flow_sde_sigma(steps: usize, noise_level: f64) -> Vec<f64> {
    let g = flow_grid(steps);
    (0..steps)
        .map(|k| {
            let tp = if g[k] == 1.0 { g[1] } else { g[k] };
            noise_level * (g[k] / (1.0 - tp)).sqrt()
        })
        .collect()
}

/// std of each Flow-SDE transition: √δ·σ_k. K = 4, a = 0.5 → 0.500, 0.433, 0.250, 0.144.
pub fn flow_sde_std(steps: usize, noise_level: f64) -> Vec<f64> {
    let delta = 1.0 / steps as f64;
    flow_sde_sigma(steps, noise_level).into_iter().map(|s| delta.sqrt() * s).collect()
}

/// The Flow-SDE transition mean at step k; with `sigma = 0` it is the plain Euler step x − δ·v.
pub fn transition_mean(x: &Tensor, v: &Tensor, t: f64, delta: f64, sigma: f64) -> Result<Tensor> {
    let x0 = (x - (v * t)?)?;
    let x1 = (x + (v * (1.0 - t))?)?;
    let w1 = t - delta - sigma * sigma * delta / (2.0 * t);
    Ok(((x0 * (1.0 - (t - delta)))? + (x1 * w1)?)?)
}

/// The same formula with a time and σ per batch row (training rows come from different rollout calls).
pub fn transition_mean_rows(x: &Tensor, v: &Tensor, t: &[f64], delta: f64, sigma: &[f64]) -> Result<Tensor> {
    // [B, 1, …, 1]: one coefficient per row, broadcast over the row's elements whatever its rank.
    let mut col_shape = vec![1usize; x.rank()];
    col_shape[0] = t.len();
    let col = |f: &dyn Fn(usize) -> f64| -> Result<Tensor> {
        let vals: Vec<f32> = (0..t.len()).map(|i| f(i) as f32).collect();
        Ok(Tensor::from_vec(vals, col_shape.as_slice(), x.device())?)
    };
    let x0 = (x - v.broadcast_mul(&col(&|i| t[i])?)?)?;
    let x1 = (x + v.broadcast_mul(&col(&|i| 1.0 - t[i])?)?)?;
    let w0 = col(&|i| 1.0 - (t[i] - delta))?;
    let w1 = col(&|i| t[i] - delta - sigma[i] * sigma[i] * delta / (2.0 * t[i]))?;
    Ok((x0.broadcast_mul(&w0)? + x1.broadcast_mul(&w1)?)?)
}

/// Per-element log N(x; mean, std²).
pub fn gaussian_log_prob(x: &Tensor, mean: &Tensor, std: &Tensor) -> Result<Tensor> {
    let z = ((x - mean)? / std)?;
    Ok(((std.log()?.neg()? - 0.5 * (2.0 * std::f64::consts::PI).ln())? - (z.sqr()? * 0.5)?)?)
}

/// A rollout chunk sampled through the chain, with what PPO needs to recompute its log-prob.
pub struct ChainSample {
    pub actions: Tensor,
    /// K + 1 states, [B, H, A] each.
    pub chain: Vec<Tensor>,
    /// Flow-SDE: the stochastic step shared by the batch.
    pub sde_step: Option<usize>,
    /// [B] log-prob summed over the executed elements (Flow-SDE: of step k*; Flow-Noise: mean over K+1 entries).
    pub log_prob: Vec<f32>,
}

impl ChainSample {
    /// Chain states `steps` (indices into `chain`) as host rows [step][b][H·A], in one device → host copy for
    /// all of them (what the objectives keep of a rollout call).
    pub fn host_rows(&self, steps: &[usize]) -> Result<Vec<Vec<Vec<f32>>>> {
        let states: Vec<&Tensor> = steps.iter().map(|&k| &self.chain[k]).collect();
        let b = self.actions.dim(0)?;
        Ok(robofft_model::host::to_vec3(&Tensor::stack(&states, 0)?.reshape((states.len(), b, ()))?)?)
    }
}

fn masked_sum(lp: &Tensor, mask: &Tensor) -> Result<Tensor> {
    Ok(lp.broadcast_mul(mask)?.flatten_from(1)?.sum(1)?)
}

/// Flow-SDE rollout: ODE steps except one uniformly drawn k*, which uses the SDE kernel.
pub fn flow_sde_rollout(
    model: &dyn FlowPolicy,
    cache: &Conditioning,
    state: &Tensor,
    noise: &Tensor,
    steps: usize,
    noise_level: f64,
    mask: &Tensor,
    rng: &mut impl Rng,
) -> Result<ChainSample> {
    let grid = flow_grid(steps);
    let sigma = flow_sde_sigma(steps, noise_level);
    let std = flow_sde_std(steps, noise_level);
    let delta = 1.0 / steps as f64;
    let k_star = rng.random_range(0..steps);
    let b = noise.dim(0)?;
    let mut x = noise.clone();
    let mut chain = vec![x.clone()];
    let mut log_prob = vec![0f32; b];
    for k in 0..steps {
        let v = model.velocity(cache, state, &x, &vec![grid[k] as f32; b])?.velocity;
        if k == k_star {
            let mean = transition_mean(&x, &v, grid[k], delta, sigma[k])?;
            let eps = gaussian(rng, x.dims(), x.device())?;
            let next = (&mean + (eps * std[k])?)?;
            let s = Tensor::full(std[k] as f32, next.dims(), next.device())?;
            log_prob = robofft_model::host::to_vec1(&masked_sum(&gaussian_log_prob(&next, &mean, &s)?, mask)?)?;
            x = next;
        } else {
            x = transition_mean(&x, &v, grid[k], delta, 0.0)?;
        }
        chain.push(x.clone());
    }
    Ok(ChainSample { actions: x, chain, sde_step: Some(k_star), log_prob })
}

/// log-prob of the recorded Flow-SDE step under the current θ, [B] (one expert pass per sample).
/// `x_k`, `x_next` [B, H, A]; `k` per sample.
pub fn flow_sde_log_prob(
    model: &dyn FlowPolicy,
    cache: &Conditioning,
    state: &Tensor,
    x_k: &Tensor,
    x_next: &Tensor,
    k: &[usize],
    steps: usize,
    noise_level: f64,
    mask: &Tensor,
) -> Result<Tensor> {
    let grid = flow_grid(steps);
    let sigma = flow_sde_sigma(steps, noise_level);
    let std = flow_sde_std(steps, noise_level);
    let delta = 1.0 / steps as f64;
    let t: Vec<f64> = k.iter().map(|&k| grid[k]).collect();
    let t32: Vec<f32> = t.iter().map(|&t| t as f32).collect();
    let v = model.velocity(cache, state, x_k, &t32)?.velocity;
    let row_sigma: Vec<f64> = k.iter().map(|&k| sigma[k]).collect();
    let mean = transition_mean_rows(x_k, &v, &t, delta, &row_sigma)?;
    let (b, h, a) = x_k.dims3()?;
    let s = Tensor::from_vec(k.iter().map(|&k| std[k] as f32).collect::<Vec<_>>(), (b, 1, 1), x_k.device())?.broadcast_as((b, h, a))?.contiguous()?;
    masked_sum(&gaussian_log_prob(x_next, &mean, &s)?, mask)
}

/// The learned exploration noise, log σ² squashed by tanh into [log σ_min², log σ_max²]:
/// - π_RL's Flow-Noise head: MLP (width → 128 → 64 → action_dim, tanh hidden) on each action step's features,
///   one σ per action dimension and step;
/// - ReinFlow's `ExploreNoiseNet` (`NoiseHead::reinflow`): MLP (width → 128 → 128 → H·A, tanh hidden) on one
///   feature vector per chunk (the flow MLP's [time embedding, state]), one σ per element of the chunk.
pub struct NoiseHead {
    pub mlp: Mlp,
    pub log_var_min: f64,
    pub log_var_max: f64,
    /// ReinFlow's: (H, A) of the chunk its one output vector covers.
    pub per_chunk: Option<(usize, usize)>,
}

/// log σ², the bound the noise head's squash works in.
fn log_var(std: f64) -> f64 {
    (std * std).ln()
}

impl NoiseHead {
    pub fn new(width: usize, action_dim: usize, std_range: [f64; 2], rng: &mut impl Rng, device: &Device) -> Result<Self> {
        Ok(Self {
            mlp: Mlp::new("noise_head", &[width, 128, 64, action_dim], Activation::Tanh, 0.02, rng, device)?,
            log_var_min: log_var(std_range[0]),
            log_var_max: log_var(std_range[1]),
            per_chunk: None,
        })
    }
    /// ReinFlow's noise net (its Robomimic/gym configs: hidden [128, 128], Tanh).
    pub fn reinflow(width: usize, horizon: usize, action_dim: usize, std_range: [f64; 2], rng: &mut impl Rng, device: &Device) -> Result<Self> {
        Ok(Self {
            mlp: Mlp::new("noise_head", &[width, 128, 128, horizon * action_dim], Activation::Tanh, 0.02, rng, device)?,
            log_var_min: log_var(std_range[0]),
            log_var_max: log_var(std_range[1]),
            per_chunk: Some((horizon, action_dim)),
        })
    }
    /// Sets the range [σ_min, σ_max] the squash maps into (ReinFlow's `set_noise_range`).
    pub fn set_std_range(&mut self, std_range: [f64; 2]) {
        (self.log_var_min, self.log_var_max) = (log_var(std_range[0]), log_var(std_range[1]));
    }
    /// action_hidden [B, H, D] → std [B, H, A].
    pub fn std(&self, action_hidden: &Tensor) -> Result<Tensor> {
        let h = match self.per_chunk {
            None => self.mlp.forward(action_hidden)?,
            // The chunk's one feature vector (the flow MLP repeats it over the steps).
            Some((hz, a)) => {
                let b = action_hidden.dim(0)?;
                self.mlp.forward(&action_hidden.narrow(1, 0, 1)?.squeeze(1)?)?.reshape((b, hz, a))?
            }
        };
        let unit = ((h.tanh()? + 1.0)? * 0.5)?;
        let log_var = ((unit * (self.log_var_max - self.log_var_min))? + self.log_var_min)?;
        Ok((log_var * 0.5)?.exp()?)
    }
}

/// ReinFlow's noise draws are clipped at this many σ (`randn_clip_value`).
pub const REINFLOW_RANDN_CLIP: f64 = 3.0;
/// ReinFlow's bound on every intermediate mean and on the final action (`denoised_clip_value`, the
/// normalised action range).
pub const REINFLOW_ACTION_CLIP: f64 = 1.0;

/// The mean over the counted elements of each row, [rows].
fn masked_mean(x: &Tensor, mask: &Tensor, n: f64) -> Result<Tensor> {
    Ok((masked_sum(x, mask)? / n)?)
}

/// Where ReinFlow's chain takes each step's σ from.
#[derive(Clone, Copy)]
pub enum ChainStd<'a> {
    /// ReinFlow's noise net (its `NoisyFlowMLP`).
    Learned(&'a NoiseHead),
    /// One σ for every step and element: the noise net's range collapsed to a point (min_std = max_std), as
    /// RoboFFT-F's Robomimic runs use the chain (`SdeForm::ReinflowChain`).
    Fixed(f64),
}

/// ReinFlow's rollout chain (`PPOFlow.get_actions`): x₀ ~ N(0, I); at every one of the K Euler steps the mean
/// clamp(x_k − δ·v(x_k, t_k), ±1), the step's σ (`std`), a draw clipped at ±3σ, the last state clamped to ±1.
/// Its log-prob: log N(x₀; 0, I) plus every transition's, evaluated on the clamped values (no correction, as
/// ReinFlow), averaged over the K + 1 terms and the counted elements (ReinFlow normalises by the denoising
/// horizon and the action dims).
pub fn reinflow_rollout(
    model: &dyn FlowPolicy,
    std: ChainStd,
    cache: &Conditioning,
    state: &Tensor,
    noise: &Tensor,
    steps: usize,
    mask: &Tensor,
    rng: &mut impl Rng,
) -> Result<ChainSample> {
    let grid = flow_grid(steps);
    let delta = 1.0 / steps as f64;
    let b = noise.dim(0)?;
    let n = robofft_model::host::scalar(&mask.sum_all()?)?;
    let ones = Tensor::ones(noise.dims(), candle_core::DType::F32, noise.device())?;
    let mut total = masked_mean(&gaussian_log_prob(noise, &noise.zeros_like()?, &ones)?, mask, n)?;
    let mut x = noise.clone();
    let mut chain = vec![x.clone()];
    for (k, &t) in grid.iter().take(steps).enumerate() {
        let out = model.velocity(cache, state, &x, &vec![t as f32; b])?;
        let mean = (&x - (&out.velocity * delta)?)?.clamp(-REINFLOW_ACTION_CLIP, REINFLOW_ACTION_CLIP)?;
        let std = match std {
            ChainStd::Learned(head) => head.std(&out.action_hidden)?,
            ChainStd::Fixed(s) => Tensor::full(s as f32, x.dims(), x.device())?,
        };
        let eps = gaussian(rng, x.dims(), x.device())?.clamp(-REINFLOW_RANDN_CLIP, REINFLOW_RANDN_CLIP)?;
        let mut next = (&mean + (eps * &std)?)?;
        if k + 1 == steps {
            next = next.clamp(-REINFLOW_ACTION_CLIP, REINFLOW_ACTION_CLIP)?;
        }
        total = (total + masked_mean(&gaussian_log_prob(&next, &mean, &std)?, mask, n)?)?;
        x = next.detach();
        chain.push(x.clone());
    }
    let log_prob = robofft_model::host::to_vec1(&(total / (steps + 1) as f64)?)?;
    Ok(ChainSample { actions: x, chain, sde_step: None, log_prob })
}

/// ReinFlow's log-prob of a recorded chain under θ and its noise net (`PPOFlow.get_logprobs`), [B], and its
/// entropy estimate (`entropy_rate_est`: the Gaussian entropies of x₀'s N(0, 1) and of every transition, averaged
/// like the log-prob), [B]. All K steps in one batched pass, K rows per observation.
pub fn reinflow_log_prob(
    model: &dyn FlowPolicy,
    head: &NoiseHead,
    cache: &Conditioning,
    state: &Tensor,
    chain: &[Tensor],
    mask: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let steps = chain.len() - 1;
    let grid = flow_grid(steps);
    let delta = 1.0 / steps as f64;
    let (b, h, a) = chain[0].dims3()?;
    let n = robofft_model::host::scalar(&mask.sum_all()?)?;
    let xs = Tensor::stack(&chain[..steps], 1)?.reshape((b * steps, h, a))?;
    let next = Tensor::stack(&chain[1..], 1)?.reshape((b * steps, h, a))?;
    let t: Vec<f32> = (0..b * steps).map(|r| grid[r % steps] as f32).collect();
    let out = model.velocity(cache, state, &xs, &t)?;
    let mean = (&xs - (&out.velocity * delta)?)?.clamp(-REINFLOW_ACTION_CLIP, REINFLOW_ACTION_CLIP)?;
    let std = head.std(&out.action_hidden)?;
    let lp_steps = masked_mean(&gaussian_log_prob(&next, &mean, &std)?, mask, n)?.reshape((b, steps))?.sum(1)?;
    let ones = Tensor::ones((b, h, a), candle_core::DType::F32, xs.device())?;
    let lp0 = masked_mean(&gaussian_log_prob(&chain[0], &chain[0].zeros_like()?, &ones)?, mask, n)?;
    let log_prob = ((lp_steps + lp0)? / (steps + 1) as f64)?;
    let h0 = 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln();
    let entropy = ((masked_entropy(&std, mask, n)?.reshape((b, steps))?.sum(1)? + h0)? / (steps + 1) as f64)?;
    Ok((log_prob, entropy))
}

/// Flow-Noise rollout: every step stochastic with the learned std.
pub fn flow_noise_rollout(
    model: &dyn FlowPolicy,
    head: &NoiseHead,
    cache: &Conditioning,
    state: &Tensor,
    noise: &Tensor,
    steps: usize,
    mask: &Tensor,
    rng: &mut impl Rng,
) -> Result<ChainSample> {
    let grid = flow_grid(steps);
    let delta = 1.0 / steps as f64;
    let b = noise.dim(0)?;
    let ones = Tensor::ones(noise.dims(), candle_core::DType::F32, noise.device())?;
    let mut total = masked_sum(&gaussian_log_prob(noise, &noise.zeros_like()?, &ones)?, mask)?;
    let mut x = noise.clone();
    let mut chain = vec![x.clone()];
    for &t in grid.iter().take(steps) {
        let out = model.velocity(cache, state, &x, &vec![t as f32; b])?;
        let mean = transition_mean(&x, &out.velocity, t, delta, 0.0)?;
        let std = head.std(&out.action_hidden)?;
        let eps = gaussian(rng, x.dims(), x.device())?;
        let next = (&mean + (eps * &std)?)?;
        total = (total + masked_sum(&gaussian_log_prob(&next, &mean, &std)?, mask)?)?;
        x = next.detach();
        chain.push(x.clone());
    }
    let log_prob = robofft_model::host::to_vec1(&(total / (steps + 1) as f64)?)?;
    Ok(ChainSample { actions: x, chain, sde_step: None, log_prob })
}

/// The Gaussian entropy ½·log(2πe·σ²) of each row's counted elements, averaged over the `n` counted ones: [rows].
fn masked_entropy(std: &Tensor, mask: &Tensor, n: f64) -> Result<Tensor> {
    let entropy = ((std.sqr()? * (2.0 * std::f64::consts::PI * std::f64::consts::E))?.log()? * 0.5)?;
    Ok((entropy.broadcast_mul(mask)?.flatten_from(1)?.sum(1)? / n)?)
}

/// Flow-Noise log-prob of a recorded chain under θ, [B], and the mean Gaussian entropy of its steps.
/// All K steps run as one batched suffix pass: K suffix rows per cached prefix row.
pub fn flow_noise_log_prob(
    model: &dyn FlowPolicy,
    head: &NoiseHead,
    cache: &Conditioning,
    state: &Tensor,
    chain: &[Tensor],
    mask: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let steps = chain.len() - 1;
    let grid = flow_grid(steps);
    let delta = 1.0 / steps as f64;
    let (b, h, a) = chain[0].dims3()?;
    // Rows ordered (sample, step): row r = sample r / K, step r % K.
    let xs = Tensor::stack(&chain[..steps], 1)?.reshape((b * steps, h, a))?;
    let next = Tensor::stack(&chain[1..], 1)?.reshape((b * steps, h, a))?;
    let t: Vec<f32> = (0..b * steps).map(|r| grid[r % steps] as f32).collect();
    let out = model.velocity(cache, state, &xs, &t)?;
    // The Flow-Noise mean is the Euler step x − δ·v at every t.
    let mean = (&xs - (&out.velocity * delta)?)?;
    let std = head.std(&out.action_hidden)?;
    let lp_steps = masked_sum(&gaussian_log_prob(&next, &mean, &std)?, mask)?.reshape((b, steps))?.sum(1)?;
    let ones = Tensor::ones((b, h, a), candle_core::DType::F32, xs.device())?;
    let lp0 = masked_sum(&gaussian_log_prob(&chain[0], &chain[0].zeros_like()?, &ones)?, mask)?;
    let log_prob = ((lp_steps + lp0)? / (steps + 1) as f64)?;
    let n = robofft_model::host::scalar(&mask.sum_all()?)?;
    let entropy = masked_entropy(&std, mask, n)?.reshape((b, steps))?.mean(1)?;
    Ok((log_prob, entropy))
}

/// Flow-Noise's log-prob evaluated the way π_RL (RLinf `get_log_prob_value`) and ReinFlow (`get_logprobs`)
/// evaluate it: a loop of K expert passes, one per denoising step, each over the micro-batch's B rows —
/// against the one prefix cache (RLinf), or with the prefix recomputed at every step when `prefix_per_step`
/// builds it (ReinFlow runs its whole network, vision included, per step). The same values as
/// `flow_noise_log_prob`; the benchmarks time it beside the batched pass.
pub fn flow_noise_log_prob_stepwise(
    model: &dyn FlowPolicy,
    head: &NoiseHead,
    cache: &Conditioning,
    prefix_per_step: Option<&dyn Fn() -> Result<Conditioning>>,
    state: &Tensor,
    chain: &[Tensor],
    mask: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let steps = chain.len() - 1;
    let grid = flow_grid(steps);
    let delta = 1.0 / steps as f64;
    let (b, h, a) = chain[0].dims3()?;
    let ones = Tensor::ones((b, h, a), candle_core::DType::F32, chain[0].device())?;
    let mut total = masked_sum(&gaussian_log_prob(&chain[0], &chain[0].zeros_like()?, &ones)?, mask)?;
    let n = robofft_model::host::scalar(&mask.sum_all()?)?;
    let mut entropy = Tensor::zeros(b, candle_core::DType::F32, chain[0].device())?;
    for (k, &t) in grid.iter().take(steps).enumerate() {
        let fresh;
        let step_cache = match prefix_per_step {
            Some(build) => {
                fresh = build()?;
                &fresh
            }
            None => cache,
        };
        let out = model.velocity(step_cache, state, &chain[k], &vec![t as f32; b])?;
        let mean = (&chain[k] - (&out.velocity * delta)?)?;
        let std = head.std(&out.action_hidden)?;
        total = (total + masked_sum(&gaussian_log_prob(&chain[k + 1], &mean, &std)?, mask)?)?;
        entropy = (entropy + masked_entropy(&std, mask, n)?)?;
    }
    Ok(((total / (steps + 1) as f64)?, (entropy / steps as f64)?))
}
