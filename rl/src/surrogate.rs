//! RoboFFT's forward-process surrogate (paper §4.2–4.3): the Monte-Carlo flow-matching loss of the rollout
//! chunk a⁰ stands in for −log π(a⁰|o).
//!
//! For each sample, N_mc pairs (t_i, ε_i) are drawn once per iteration (or per epoch, `rl.surrogate.redraw`)
//! and shared by θ, θ_old and the frozen reference, so that their losses differ only through the parameters:
//!   L_θ = (1/N_mc) Σ_i Σ_h (1/|dims|) Σ_d (v_θ(x_{t_i}, t_i, o) − (ε_i − a⁰))²_{h,d}
//! over the executed steps h and the environment's action dims d (normalised per action dimension, summed
//! over the horizon, so the scale does not grow with the action width);
//!   surrogate_log_ratio s = α_ratio·(L_old − L_θ),  ρ = exp(s);
//!   KL(π_θ‖π_ref) from log π ≈ −α·L on the same (t_i, ε_i): k3 = e^d − d − 1 with d = α(L_θ − L_ref).

use crate::config::{KlEstimator, TimeSampling};
use crate::flow_policy::{Conditioning, FlowPolicy};
use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use robofft_model::flow::{gaussian, time_grid};

/// The shared Monte-Carlo draws of one minibatch: N_mc noise levels and noises per chunk.
pub struct McDraws {
    pub n_mc: usize,
    /// [B·N_mc], row r belongs to chunk r / N_mc.
    pub t: Vec<f32>,
    /// [B·N_mc, H, A].
    pub noise: Tensor,
}

/// `n` flow times drawn as `sampling` says.
fn draw_times(rng: &mut impl Rng, n: usize, sampling: TimeSampling) -> Vec<f32> {
    match sampling {
        // Kept off the exact end points, where the target or the input degenerates.
        TimeSampling::Uniform => (0..n).map(|_| rng.random_range(0.001f32..0.999)).collect(),
        TimeSampling::Grid { steps } => {
            let grid = time_grid(steps);
            (0..n).map(|_| grid[rng.random_range(0..grid.len())]).collect()
        }
    }
}

impl McDraws {
    pub fn sample(rng: &mut impl Rng, batch: usize, n_mc: usize, horizon: usize, action_dim: usize, sampling: TimeSampling, device: &Device) -> Result<Self> {
        let t = draw_times(rng, batch * n_mc, sampling);
        Ok(Self { n_mc, t, noise: gaussian(rng, &[batch * n_mc, horizon, action_dim], device)? })
    }

    /// The draws of chunks that each own a seed: chunk j's N_mc pairs come from its seed alone, so the same
    /// seed gives the same (t_i, ε_i) in every epoch and in any micro-batch it lands in (the per-iteration
    /// draws of `rl.surrogate.redraw = "per_iteration"`, without storing N_mc noises per rollout sample).
    pub fn from_seeds(seeds: &[u64], n_mc: usize, horizon: usize, action_dim: usize, sampling: TimeSampling, device: &Device) -> Result<Self> {
        let per_chunk = n_mc * horizon * action_dim;
        let (mut t, mut noise) = (Vec::with_capacity(seeds.len() * n_mc), Vec::with_capacity(seeds.len() * per_chunk));
        for &seed in seeds {
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            t.extend(draw_times(&mut rng, n_mc, sampling));
            noise.extend((0..per_chunk).map(|_| -> f32 { StandardNormal.sample(&mut rng) }));
        }
        Ok(Self { n_mc, t, noise: Tensor::from_vec(noise, (seeds.len() * n_mc, horizon, action_dim), device)? })
    }
}

/// L_old and L_ref of a micro-batch's chunks ([B] each): computed once per iteration on its fixed draws and
/// reused by every later epoch, which then pays only θ's forward and backward.
#[derive(Clone)]
pub struct FrozenLosses {
    pub l_old: Tensor,
    /// Present when the KL term is on (β > 0).
    pub l_ref: Option<Tensor>,
}

/// Weights over [H, A] that select the counted elements: 1/|dims| on the first `steps` rows and `dims`
/// columns, 0 elsewhere.
pub fn element_weights(horizon: usize, action_dim: usize, steps: usize, dims: usize, device: &Device) -> Result<Tensor> {
    let mut w = vec![0f32; horizon * action_dim];
    for h in 0..steps.min(horizon) {
        for d in 0..dims.min(action_dim) {
            w[h * action_dim + d] = 1.0 / dims as f32;
        }
    }
    Ok(Tensor::from_vec(w, (horizon, action_dim), device)?)
}

/// L(a⁰, o) per chunk, [B]: the weighted per-element loss summed, averaged over the N_mc copies.
pub fn surrogate_loss(model: &dyn FlowPolicy, cache: &Conditioning, state: &Tensor, actions: &Tensor, draws: &McDraws, weights: &Tensor) -> Result<Tensor> {
    let per_element = model.flow_matching_error(cache, state, actions, &draws.t, &draws.noise)?;
    let per_copy = per_element.broadcast_mul(weights)?.flatten_from(1)?.sum(1)?; // [B·N]
    let b = actions.dim(0)?;
    Ok(per_copy.reshape((b, draws.n_mc))?.mean(1)?)
}

/// s = α·(L_old − L_θ), optionally clamped to ±c with a straight-through gradient (FPO++): the forward value
/// is clamped, the gradient is that of the unclamped s.
pub fn surrogate_log_ratio(loss_old: &Tensor, loss_theta: &Tensor, alpha: f64, clamp: Option<f64>) -> Result<Tensor> {
    let s = ((loss_old - loss_theta)? * alpha)?;
    Ok(match clamp {
        None => s,
        Some(c) => {
            let clamped = s.clamp(-c, c)?;
            (&s + (clamped - &s)?.detach())?
        }
    })
}

/// KL(π_θ ‖ π_ref) per sample from surrogate log-likelihoods log π ≈ −α·L.
pub fn kl_to_reference(loss_theta: &Tensor, loss_ref: &Tensor, alpha: f64, estimator: KlEstimator) -> Result<Tensor> {
    Ok(match estimator {
        // log π_θ − log π_ref
        KlEstimator::K1 => ((loss_ref - loss_theta)? * alpha)?,
        // r = π_ref/π_θ, k3 = (r − 1) − log r ≥ 0, clamped as RLinf's low_var_kl does.
        KlEstimator::K3 => {
            let d = ((loss_theta - loss_ref)? * alpha)?.clamp(-20.0, 20.0)?;
            ((d.exp()? - &d)? - 1.0)?.clamp(-10.0, 10.0)?
        }
    })
}
