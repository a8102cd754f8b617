//! The model interface a flow policy offers to whoever samples or trains it: what rollout, critic, objectives
//! and the evaluation actor need, so that neither the RL crate nor the evaluation loop names a concrete model.
//! A policy conditions on an observation once (π0: the prefix KV cache of images, prompt and state), then gives
//! the velocity v_θ(x_t, t | o) of any number of noised action chunks against that conditioning, with the
//! hidden features the critic and the Flow-Noise head read. It lives here, below the RL crate, so that a
//! loaded bundle's evaluation actor (`actor.rs`) and the trainer's are one. π0 / π0.5 implement it in `pi0_flow.rs`;
//! how a family is built and trained (`PolicyArchitecture`) stays in the RL crate.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::RngCore;
use robofft_model::flow::Sampler;
use robofft_model::{Observation, Params};
use std::any::Any;
use std::sync::Arc;

/// An observation batch's conditioning (π0: its prefix cache), opaque to the RL code: only the policy that
/// made it reads it. Cloning shares the tensors (candle tensors are reference-counted).
#[derive(Clone)]
pub struct Conditioning {
    inner: Arc<dyn Any + Send + Sync>,
    batch: usize,
}

impl std::fmt::Debug for Conditioning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Conditioning({} rows)", self.batch)
    }
}

impl Conditioning {
    /// Wraps a policy's own conditioning of `batch` observations.
    pub fn new<T: Any + Send + Sync>(inner: T, batch: usize) -> Self {
        Self { inner: Arc::new(inner), batch }
    }
    /// Number of observations it conditions on.
    pub fn batch(&self) -> usize {
        self.batch
    }
    /// The policy's own conditioning; an error when it was made by a policy of another family.
    pub fn get<T: Any>(&self) -> Result<&T> {
        self.inner
            .downcast_ref::<T>()
            .with_context(|| format!("a conditioning of another policy family was given where {} was expected", std::any::type_name::<T>()))
    }
}

/// What the policy's velocity field produced for a batch of noised chunks.
pub struct Velocity {
    /// [B_s, horizon, action_dim]: v_θ(x_t, t | o).
    pub velocity: Tensor,
    /// [B_s, horizon, feature_width]: the per-action-step hidden features (input of the critic and noise head).
    pub action_hidden: Tensor,
}

/// Which generative family a policy is: what its samplers and likelihoods are, and so which objectives and
/// rollout samplers a run may pair with it (checked before any simulator starts).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyFamily {
    /// Rectified flow: a velocity field, Euler ODE / SDE samplers (π0, π0.5, the flow MLPs).
    Flow,
    /// DDPM with ε-prediction: a chain of Gaussian denoising transitions (the diffusion MLP).
    Diffusion,
}

impl PolicyFamily {
    pub fn name(self) -> &'static str {
        match self {
            PolicyFamily::Flow => "flow",
            PolicyFamily::Diffusion => "diffusion",
        }
    }
}

/// A diffusion policy's chain of Gaussian denoising transitions, what PPO over the chain (DPPO) needs: the chain's
/// finetuned tail as the rollout records it, and each transition's likelihood under θ.
pub trait DenoisingChain {
    /// K: the finetuned transitions x_K → … → x_0.
    fn finetuned_steps(&self) -> usize;
    /// Rollout chunks a⁰ from the initial noise `noise` [B, H, A], every step's std floored at `min_std`, with the
    /// chain's last K + 1 states (x_K first, x_0 = a⁰ last).
    fn sample_chain(&self, c: &Conditioning, noise: &Tensor, min_std: f64, rng: &mut dyn RngCore) -> Result<(Tensor, Vec<Tensor>)>;
    /// The elementwise log-likelihood of each recorded transition under θ, [B, K, H, A] (transition i is x_{K−i} →
    /// x_{K−i−1}), its std floored at `std_floor`; θ's graph kept.
    fn chain_log_prob(&self, c: &Conditioning, chain: &[Tensor], std_floor: f64) -> Result<Tensor>;
}

