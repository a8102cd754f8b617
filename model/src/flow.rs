//! Flow matching on top of π0's velocity: the samplers (Euler ODE, Euler–Maruyama SDE) and the loss.
//!
//! π0's direction: t = 1 is noise, t = 0 is data; `x_t = t·ε + (1−t)·a⁰`, `u = ε − a⁰`, and a sampling
//! step moves from t to t − δ: `x ← x − δ·v(x, t)`. The paper writes the SDE in the opposite time
//! direction, `a^{k+Δk} = a^k + u·Δk + σ√Δk·ε`; in π0's direction that is `x ← x − δ·v + η√δ·ε`.

use crate::error::{Error, Result};
use crate::pi0::{repeat_rows, Observation, Pi0, PrefixCache};
use candle_core::{Device, Tensor, D};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampler {
    /// Deterministic Euler over `steps` evaluations (openpi default 10).
    Ode { steps: usize },
    /// Euler–Maruyama with constant exploration strength η at every step.
    Sde { steps: usize, eta: f64 },
    /// A diffusion policy's finetuning rollout: its DDPM chain with every step's std floored at `min_std` (DPPO's
    /// `min_sampling_denoising_std`). A diffusion policy takes `Ode` as its evaluation sampler (DPPO's
    /// deterministic DDPM) and refuses `Sde`; a flow policy refuses this one.
    Ddpm { min_std: f64 },
}

impl Sampler {
    /// Network evaluations of a flow sampler (0 for `Ddpm`, whose steps are the policy's own).
    pub fn steps(&self) -> usize {
        match *self {
            Sampler::Ode { steps } | Sampler::Sde { steps, .. } => steps,
            Sampler::Ddpm { .. } => 0,
        }
    }
}

/// openpi's time grid: start at 1, add dt = −1/K in f32 while t ≥ −dt/2 (K evaluations, 1.0 … 1/K).
pub fn time_grid(steps: usize) -> Vec<f32> {
    let dt = -1.0f32 / steps as f32;
    let mut t = 1.0f32;
    let mut grid = Vec::with_capacity(steps);
    while t >= -dt / 2.0 {
        grid.push(t);
        t += dt;
    }
    grid
}

/// A sampled chunk and how it was reached.
pub struct SampleOutput {
    /// [B, horizon, action_dim]: the final x at t = 0, in the model's normalised space.
    pub actions: Tensor,
    /// K + 1 states: chain[0] is the initial noise, chain[k+1] follows step k.
    pub chain: Vec<Tensor>,
    /// The K evaluation times (chain[k] is at times[k]).
    pub times: Vec<f32>,
    /// For SDE steps, the Gaussian noise injected at each step (empty for ODE).
    pub step_noise: Vec<Tensor>,
}

/// i.i.d. N(0, 1) of the given shape from a seedable RNG (host-side, so runs replay exactly).
pub fn gaussian(rng: &mut impl Rng, dims: &[usize], device: &Device) -> candle_core::Result<Tensor> {
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::from_vec(v, dims, device)
}

/// Samples action chunks for a batch of observations: the prefix runs once, every step runs only the
/// suffix against the cache. `noise` is the initial x at t = 1, [B, horizon, action_dim].
pub fn sample_actions(model: &Pi0, obs: &Observation, noise: &Tensor, sampler: Sampler, rng: &mut impl Rng) -> Result<SampleOutput> {
    let cache = model.prefix_cache(obs)?;
    sample_with_cache(model, &cache, &obs.state, noise, sampler, rng)
}

