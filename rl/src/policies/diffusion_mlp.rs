//! DPPO's Robomimic diffusion policy (irom-princeton/dppo `model/diffusion/{diffusion.py, diffusion_vpg.py,
//! mlp_diffusion.py}`; facts in `docs/dppo.md`): a DDPM over action chunks whose ε network is `DiffusionMLP`.
//!
//! `DiffusionMLP` is the network `policies/flow_mlp.rs` already builds (ReinFlow derived its FlowMLP from it):
//! input [noisy chunk (flattened), time embedding, state], a sinusoidal embedding of the time input with
//! Linear(td, 2td) → Mish → Linear(2td, td), DPPO's residual MLP with one pre-activation block, Mish. DPPO's
//! settings are `FlowMlpConfig { time_dim: 16, width: 512, blocks: 1, activation: Mish }` (Square and Transport
//! 32 / 1024, Square with its state encoder `cond_mlp` [512, 64]); its time input is the integer denoising index k as a float, its output ε.
//!
//! Finetuning trains the network for the last K denoising steps (k < K, DPPO's `actor_ft`) while the earlier
//! steps (k ≥ K) run a frozen copy of the pretrained network (`actor`, the bundle's `base.` tensors, added by
//! [`PolicyArchitecture::prepare_finetuning`]), whose output is detached here so that no gradient can reach it
//! whatever its tensors are. Behaviour cloning has no frozen copy: one network for every step, as DPPO pretrains.
//!
//! Behind the model interface it is a policy of the diffusion family: `sample` runs DDPM (the `Ddpm` rollout
//! sampler with DPPO's std floor, or its deterministic-mode evaluation for `Ode`); `flow_matching_error` is
//! RoboFFT-D's weighted score matching on the finetuning grid, so the forward-process surrogate (`SurrogatePpo`)
//! is RoboFFT-D with this policy; [`DenoisingChain`] gives DPPO the chain and its transition likelihoods.

use crate::config::{RlConfig, TrainScope};
use crate::flow_policy::{Conditioning, DenoisingChain, FlowPolicy, PolicyArchitecture, PolicyFamily, Velocity};
use anyhow::{bail, ensure, Result};
use candle_core::{DType, Device, Tensor};
use rand::{Rng, RngCore};
use robofft_model::ddpm::{DdpmSchedule, DiffusionConfig};
use robofft_model::flow::{gaussian, Sampler};
use robofft_model::flow_mlp::{BundleConfig, BASE_PREFIX};
use robofft_model::{Observation, Params};

pub use robofft_model::flow_mlp::FlowMlpConfig;

use super::flow_mlp::FlowMlpPolicy;

/// DPPO's noise clamp of every sampling step's standard normal draw (`randn_clip_value` in its finetuning
/// configs): a step never moves more than 3σ from its mean.
pub const RANDN_CLIP: f64 = 3.0;
/// DPPO's clamp of the predicted clean chunk (`denoised_clip_value`): the normalised action range.
pub const X0_CLIP: f64 = 1.0;

/// The architecture: the ε network and the DDPM settings (T, K, RoboFFT-D's σ_min).
#[derive(Debug, Clone, PartialEq)]
pub struct DiffusionMlpConfig {
    pub network: FlowMlpConfig,
    pub diffusion: DiffusionConfig,
}

impl DiffusionMlpConfig {
    /// DPPO's Robomimic state policy of `task` ("lift", "can", "square", "transport") at these widths, as its
    /// `cfg/robomimic/finetune/<task>/ft_ppo_diffusion_mlp.yaml` has it: Lift and Can time_dim 16, [512]×3; Square
    /// and Transport 32, [1024]×3; Square's state first through its `cond_mlp_dims` [512, 64].
    pub fn dppo(task: &str, obs_dim: usize, action_horizon: usize, action_dim: usize) -> Self {
        let wide = matches!(task, "square" | "transport");
        let (time_dim, width) = if wide { (32, 1024) } else { (16, 512) };
        let cond_mlp = if task == "square" { vec![512, 64] } else { vec![] };
        let network =
            FlowMlpConfig { obs_dim, action_horizon, action_dim, time_dim, width, blocks: 1, activation: super::flow_mlp::Activation::Mish, cond_mlp };
        Self { network, diffusion: DiffusionConfig::dppo() }
    }

