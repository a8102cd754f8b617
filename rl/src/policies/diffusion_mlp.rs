//! DPPO's Robomimic diffusion policy (irom-princeton/dppo `model/diffusion/{diffusion.py, diffusion_vpg.py,
//! mlp_diffusion.py}`; facts in `docs/dppo.md`): a DDPM over action chunks whose ε network is `DiffusionMLP`.
//!
//! `DiffusionMLP` is the network `policies/flow_mlp.rs` already builds (ReinFlow derived its FlowMLP from it):
//! input [noisy chunk (flattened), time embedding, state], a sinusoidal embedding of the time input with
//! Linear(td, 2td) → Mish → Linear(2td, td), DPPO's residual MLP with one pre-activation block, Mish. DPPO's
//! settings are `FlowMlpConfig { time_dim: 16, width: 512, blocks: 1, activation: Mish }` (Square and Transport
//! 32 / 1024); its time input is the integer denoising index k as a float, its output ε.
//!
//! Finetuning trains a copy of the network for the last K denoising steps (k < K, DPPO's `actor_ft`) while the
//! earlier steps (k ≥ K) run the frozen pretrained network (`actor`), whose output is detached here so that no
//! gradient can reach it whatever its tensors are.

use anyhow::{ensure, Result};
use candle_core::{Device, Tensor};
use rand::RngCore;
use robofft_model::ddpm::DdpmSchedule;
use robofft_model::flow::gaussian;
use robofft_model::Params;

pub use robofft_model::flow_mlp::FlowMlpConfig;

use super::flow_mlp::FlowMlpPolicy;

/// DPPO's noise clamp of every sampling step's standard normal draw (`randn_clip_value` in its finetuning
/// configs): a step never moves more than 3σ from its mean.
pub const RANDN_CLIP: f64 = 3.0;
/// DPPO's clamp of the predicted clean chunk (`denoised_clip_value`): the normalised action range.
pub const X0_CLIP: f64 = 1.0;

/// The architecture: the ε network, the number of denoising steps T and of finetuned steps K.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionMlpConfig {
    pub network: FlowMlpConfig,
    /// T (DPPO's Robomimic state runs: 20).
    pub denoising_steps: usize,
    /// K: the last K steps (k < K) are finetuned (DPPO: 10).
    pub ft_denoising_steps: usize,
}

impl DiffusionMlpConfig {
    /// DPPO's Robomimic state policy for a task of these widths (Lift and Can: time_dim 16, [512]×3).
    pub fn dppo(obs_dim: usize, action_horizon: usize, action_dim: usize, wide: bool) -> Self {
        let (time_dim, width) = if wide { (32, 1024) } else { (16, 512) };
        let network = FlowMlpConfig { obs_dim, action_horizon, action_dim, time_dim, width, blocks: 1, activation: super::flow_mlp::Activation::Mish };
        Self { network, denoising_steps: 20, ft_denoising_steps: 10 }
    }

    pub fn validate(&self) -> Result<()> {
        self.network.validate()?;
        ensure!(self.denoising_steps >= 1, "diffusion policy: denoising_steps = 0; it needs at least 1");
        ensure!(
            (1..=self.denoising_steps).contains(&self.ft_denoising_steps),
            "diffusion policy: ft_denoising_steps = {} must be in 1..={} (denoising_steps)",
            self.ft_denoising_steps,
            self.denoising_steps
        );
        Ok(())
    }
}

/// How a sampling chain draws its noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DdpmNoise {
    /// A finetuning rollout: every step's std floored at `floor` (DPPO's `min_sampling_denoising_std`, 0.1), the
    /// last included; draws clamped at ±3.
    Rollout { floor: f64 },
    /// Evaluation (DPPO's deterministic DDPM): std floored at 1e-3, none at the last step.
    Eval,
}

/// The policy: the finetuned ε network (θ), the frozen pretrained one, the schedule.
pub struct DiffusionMlpPolicy {
    pub cfg: DiffusionMlpConfig,
    pub schedule: DdpmSchedule,
    ft: FlowMlpPolicy,
    base: FlowMlpPolicy,
    device: Device,
}

/// A sampled chunk and the tail of its chain: x_K, x_{K−1}, …, x_0 (K + 1 chunks, the transitions PPO over the
/// finetuned steps needs; DPPO's `chains`).
pub struct DdpmSample {
    pub actions: Tensor,
    pub chain: Vec<Tensor>,
}

impl DiffusionMlpPolicy {
    /// `ft` are the finetuned network's tensors (θ; `Var`s when training), `base` the frozen pretrained ones.
    pub fn new(cfg: &DiffusionMlpConfig, ft: &Params, base: &Params, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let schedule = DdpmSchedule::cosine(cfg.denoising_steps)?;
        Ok(Self {
            cfg: cfg.clone(),
            schedule,
            ft: FlowMlpPolicy::new(&cfg.network, ft, device)?,
            base: FlowMlpPolicy::new(&cfg.network, base, device)?,
            device: device.clone(),
        })
    }

