//! The Robomimic state policy of ReinFlow's and RoboFFT-F's experiments: ReinFlow's `FlowMLP`
//! (ReinFlow/ReinFlow `model/flow/mlp_flow.py`, config `cfg/robomimic/finetune/transport/ft_ppo_reflow_mlp.yaml`:
//! time_dim 32, mlp_dims [1024, 1024, 1024], ReLU, residual_style true).
//!
//! Its velocity is one residual MLP of [noisy chunk (flattened), time embedding, state]:
//! - time embedding: sinusoidal features of the flow time (32: sin, cos of t·f_i, f_i = 10000^(−i/(16−1))), then
//!   Linear(32, 64) → Mish → Linear(64, 32);
//! - (DPPO's Square only: the state through its `cond_mlp` encoder, Linear → Mish → Linear, first;)
//! - DPPO's `ResidualMLP` over dims [in, w, …, w, out]: Linear(in, w), then pre-activation blocks
//!   x + L2(act(L1(act(x)))), then Linear(w, out) (no activation after the first Linear or before the last; only
//!   the first, second and last dims count, and [1024]×3 is ONE block: 4 linear layers in all).
//!
//! ReinFlow's flow runs from noise at t = 0 to data at t = 1 (x_t = t·a + (1 − t)·ε, v = a − ε); robofft's model
//! interface is π0's (x_t = t·ε + (1 − t)·a, v = ε − a, sampled from t = 1 down to 0). The two are one flow under
//! t ↦ 1 − t and v ↦ −v, so this file feeds the network 1 − t and negates its output: the network is exactly
//! ReinFlow's, and robofft's 10-step Euler grid t = 1, 0.9, …, 0.1 is ReinFlow's corrected grid linspace(0, 1 − dt).
//! Sampled chunks are clamped to [−1, 1], the range of the min-max normalised actions (ReinFlow's last step does).
//!
//! Features for the heads: the critic reads the (normalised) state, as ReinFlow's `CriticObs` and DPPO's critic
//! do; the noise head reads [time embedding, state] — ReinFlow's exploration-noise input — per action step.

use crate::config::{RlConfig, TrainScope};
use crate::flow_policy::{euler_sample, flow_matching_error_via_velocity, Conditioning, FlowPolicy, PolicyArchitecture, Velocity};
use anyhow::{bail, ensure, Result};
use candle_core::{DType, Device, Module, Tensor};
use rand::{Rng, RngCore};
use robofft_model::flow::{gaussian, Sampler};
pub use robofft_model::flow_mlp::{Activation, FlowMlpConfig};
use robofft_model::layers::Linear;
use robofft_model::{Observation, Params};

/// mish(x) = x·tanh(softplus(x)), softplus written as max(x, 0) + log(1 + e^−|x|) so that it neither overflows
/// nor loses precision, from ops that all have a backward.
pub fn mish(x: &Tensor) -> Result<Tensor> {
    let softplus = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    Ok((x * softplus.tanh()?)?)
}

fn activate(a: Activation, x: &Tensor) -> Result<Tensor> {
    match a {
        Activation::Relu => Ok(x.relu()?),
        Activation::Mish => mish(x),
    }
}

/// ReinFlow's `SinusoidalPosEmb`: [sin(t·f_i), cos(t·f_i)] with f_i = exp(−i·ln(10000)/(half − 1)), [B, n].
pub fn sinusoidal(t: &[f32], n: usize, device: &Device) -> Result<Tensor> {
    let half = n / 2;
    let scale = (10000f64).ln() / (half as f64 - 1.0);
    let mut out = Vec::with_capacity(t.len() * n);
    for &t in t {
        let (s, c): (Vec<f32>, Vec<f32>) = (0..half).map(|i| (t as f64) * (-(i as f64) * scale).exp()).map(|a| (a.sin() as f32, a.cos() as f32)).unzip();
        out.extend(s);
        out.extend(c);
    }
    Ok(Tensor::from_vec(out, (t.len(), n), device)?)
}

/// The kept rows of a state policy's conditioning (the state itself), one per observation, in `dtype`.
pub(crate) fn state_rows(c: &Conditioning, dtype: DType) -> Result<Vec<Conditioning>> {
    let s = c.get::<Tensor>()?.detach().to_dtype(dtype)?;
    Ok((0..c.batch()).map(|i| s.narrow(0, i, 1).map(|r| Conditioning::new(r, 1))).collect::<candle_core::Result<Vec<_>>>()?)
}