    /// The architecture of a diffusion MLP bundle; an error for a flow MLP bundle.
    pub fn of_bundle(b: &BundleConfig) -> Result<Self> {
        match &b.diffusion {
            Some(d) => Ok(Self { network: b.architecture.clone(), diffusion: d.clone() }),
            None => bail!("a flow MLP bundle has no diffusion settings"),
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.network.validate()?;
        self.diffusion.validate()?;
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

/// The policy: the finetuned ε network (θ), the frozen pretrained copy when finetuning, the schedule, and
/// RoboFFT-D's weight of each finetuned index.
pub struct DiffusionMlpPolicy {
    pub cfg: DiffusionMlpConfig,
    pub schedule: DdpmSchedule,
    ft: FlowMlpPolicy,
    base: Option<FlowMlpPolicy>,
    /// Δλ̃_k / 2 for k = 0..K.
    surrogate_weights: Vec<f64>,
    device: Device,
}

/// A sampled chunk and the tail of its chain: x_K, x_{K−1}, …, x_0 (K + 1 chunks, the transitions PPO over the
/// finetuned steps needs; DPPO's `chains`).
pub struct DdpmSample {
    pub actions: Tensor,
    pub chain: Vec<Tensor>,
}

impl DiffusionMlpPolicy {
    /// `params` hold the network (θ; `Var`s when training) and, when finetuning, its frozen copy under `base.`.
    pub fn new(cfg: &DiffusionMlpConfig, params: &Params, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let schedule = DdpmSchedule::cosine(cfg.diffusion.denoising_steps)?;
        let has_base = params.tensors().keys().any(|n| n.starts_with(BASE_PREFIX));
        let base = if has_base { Some(FlowMlpPolicy::with_prefix(&cfg.network, params, BASE_PREFIX, device)?) } else { None };
        Ok(Self {
            surrogate_weights: cfg.diffusion.surrogate_weights(&schedule)?,
            cfg: cfg.clone(),
            schedule,
            ft: FlowMlpPolicy::new(&cfg.network, params, device)?,
            base,
            device: device.clone(),
        })
    }

    fn steps(&self) -> (usize, usize) {
        (self.cfg.diffusion.denoising_steps, self.cfg.diffusion.ft_denoising_steps)
    }

    /// ε at denoising index `k` for every row of `x` [B, H, A] given states [B, obs_dim]: the finetuned network
    /// for k < K, the frozen copy (detached) for k ≥ K when there is one.
    pub fn eps(&self, state: &Tensor, x: &Tensor, k: usize) -> Result<Tensor> {
        let (t_steps, k_ft) = self.steps();
        ensure!(k < t_steps, "denoising index {k} ≥ denoising_steps = {t_steps}");
        let t = vec![k as f32; x.dim(0)?];
        Ok(match &self.base {
            Some(base) if k >= k_ft => base.network(state, x, &t)?.0.detach(),
            _ => self.ft.network(state, x, &t)?.0,
        })
    }

    /// A DDPM chain from `x_t` (the initial noise, [B, H, A]) down to x_0 with draws from `rng`; returns the chunk
    /// and the chain's last K + 1 states. x̂0 is clamped to ±1 at every step (DPPO's default; its Robomimic
    /// configs set no final action clamp).
    pub fn sample(&self, state: &Tensor, x_t: &Tensor, noise: DdpmNoise, mut rng: &mut dyn RngCore) -> Result<DdpmSample> {
        let (t_steps, k_ft) = self.steps();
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

    /// Deterministic DDIM (η = 0) from `x_t` on DPPO's uniform grid of `steps` points (noisiest first): the
    /// evaluation sampler of a bundle with `diffusion.eval_ddim_steps`. Grid points k ≥ K run the frozen copy, as
    /// in DDPM.
    pub fn sample_ddim(&self, state: &Tensor, x_t: &Tensor, steps: usize) -> Result<Tensor> {
        let grid = self.schedule.ddim_grid(steps)?;
        let mut x = x_t.clone();
        for (i, &k) in grid.iter().enumerate() {
            x = self.schedule.ddim_step(&grid, i, &x, &self.eps(state, &x, k)?, Some(X0_CLIP))?;
        }
        Ok(x)
    }

    /// Elementwise log N(x_prev; μ_θ(x_k, k), σ²) of the transition k → k − 1 (DPPO's `get_logprobs`): σ the
    /// posterior's std floored at `std_floor` (its `min_logprob_denoising_std`, 0.1). k must be a finetuned step.
    pub fn transition_log_prob(&self, state: &Tensor, x_k: &Tensor, x_prev: &Tensor, k: usize, std_floor: f64) -> Result<Tensor> {
        let k_ft = self.steps().1;
        ensure!(k < k_ft, "transition at k = {k}: only the finetuned steps (k < {k_ft}) have a trained likelihood");
        let mean = self.schedule.ddpm_mean(k, x_k, &self.eps(state, x_k, k)?, Some(X0_CLIP))?;
        let std = Tensor::new(self.schedule.posterior_std(k).max(std_floor) as f32, &self.device)?.broadcast_as(mean.shape())?;
        crate::pi_rl::gaussian_log_prob(x_prev, &mean, &std)
    }

    /// The denoising score-matching error per element, (ε_θ(√ᾱ_k·a + √(1 − ᾱ_k)·ε, k) − ε)², for chunks
    /// `actions` [B, H, A], one index per row `k` and noise `eps` [B, H, A], through the finetuned network: DPPO's
    /// pretraining loss before its mean, and the matching error RoboFFT-D weights by Δλ̃/2 (indices k < K).
    pub fn dsm_error(&self, state: &Tensor, actions: &Tensor, k: &[usize], eps: &Tensor) -> Result<Tensor> {
        let b = actions.dim(0)?;
        ensure!(k.len() == b && eps.dims() == actions.dims(), "dsm_error: {} indices and noise {:?} for chunks {:?}", k.len(), eps.dims(), actions.dims());
        let t_steps = self.steps().0;
        ensure!(k.iter().all(|&k| k < t_steps), "dsm_error: indices {k:?} must be below denoising_steps = {t_steps}");
        let (ca, ce): (Vec<f32>, Vec<f32>) = k.iter().map(|&k| self.schedule.forward_coefs(k)).map(|(a, e)| (a as f32, e as f32)).unzip();
        let col = |v: Vec<f32>| Tensor::from_vec(v, (b, 1, 1), &self.device);
        let x_k = (actions.broadcast_mul(&col(ca)?)? + eps.broadcast_mul(&col(ce)?)?)?;
        let t: Vec<f32> = k.iter().map(|&k| k as f32).collect();
        let (pred, _) = self.ft.network(state, &x_k, &t)?;
        Ok((pred - eps)?.sqr()?)
    }

    /// The finetuned index a surrogate draw's t ∈ (0, 1) stands for: ⌊t·K⌋, so t ~ U(0, 1) draws k uniformly on
    /// the DDPM finetuning grid {0, …, K−1}.
    pub fn surrogate_index(&self, t: f32) -> usize {
        let k_ft = self.steps().1;
        ((t.clamp(0.0, 1.0) * k_ft as f32) as usize).min(k_ft - 1)
    }

    /// RoboFFT-D's Δλ̃_k / 2 of each finetuned index.
    pub fn surrogate_weights(&self) -> &[f64] {
        &self.surrogate_weights
    }
}

impl FlowPolicy for DiffusionMlpPolicy {
    fn family(&self) -> PolicyFamily {
        PolicyFamily::Diffusion
    }
    fn denoising_chain(&self) -> Option<&dyn DenoisingChain> {
        Some(self)
    }
    fn device(&self) -> &Device {
        &self.device
    }
    fn action_horizon(&self) -> usize {
        self.cfg.network.action_horizon
    }
    fn action_dim(&self) -> usize {
        self.cfg.network.action_dim
    }
    /// No head reads action features (DPPO's critic reads the state): the state's width.
    fn feature_width(&self) -> usize {
        self.cfg.network.obs_dim
    }
    fn critic_width(&self) -> usize {
        self.cfg.network.obs_dim
    }
    fn cameras(&self) -> (usize, usize) {
        (0, 0)
    }
    /// The state is the whole conditioning (DPPO's Lift and Can set no cond_mlp).
    fn condition(&self, obs: &Observation) -> Result<Conditioning> {
        let (b, d) = obs.state.dims2()?;
        ensure!(d == self.cfg.network.obs_dim, "the diffusion MLP reads {}-D states, the observation has {d}", self.cfg.network.obs_dim);
        Ok(Conditioning::new(obs.state.clone(), b))
    }
    fn detach(&self, c: &Conditioning) -> Result<Conditioning> {
        Ok(Conditioning::new(c.get::<Tensor>()?.detach(), c.batch()))
    }
    fn velocity(&self, _c: &Conditioning, _state: &Tensor, _x_t: &Tensor, _t: &[f32]) -> Result<Velocity> {
        bail!("a diffusion policy has no velocity field: it pairs with the robofft (RoboFFT-D), fpo, drwr and dppo algorithms, not with a flow policy's chain objectives")
    }
    /// RoboFFT-D's weighted score matching of N noised copies of each chunk: row r's t picks its finetuned index
    /// k = ⌊t·K⌋, its noise is ε; the error (ε_θ(a^k, k) − ε)² carries the weight Δλ̃_k / 2.
    fn flow_matching_error(&self, c: &Conditioning, _state: &Tensor, actions: &Tensor, t: &[f32], noise: &Tensor) -> Result<Tensor> {
        let (b, bs) = (actions.dim(0)?, noise.dim(0)?);
        ensure!(
            b > 0 && bs % b == 0 && t.len() == bs && noise.dims()[1..] == actions.dims()[1..],
            "noise {:?} / t [{}] must be N copies of actions {:?}",
            noise.dims(),
            t.len(),
            actions.dims()
        );
        let s = robofft_model::pi0::repeat_rows(c.get::<Tensor>()?, bs / b)?;
        let a0 = robofft_model::pi0::repeat_rows(actions, bs / b)?;
        let k: Vec<usize> = t.iter().map(|&t| self.surrogate_index(t)).collect();
        let w: Vec<f32> = k.iter().map(|&k| self.surrogate_weights[k] as f32).collect();
        let e = self.dsm_error(&s, &a0, &k, noise)?;
        Ok(e.broadcast_mul(&Tensor::from_vec(w, (bs, 1, 1), &self.device)?)?)
    }
    /// `Ddpm`: the finetuning rollout (std floored at `min_std`); `Ode`: the evaluation sampler — DPPO's
    /// deterministic-mode DDPM over the policy's own T steps, or DDIM where the bundle sets `eval_ddim_steps`.
    fn sample(&self, c: &Conditioning, _state: &Tensor, noise: &Tensor, sampler: Sampler, rng: &mut dyn RngCore) -> Result<Tensor> {
        let s = c.get::<Tensor>()?;
        if let (Sampler::Ode { .. }, Some(steps)) = (sampler, self.cfg.diffusion.eval_ddim_steps) {
            return self.sample_ddim(s, noise, steps);
        }
        let mode = match sampler {
            Sampler::Ddpm { min_std } => DdpmNoise::Rollout { floor: min_std },
            Sampler::Ode { .. } => DdpmNoise::Eval,
            Sampler::Sde { .. } => {
                bail!("the SDE sampler is a flow policy's; a diffusion policy rolls out with rl.rollout.sampler = {{ ddpm = {{ min_std = 0.1 }} }}")
            }
        };
        Ok(self.sample(s, noise, mode, rng)?.actions)
    }
    /// DPPO's pretraining loss: k uniform on {0, …, T−1}, one (k, ε) per chunk, the squared ε error weighted by
    /// `weights` [H, A], summed per chunk and averaged over the batch.
    fn behaviour_cloning_loss(&self, obs: &Observation, actions: &Tensor, weights: &Tensor, mut rng: &mut dyn RngCore) -> Result<Tensor> {
        let (b, h, a) = actions.dims3()?;
        let t_steps = self.steps().0;
        let k: Vec<usize> = (0..b).map(|_| rng.random_range(0..t_steps)).collect();
        let noise = gaussian(&mut rng, &[b, h, a], &self.device)?;
        let e = self.dsm_error(&obs.state, actions, &k, &noise)?;
        Ok(e.broadcast_mul(weights)?.flatten_from(1)?.sum(1)?.mean_all()?)
    }
    fn with_params(&self, params: &Params) -> Result<Box<dyn FlowPolicy>> {
        Ok(Box::new(DiffusionMlpPolicy::new(&self.cfg, params, &self.device)?))
    }
    /// The state, detached (DPPO's `CriticObs`).
    fn critic_features(&self, c: &Conditioning, _state: &Tensor) -> Result<Tensor> {
        Ok(c.get::<Tensor>()?.detach())
    }
    fn conditioning_rows(&self, c: &Conditioning, dtype: DType) -> Result<Option<Vec<Conditioning>>> {
        super::flow_mlp::state_rows(c, dtype).map(Some)
    }
    fn stack_conditioning(&self, rows: &[&Conditioning]) -> Result<Conditioning> {
        super::flow_mlp::stack_state_rows(rows)
    }
    fn conditioning_row_bytes(&self, dtype: DType) -> usize {
        self.cfg.network.obs_dim * dtype.size_in_bytes()
    }
}

impl DenoisingChain for DiffusionMlpPolicy {
    fn finetuned_steps(&self) -> usize {
        self.steps().1
    }
    fn sample_chain(&self, c: &Conditioning, noise: &Tensor, min_std: f64, rng: &mut dyn RngCore) -> Result<(Tensor, Vec<Tensor>)> {
        let s = self.sample(c.get::<Tensor>()?, noise, DdpmNoise::Rollout { floor: min_std }, rng)?;
        Ok((s.actions, s.chain))
    }
    /// All K transitions in one pass of the network: the chain's states x_K … x_1 stacked as rows, each at its
    /// own index k = K−1 … 0.
    fn chain_log_prob(&self, c: &Conditioning, chain: &[Tensor], std_floor: f64) -> Result<Tensor> {
        let k_ft = self.steps().1;
        ensure!(chain.len() == k_ft + 1, "a chain of {} states for {k_ft} finetuned steps (K + 1 = {})", chain.len(), k_ft + 1);
        let (b, h, a) = chain[0].dims3()?;
        let s = c.get::<Tensor>()?;
        // Row block i is transition i: x_{K−i} at index k = K−1−i → x_{K−i−1}.
        let x_k = Tensor::cat(&chain[..k_ft], 0)?;
        let x_prev = Tensor::cat(&chain[1..], 0)?;
        let states = Tensor::cat(&vec![s.clone(); k_ft], 0)?;
        let ks: Vec<usize> = (0..k_ft).flat_map(|i| std::iter::repeat_n(k_ft - 1 - i, b)).collect();
        let t: Vec<f32> = ks.iter().map(|&k| k as f32).collect();
        let (eps, _) = self.ft.network(&states, &x_k, &t)?;
        let col = |f: &dyn Fn(usize) -> f64| Tensor::from_vec(ks.iter().map(|&k| f(k) as f32).collect::<Vec<f32>>(), (ks.len(), 1, 1), &self.device);
        // The posterior mean of each row at its own k (ddpm_mean row by row, as one batched expression).
        let (ra, rm) = (col(&|k| self.schedule.x0_coefs(k).0)?, col(&|k| self.schedule.x0_coefs(k).1)?);
        let x0 = (x_k.broadcast_mul(&ra)? - eps.broadcast_mul(&rm)?)?.clamp(-X0_CLIP, X0_CLIP)?;
        let (c0, ck) = (col(&|k| self.schedule.posterior(k).mu_x0)?, col(&|k| self.schedule.posterior(k).mu_xk)?);
        let mean = (x0.broadcast_mul(&c0)? + x_k.broadcast_mul(&ck)?)?;
        let std = col(&|k| self.schedule.posterior_std(k).max(std_floor))?.broadcast_as(mean.shape())?;
        let lp = crate::pi_rl::gaussian_log_prob(&x_prev, &mean, &std)?;
        Ok(lp.reshape((k_ft, b, h, a))?.transpose(0, 1)?.contiguous()?)
    }
}

impl PolicyArchitecture for BundleConfig {
    fn action_horizon(&self) -> usize {
        self.architecture.action_horizon
    }
    fn build(&self, params: &Params, device: &Device) -> Result<Box<dyn FlowPolicy>> {
        match &self.diffusion {
            None => self.architecture.build(params, device),
            Some(_) => Ok(Box::new(DiffusionMlpPolicy::new(&DiffusionMlpConfig::of_bundle(self)?, params, device)?)),
        }
    }
    /// The flow MLP trains all of it; the diffusion MLP all but its frozen pretrained copy (DPPO trains
    /// `actor_ft` only).
    fn trains(&self, scope: TrainScope, name: &str) -> bool {
        scope != TrainScope::Lora && !(self.diffusion.is_some() && name.starts_with(BASE_PREFIX))
    }
    fn add_lora(&self, params: &mut Params, cfg: &RlConfig, seed: u64, device: &Device) -> Result<()> {
        self.architecture.add_lora(params, cfg, seed, device)
    }
    /// A diffusion policy finetunes a copy: the frozen pretrained network under `base.` (kept when the bundle
    /// already has one: a finetuned policy finetuned further keeps its original early steps).
    fn prepare_finetuning(&self, params: &mut Params) -> Result<()> {
        if self.diffusion.is_none() || params.tensors().keys().any(|n| n.starts_with(BASE_PREFIX)) {
            return Ok(());
        }
        let copies: std::collections::HashMap<String, Tensor> =
            params.tensors().iter().map(|(n, t)| Ok((format!("{BASE_PREFIX}{n}"), t.detach().copy()?))).collect::<Result<_>>()?;
        params.extend(copies);
        Ok(())
    }
}