/// A flow policy π_θ(a⁰ | o) as rollout, critic and objectives use it.
pub trait FlowPolicy: Send + Sync {
    /// The generative family (flow unless the policy says otherwise).
    fn family(&self) -> PolicyFamily {
        PolicyFamily::Flow
    }
    /// The denoising chain of a diffusion policy; `None` for a flow policy.
    fn denoising_chain(&self) -> Option<&dyn DenoisingChain> {
        None
    }
    fn device(&self) -> &Device;
    /// H: steps per action chunk.
    fn action_horizon(&self) -> usize;
    /// A: the (padded) action width of the model.
    fn action_dim(&self) -> usize;
    /// Width of `Velocity::action_hidden` (the noise head's input, and by default the critic's).
    fn feature_width(&self) -> usize;
    /// Width of [`FlowPolicy::critic_features`] (the value head's input).
    fn critic_width(&self) -> usize {
        self.feature_width()
    }
    /// (camera slots, image side) of the observations it takes; the built-in task renders to them.
    fn cameras(&self) -> (usize, usize);
    /// The conditioning of a batch of pre-processed observations, with θ's graph.
    fn condition(&self, obs: &Observation) -> Result<Conditioning>;
    /// The same conditioning cut from the graph (a frozen prefix).
    fn detach(&self, c: &Conditioning) -> Result<Conditioning>;
    /// v_θ(x_t, t | o) for `x_t` [B_s, H, A] with B_s a multiple of the conditioning's batch (row r against
    /// observation r / (B_s / B)); `t` one flow time per row.
    fn velocity(&self, c: &Conditioning, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Velocity>;
    /// The per-element flow-matching error (v_θ(x_t, t) − (ε − a⁰))², [B·N, H, A], of N noised copies of each
    /// chunk `actions` [B, H, A] at times `t` [B·N] with noises `noise` [B·N, H, A]. A diffusion policy gives its
    /// own matching error here, RoboFFT-D's weighted score matching (t ∈ (0, 1) picks the finetuned index), so the
    /// forward-process surrogate is one objective over both families.
    fn flow_matching_error(&self, c: &Conditioning, state: &Tensor, actions: &Tensor, t: &[f32], noise: &Tensor) -> Result<Tensor>;
    /// Integrates the flow from `noise` with `sampler`: the chunks a⁰ [B, H, A].
    fn sample(&self, c: &Conditioning, state: &Tensor, noise: &Tensor, sampler: Sampler, rng: &mut dyn RngCore) -> Result<Tensor>;
    /// Behaviour cloning's loss on a batch of demonstrations: the flow-matching error at the policy's own
    /// training noise levels (π0: t ~ Beta(1.5, 1), one (t, ε) per chunk), weighted by `weights` [H, A],
    /// summed per chunk and averaged over the batch. Keeps θ's graph (prefix included).
    fn behaviour_cloning_loss(&self, obs: &Observation, actions: &Tensor, weights: &Tensor, rng: &mut dyn RngCore) -> Result<Tensor>;
    /// The same architecture with other weights (θ_old from a snapshot of θ).
    fn with_params(&self, params: &Params) -> Result<Box<dyn FlowPolicy>>;

    /// Each observation's row of a detached conditioning, stored in `dtype` (f32, or bf16 for half the bytes),
    /// to keep beside its rollout sample so that the update reads it instead of conditioning again
    /// (`rl.update.prefix_cache`). The rows may share the batch's storage (views). `None`: this policy's
    /// conditioning cannot be kept, and the update recomputes it.
    fn conditioning_rows(&self, _c: &Conditioning, _dtype: DType) -> Result<Option<Vec<Conditioning>>> {
        Ok(None)
    }
    /// Kept rows as one conditioning of their batch, in their order, in f32 (a micro-batch's: only its rows are
    /// copied).
    fn stack_conditioning(&self, _rows: &[&Conditioning]) -> Result<Conditioning> {
        anyhow::bail!("this policy keeps no conditioning rows to stack")
    }
    /// Bytes one kept row of an observation takes in `dtype` (0 when rows cannot be kept).
    fn conditioning_row_bytes(&self, _dtype: DType) -> usize {
        0
    }

    /// Detached critic input for each observation: the action-step features, averaged, at a fixed query
    /// (x = 0, t = 1), so that V depends on the observation only.
    fn critic_features(&self, c: &Conditioning, state: &Tensor) -> Result<Tensor> {
        let b = c.batch();
        let x = Tensor::zeros((b, self.action_horizon(), self.action_dim()), candle_core::DType::F32, self.device())?;
        let out = self.velocity(c, state, &x, &vec![1.0; b])?;
        Ok(out.action_hidden.mean(1)?.detach())
    }
}

/// The flow-matching error of [`FlowPolicy::flow_matching_error`] computed through the policy's own `velocity`, for
/// a family whose velocity is its whole network (the state MLPs): x_t = t·ε + (1 − t)·a⁰ of N copies of each chunk,
/// against the target ε − a⁰.
pub fn flow_matching_error_via_velocity(p: &dyn FlowPolicy, c: &Conditioning, state: &Tensor, actions: &Tensor, t: &[f32], noise: &Tensor) -> Result<Tensor> {
    let (b, bs) = (actions.dim(0)?, noise.dim(0)?);
    anyhow::ensure!(
        bs % b == 0 && t.len() == bs && noise.dims()[1..] == actions.dims()[1..],
        "noise {:?} / t [{}] must be N copies of actions {:?}",
        noise.dims(),
        t.len(),
        actions.dims()
    );
    let a0 = robofft_model::pi0::repeat_rows(actions, bs / b)?;
    let tt = Tensor::from_slice(t, (bs, 1, 1), noise.device())?;
    let x_t = (noise.broadcast_mul(&tt)? + a0.broadcast_mul(&(1.0 - &tt)?)?)?;
    let v = p.velocity(c, state, &x_t, t)?.velocity;
    Ok((v - (noise - &a0)?)?.sqr()?)
}

/// Euler integration of the policy's velocity from `noise` at t = 1 down to t = 0 on `sampler`'s grid: the ODE, or
/// the paper's SDE (η·√δ Gaussian noise after each step).
pub fn euler_sample(p: &dyn FlowPolicy, c: &Conditioning, state: &Tensor, noise: &Tensor, sampler: Sampler, mut rng: &mut dyn RngCore) -> Result<Tensor> {
    anyhow::ensure!(!matches!(sampler, Sampler::Ddpm { .. }), "the DDPM sampler is a diffusion policy's; this is a flow policy (use the ODE or SDE sampler)");
    let steps = sampler.steps();
    anyhow::ensure!(steps > 0, "the sampler needs at least one step");
    let dt = 1.0 / steps as f64;
    let mut x = noise.clone();
    let bs = x.dim(0)?;
    for t in robofft_model::flow::time_grid(steps) {
        let v = p.velocity(c, state, &x, &vec![t; bs])?.velocity;
        x = (x - (v * dt)?)?;
        if let Sampler::Sde { eta, .. } = sampler {
            x = (&x + (robofft_model::flow::gaussian(&mut rng, x.dims(), x.device())? * (eta * dt.sqrt()))?)?;
        }
    }
    Ok(x)
}