/// Kept state rows as one conditioning of their batch, in f32.
pub(crate) fn stack_state_rows(rows: &[&Conditioning]) -> Result<Conditioning> {
    let r: Vec<Tensor> = rows.iter().map(|c| c.get::<Tensor>().cloned()).collect::<Result<_>>()?;
    Ok(Conditioning::new(Tensor::cat(&r, 0)?.to_dtype(DType::F32)?, rows.len()))
}

/// The flow MLP with its weights.
pub struct FlowMlpPolicy {
    pub cfg: FlowMlpConfig,
    time: [Linear; 2],
    /// DPPO's state encoder (`cond_mlp`), empty where the config has none.
    cond: Vec<Linear>,
    input: Linear,
    blocks: Vec<[Linear; 2]>,
    output: Linear,
    device: Device,
}

impl FlowMlpPolicy {
    pub fn new(cfg: &FlowMlpConfig, params: &Params, device: &Device) -> Result<Self> {
        Self::with_prefix(cfg, params, "", device)
    }

    /// The network whose tensors are named `{prefix}flow_mlp.…` (the diffusion policy's frozen copy: `base.`).
    pub fn with_prefix(cfg: &FlowMlpConfig, params: &Params, prefix: &str, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let root = params.root().pp(format!("{prefix}{}", robofft_model::flow_mlp::ROOT));
        let mut lin = cfg.layers().into_iter().map(|(name, i, o)| root.linear(&name, i, o, true)).collect::<candle_core::Result<Vec<_>>>()?.into_iter();
        let mut next = || lin.next().expect("one layer per name");
        let time = [next(), next()];
        let cond = cfg.cond_mlp.iter().map(|_| next()).collect();
        let input = next();
        let blocks = (0..cfg.blocks).map(|_| [next(), next()]).collect();
        let output = next();
        Ok(Self { cfg: cfg.clone(), time, cond, input, blocks, output, device: device.clone() })
    }

    /// ReinFlow's time embedding of its own flow times `t_rf`, [B, time_dim].
    fn time_embedding(&self, t_rf: &[f32]) -> Result<Tensor> {
        let s = sinusoidal(t_rf, self.cfg.time_dim, &self.device)?;
        Ok(self.time[1].forward(&mish(&self.time[0].forward(&s)?)?)?)
    }

    /// The network's own output at its own time input `t_rf` for states `state` [B, obs_dim] and chunks `x`
    /// [B, H, A], and its time embedding [B, time_dim]: ReinFlow's velocity toward data at its flow times, or —
    /// the same network as DPPO's `DiffusionMLP` (`policies/diffusion_mlp.rs`) — the noise ε at denoising indices.
    pub fn network(&self, state: &Tensor, x: &Tensor, t_rf: &[f32]) -> Result<(Tensor, Tensor)> {
        let bs = x.dim(0)?;
        let temb = self.time_embedding(t_rf)?;
        let mut state = state.clone();
        for (i, l) in self.cond.iter().enumerate() {
            state = l.forward(&state)?;
            if i + 1 < self.cond.len() {
                state = activate(self.cfg.activation, &state)?;
            }
        }
        let feat = Tensor::cat(&[&x.reshape((bs, self.cfg.chunk()))?, &temb, &state], 1)?;
        let mut z = self.input.forward(&feat)?;
        for [l1, l2] in &self.blocks {
            let act = self.cfg.activation;
            z = (l2.forward(&activate(act, &l1.forward(&activate(act, &z)?)?)?)? + &z)?;
        }
        let v = self.output.forward(&z)?.reshape((bs, self.cfg.action_horizon, self.cfg.action_dim))?;
        Ok((v, temb))
    }
}