/// The sampling loop over an existing cache; `noise` may hold n rows per prefix row.
pub fn sample_with_cache(model: &Pi0, cache: &PrefixCache, state: &Tensor, noise: &Tensor, sampler: Sampler, rng: &mut impl Rng) -> Result<SampleOutput> {
    let steps = sampler.steps();
    if steps == 0 {
        return Err(Error::Input("the sampler needs at least one step".into()));
    }
    let expect = [noise.dim(0)?, model.cfg.action_horizon, model.cfg.action_dim];
    if noise.dims() != expect {
        return Err(Error::Input(format!("`noise` has shape {:?}, expected {expect:?}", noise.dims())));
    }
    let times = time_grid(steps);
    let dt = 1.0 / steps as f64;
    let mut x = noise.clone();
    let mut chain = vec![x.clone()];
    let mut step_noise = Vec::new();
    let bs = x.dim(0)?;
    for &t in &times {
        let v = model.velocity(cache, state, &x, &vec![t; bs])?.velocity;
        x = (x - (v * dt)?)?;
        if let Sampler::Sde { eta, .. } = sampler {
            let eps = gaussian(rng, x.dims(), x.device())?;
            x = (x + (&eps * (eta * dt.sqrt()))?)?;
            step_noise.push(eps);
        }
        chain.push(x.clone());
    }
    Ok(SampleOutput { actions: x, chain, times, step_noise })
}

/// Flow-matching errors for N noised copies of each action chunk against one cached prefix.
pub struct FlowMatchingLoss {
    /// [B·N, horizon, action_dim]: (v_θ(x_t, t) − (ε − a⁰))².
    pub per_element: Tensor,
    /// [B·N]: mean of `per_element` over the elements selected by the mask.
    pub per_sample: Tensor,
}

/// `actions` [B, H, A] (a⁰); `t` [B·N]; `noise` [B·N, H, A]: N = B·N / B copies per chunk, row r of the
/// copies belonging to chunk r / N. `element_mask` [H, A] in {0, 1} selects the elements that count
/// (padded action dims, unexecuted steps); `None` counts everything, as openpi does.
pub fn flow_matching_loss(
    model: &Pi0,
    cache: &PrefixCache,
    state: &Tensor,
    actions: &Tensor,
    t: &[f32],
    noise: &Tensor,
    element_mask: Option<&Tensor>,
) -> Result<FlowMatchingLoss> {
    let b = actions.dim(0)?;
    let bs = noise.dim(0)?;
    if bs % b != 0 || t.len() != bs || noise.dims()[1..] != actions.dims()[1..] {
        return Err(Error::Input(format!("noise {:?} / t [{}] must be N copies of actions {:?}", noise.dims(), t.len(), actions.dims())));
    }
    let a0 = repeat_rows(actions, bs / b)?;
    let tt = Tensor::from_slice(t, (bs, 1, 1), noise.device())?;
    let x_t = (noise.broadcast_mul(&tt)? + a0.broadcast_mul(&(1.0 - &tt)?)?)?;
    let u = (noise - &a0)?;
    let v = model.velocity(cache, state, &x_t, t)?.velocity;
    let per_element = (v - u)?.sqr()?;
    let per_sample = match element_mask {
        None => per_element.flatten_from(1)?.mean(D::Minus1)?,
        Some(m) => {
            let count = crate::host::scalar(&m.sum_all()?)? as f32;
            if count <= 0.0 {
                return Err(Error::Input("the element mask selects no element".into()));
            }
            (per_element.broadcast_mul(m)?.flatten_from(1)?.sum(D::Minus1)? / count as f64)?
        }
    };
    Ok(FlowMatchingLoss { per_element, per_sample })
}

/// π0's training noise level: `t = Beta(1.5, 1)·0.999 + 0.001` (density ∝ t^0.5, skewed towards noise).
pub fn sample_pi0_time(rng: &mut impl Rng, n: usize) -> Vec<f32> {
    let beta = rand_distr::Beta::new(1.5f64, 1.0).expect("valid Beta parameters");
    (0..n).map(|_| (beta.sample(rng) * 0.999 + 0.001) as f32).collect()
}

/// The behaviour-cloning loss as openpi's `compute_loss` draws it: one (t, ε) per chunk, mean over the
/// selected elements and the batch.
pub fn behaviour_cloning_loss(model: &Pi0, obs: &Observation, actions: &Tensor, element_mask: Option<&Tensor>, rng: &mut impl Rng) -> Result<Tensor> {
    let cache = model.prefix_cache(obs)?;
    let t = sample_pi0_time(rng, actions.dim(0)?);
    let noise = gaussian(rng, actions.dims(), actions.device())?;
    Ok(flow_matching_loss(model, &cache, &obs.state, actions, &t, &noise, element_mask)?.per_sample.mean_all()?)
}