    /// ε at denoising index `k` for every row of `x` [B, H, A] given states [B, obs_dim]: the finetuned network
    /// for k < K, the frozen one (detached) for k ≥ K.
    pub fn eps(&self, state: &Tensor, x: &Tensor, k: usize) -> Result<Tensor> {
        ensure!(k < self.cfg.denoising_steps, "denoising index {k} ≥ denoising_steps = {}", self.cfg.denoising_steps);
        let t = vec![k as f32; x.dim(0)?];
        Ok(if k < self.cfg.ft_denoising_steps { self.ft.network(state, x, &t)?.0 } else { self.base.network(state, x, &t)?.0.detach() })
    }

    /// A DDPM chain from `x_t` (the initial noise, [B, H, A]) down to x_0 with draws from `rng`; returns the chunk
    /// and the chain's last K + 1 states. x̂0 is clamped to ±1 at every step (DPPO's default; its Robomimic
    /// configs set no final action clamp).
    pub fn sample(&self, state: &Tensor, x_t: &Tensor, noise: DdpmNoise, mut rng: &mut dyn RngCore) -> Result<DdpmSample> {
        let (t_steps, k_ft) = (self.cfg.denoising_steps, self.cfg.ft_denoising_steps);
        let mut x = x_t.clone();
        let mut chain = Vec::with_capacity(k_ft + 1);
        if k_ft == t_steps {
            chain.push(x.clone());
        }
        for k in (0..t_steps).rev() {
            let mean = self.schedule.ddpm_mean(k, &x, &self.eps(state, &x, k)?, Some(X0_CLIP))?;
            let std = match noise {
                DdpmNoise::Rollout { floor } => self.schedule.rollout_std(k, floor),
                DdpmNoise::Eval => self.schedule.eval_std(k),
            };
            x = if std > 0.0 { (mean + (gaussian(&mut rng, x.dims(), &self.device)?.clamp(-RANDN_CLIP, RANDN_CLIP)? * std)?)? } else { mean };
            if k <= k_ft {
                chain.push(x.clone());
            }
        }
        Ok(DdpmSample { actions: x, chain })
    }

    /// Elementwise log N(x_prev; μ_θ(x_k, k), σ²) of the transition k → k − 1 (DPPO's `get_logprobs`): σ the
    /// posterior's std floored at `std_floor` (its `min_logprob_denoising_std`, 0.1). k must be a finetuned step.
    pub fn transition_log_prob(&self, state: &Tensor, x_k: &Tensor, x_prev: &Tensor, k: usize, std_floor: f64) -> Result<Tensor> {
        ensure!(
            k < self.cfg.ft_denoising_steps,
            "transition at k = {k}: only the finetuned steps (k < {}) have a trained likelihood",
            self.cfg.ft_denoising_steps
        );
        let mean = self.schedule.ddpm_mean(k, x_k, &self.eps(state, x_k, k)?, Some(X0_CLIP))?;
        let std = Tensor::new(self.schedule.posterior_std(k).max(std_floor) as f32, &self.device)?.broadcast_as(mean.shape())?;
        crate::pi_rl::gaussian_log_prob(x_prev, &mean, &std)
    }

    /// The denoising score-matching error per element, (ε_θ(√ᾱ_k·a + √(1 − ᾱ_k)·ε, k) − ε)², for chunks
    /// `actions` [B, H, A], one index per row `k` (all finetuned: k < K) and noise `eps` [B, H, A]: DPPO's
    /// pretraining loss before its mean, and the matching error RoboFFT-D weights by Δλ̃.
    pub fn dsm_error(&self, state: &Tensor, actions: &Tensor, k: &[usize], eps: &Tensor) -> Result<Tensor> {
        let b = actions.dim(0)?;
        ensure!(k.len() == b && eps.dims() == actions.dims(), "dsm_error: {} indices and noise {:?} for chunks {:?}", k.len(), eps.dims(), actions.dims());
        ensure!(k.iter().all(|&k| k < self.cfg.ft_denoising_steps), "dsm_error: indices {k:?} must be finetuned steps (< {})", self.cfg.ft_denoising_steps);
        let (ca, ce): (Vec<f32>, Vec<f32>) = k.iter().map(|&k| self.schedule.forward_coefs(k)).map(|(a, e)| (a as f32, e as f32)).unzip();
        let col = |v: Vec<f32>| Tensor::from_vec(v, (b, 1, 1), &self.device);
        let x_k = (actions.broadcast_mul(&col(ca)?)? + eps.broadcast_mul(&col(ce)?)?)?;
        let t: Vec<f32> = k.iter().map(|&k| k as f32).collect();
        let (pred, _) = self.ft.network(state, &x_k, &t)?;
        Ok((pred - eps)?.sqr()?)
    }
}