impl FlowPolicy for FlowMlpPolicy {
    fn device(&self) -> &Device {
        &self.device
    }
    fn action_horizon(&self) -> usize {
        self.cfg.action_horizon
    }
    fn action_dim(&self) -> usize {
        self.cfg.action_dim
    }
    /// [time embedding, state]: ReinFlow's exploration-noise input.
    fn feature_width(&self) -> usize {
        self.cfg.time_dim + self.cfg.obs_dim
    }
    fn critic_width(&self) -> usize {
        self.cfg.obs_dim
    }
    fn cameras(&self) -> (usize, usize) {
        (0, 0)
    }
    /// The state is the whole conditioning (no encoder: ReinFlow's configs set no cond_mlp).
    fn condition(&self, obs: &Observation) -> Result<Conditioning> {
        let (b, d) = obs.state.dims2()?;
        ensure!(d == self.cfg.obs_dim, "the flow MLP reads {}-D states, the observation has {d}", self.cfg.obs_dim);
        Ok(Conditioning::new(obs.state.clone(), b))
    }
    fn detach(&self, c: &Conditioning) -> Result<Conditioning> {
        Ok(Conditioning::new(c.get::<Tensor>()?.detach(), c.batch()))
    }
    fn velocity(&self, c: &Conditioning, _state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Velocity> {
        let s = c.get::<Tensor>()?;
        let (b, bs) = (c.batch(), x_t.dim(0)?);
        ensure!(b > 0 && bs % b == 0 && t.len() == bs, "flow MLP: {bs} chunks / {} times against {b} observations", t.len());
        let s = robofft_model::pi0::repeat_rows(s, bs / b)?;
        let t_rf: Vec<f32> = t.iter().map(|t| 1.0 - t).collect();
        let (v, temb) = self.network(&s, x_t, &t_rf)?;
        let (h, w) = (self.cfg.action_horizon, self.feature_width());
        let action_hidden = Tensor::cat(&[&temb.detach(), &s.detach()], 1)?.unsqueeze(1)?.broadcast_as((bs, h, w))?.contiguous()?;
        Ok(Velocity { velocity: v.neg()?, action_hidden })
    }
    fn flow_matching_error(&self, c: &Conditioning, state: &Tensor, actions: &Tensor, t: &[f32], noise: &Tensor) -> Result<Tensor> {
        flow_matching_error_via_velocity(self, c, state, actions, t, noise)
    }
    fn sample(&self, c: &Conditioning, state: &Tensor, noise: &Tensor, sampler: Sampler, rng: &mut dyn RngCore) -> Result<Tensor> {
        // The actions' normalised range: ReinFlow clamps its last step to it.
        Ok(euler_sample(self, c, state, noise, sampler, rng)?.clamp(-1.0, 1.0)?)
    }
    /// ReinFlow's pretraining loss: t uniform on [0, 1), one (t, ε) per chunk; the squared error weighted by
    /// `weights` [H, A], summed per chunk and averaged over the batch.
    fn behaviour_cloning_loss(&self, obs: &Observation, actions: &Tensor, weights: &Tensor, mut rng: &mut dyn RngCore) -> Result<Tensor> {
        let (b, h, a) = actions.dims3()?;
        let c = self.condition(obs)?;
        let t: Vec<f32> = (0..b).map(|_| rng.random_range(0.0f32..1.0)).collect();
        let noise = gaussian(&mut rng, &[b, h, a], &self.device)?;
        let e = self.flow_matching_error(&c, &obs.state, actions, &t, &noise)?;
        Ok(e.broadcast_mul(weights)?.flatten_from(1)?.sum(1)?.mean_all()?)
    }
    fn with_params(&self, params: &Params) -> Result<Box<dyn FlowPolicy>> {
        Ok(Box::new(FlowMlpPolicy::new(&self.cfg, params, &self.device)?))
    }
    /// The state, detached: V depends on the observation only (ReinFlow's `CriticObs`).
    fn critic_features(&self, c: &Conditioning, _state: &Tensor) -> Result<Tensor> {
        Ok(c.get::<Tensor>()?.detach())
    }
    fn conditioning_rows(&self, c: &Conditioning, dtype: DType) -> Result<Option<Vec<Conditioning>>> {
        state_rows(c, dtype).map(Some)
    }
    fn stack_conditioning(&self, rows: &[&Conditioning]) -> Result<Conditioning> {
        stack_state_rows(rows)
    }
    fn conditioning_row_bytes(&self, dtype: DType) -> usize {
        self.cfg.obs_dim * dtype.size_in_bytes()
    }
}

impl PolicyArchitecture for FlowMlpConfig {
    fn action_horizon(&self) -> usize {
        self.action_horizon
    }
    fn build(&self, params: &Params, device: &Device) -> Result<Box<dyn FlowPolicy>> {
        Ok(Box::new(FlowMlpPolicy::new(self, params, device)?))
    }
    /// All of it trains (ReinFlow finetunes the whole network; there is no frozen backbone).
    fn trains(&self, scope: TrainScope, _name: &str) -> bool {
        scope != TrainScope::Lora
    }
    fn add_lora(&self, _params: &mut Params, _cfg: &RlConfig, _seed: u64, _device: &Device) -> Result<()> {
        bail!("rl.train_scope = \"lora\" adapts π0's Gemma linears; the flow MLP trains all its weights (train_scope = \"full\")")
    }
}
