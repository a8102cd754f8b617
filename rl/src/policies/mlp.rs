//! The second policy family: a state-input MLP flow policy (the seed's RoboFFT-F actor for state-input tasks).
//! The observation's state s is embedded once (the conditioning); the velocity of a noised chunk x_t at flow
//! time t is an MLP of [embed(s), x_t (flattened), sin/cos(t·ω_i)] (SiLU hidden layers), read out over the
//! whole chunk [H·A]. The last hidden layer is the feature the critic and the noise head read (the same
//! vector for every action step of the chunk). Images and prompt are not read.

use crate::config::{RlConfig, TrainScope};
use crate::flow_policy::{euler_sample, flow_matching_error_via_velocity, Conditioning, FlowPolicy, PolicyArchitecture, Velocity};
use anyhow::{bail, ensure, Result};
use candle_core::{DType, Device, Module, Tensor};
use rand::{Rng, RngCore, SeedableRng};
use rand_distr::{Distribution, Normal};
use robofft_model::flow::{gaussian, Sampler};
use robofft_model::layers::Linear;
use robofft_model::{Observation, Params};
use std::collections::HashMap;

/// The MLP flow policy's architecture.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpFlowConfig {
    /// Width of the (normalised, padded) state it reads.
    pub state_dim: usize,
    pub action_horizon: usize,
    pub action_dim: usize,
    /// Width of the state embedding and of every hidden layer.
    pub width: usize,
    /// Hidden layers after the input layer.
    pub depth: usize,
    /// Sinusoidal time features (sin and cos of `time_features / 2` frequencies).
    pub time_features: usize,
    /// (camera slots, image side) the environment renders for the bundle's I/O; the MLP reads none of them.
    pub cameras: (usize, usize),
}

/// Tensor names, under `mlp_flow.`.
const ROOT: &str = "mlp_flow";

impl MlpFlowConfig {
    fn chunk(&self) -> usize {
        self.action_horizon * self.action_dim
    }

    /// (name, in, out) of every linear layer, in forward order.
    fn layers(&self) -> Vec<(String, usize, usize)> {
        let mut l = vec![("state".to_string(), self.state_dim, self.width), ("input".to_string(), self.width + self.chunk() + self.time_features, self.width)];
        l.extend((0..self.depth).map(|i| (format!("hidden.{i}"), self.width, self.width)));
        l.push(("velocity".to_string(), self.width, self.chunk()));
        l
    }

    fn validate(&self) -> Result<()> {
        ensure!(
            self.state_dim > 0 && self.action_horizon > 0 && self.action_dim > 0 && self.width > 0,
            "mlp flow policy: every size must be ≥ 1, got {self:?}"
        );
        ensure!(
            self.time_features >= 2 && self.time_features.is_multiple_of(2),
            "mlp flow policy: time_features = {} must be even and ≥ 2",
            self.time_features
        );
        Ok(())
    }

    /// Random weights: LeCun-normal layers, zero biases, the velocity read-out scaled down (a near-zero flow).
    pub fn random_params(&self, seed: u64, device: &Device) -> Result<Params> {
        self.validate()?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut tensors = HashMap::new();
        for (name, fan_in, fan_out) in self.layers() {
            let std = (1.0 / fan_in as f64).sqrt() * if name == "velocity" { 0.1 } else { 1.0 };
            let dist = Normal::new(0.0, std).expect("finite std");
            let w: Vec<f32> = (0..fan_in * fan_out).map(|_| dist.sample(&mut rng) as f32).collect();
            tensors.insert(format!("{ROOT}.{name}.weight"), Tensor::from_vec(w, (fan_out, fan_in), device)?);
            tensors.insert(format!("{ROOT}.{name}.bias"), Tensor::zeros(fan_out, DType::F32, device)?);
        }
        Ok(Params::new(tensors))
    }
}

/// sin(t·ω_i), cos(t·ω_i) with ω_i = 1000^(−i/(n/2))·π: [B, n] for times `t` [B].
pub fn time_embedding(t: &[f32], n: usize, device: &Device) -> Result<Tensor> {
    let half = n / 2;
    let mut out = Vec::with_capacity(t.len() * n);
    for &t in t {
        let freqs = (0..half).map(|i| 1000f64.powf(-(i as f64) / half as f64) * std::f64::consts::PI * t as f64);
        let (s, c): (Vec<f32>, Vec<f32>) = freqs.map(|w| (w.sin() as f32, w.cos() as f32)).unzip();
        out.extend(s);
        out.extend(c);
    }
    Ok(Tensor::from_vec(out, (t.len(), n), device)?)
}

/// The MLP flow policy with its weights.
pub struct MlpFlowPolicy {
    pub cfg: MlpFlowConfig,
    state: Linear,
    input: Linear,
    hidden: Vec<Linear>,
    out: Linear,
    device: Device,
}

impl MlpFlowPolicy {
    pub fn new(cfg: &MlpFlowConfig, params: &Params, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let root = params.root().pp(ROOT);
        let mut lin = cfg.layers().into_iter().map(|(name, i, o)| root.linear(&name, i, o, true)).collect::<candle_core::Result<Vec<_>>>()?;
        let out = lin.pop().expect("the read-out layer");
        let mut it = lin.into_iter();
        let (state, input) = (it.next().expect("state layer"), it.next().expect("input layer"));
        Ok(Self { cfg: cfg.clone(), state, input, hidden: it.collect(), out, device: device.clone() })
    }

    /// The state embedding, [B, width]: the conditioning.
    fn embed_state(&self, state: &Tensor) -> Result<Tensor> {
        Ok(self.state.forward(state)?.silu()?)
    }
}

impl FlowPolicy for MlpFlowPolicy {
    fn device(&self) -> &Device {
        &self.device
    }
    fn action_horizon(&self) -> usize {
        self.cfg.action_horizon
    }
    fn action_dim(&self) -> usize {
        self.cfg.action_dim
    }
    fn feature_width(&self) -> usize {
        self.cfg.width
    }
    fn cameras(&self) -> (usize, usize) {
        self.cfg.cameras
    }
    fn condition(&self, obs: &Observation) -> Result<Conditioning> {
        let b = obs.state.dim(0)?;
        Ok(Conditioning::new(self.embed_state(&obs.state)?, b))
    }
    fn detach(&self, c: &Conditioning) -> Result<Conditioning> {
        Ok(Conditioning::new(c.get::<Tensor>()?.detach(), c.batch()))
    }
    fn velocity(&self, c: &Conditioning, _state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Velocity> {
        let e = c.get::<Tensor>()?;
        let (b, bs) = (c.batch(), x_t.dim(0)?);
        ensure!(b > 0 && bs % b == 0 && t.len() == bs, "mlp flow policy: {bs} chunks / {} times against {b} observations", t.len());
        let (h, a) = (self.cfg.action_horizon, self.cfg.action_dim);
        let e = robofft_model::pi0::repeat_rows(e, bs / b)?;
        let x = Tensor::cat(&[&e, &x_t.reshape((bs, h * a))?, &time_embedding(t, self.cfg.time_features, &self.device)?], 1)?;
        let mut z = self.input.forward(&x)?.silu()?;
        for l in &self.hidden {
            z = l.forward(&z)?.silu()?;
        }
        let velocity = self.out.forward(&z)?.reshape((bs, h, a))?;
        let action_hidden = z.unsqueeze(1)?.broadcast_as((bs, h, self.cfg.width))?.contiguous()?;
        Ok(Velocity { velocity, action_hidden })
    }
    fn flow_matching_error(&self, c: &Conditioning, state: &Tensor, actions: &Tensor, t: &[f32], noise: &Tensor) -> Result<Tensor> {
        flow_matching_error_via_velocity(self, c, state, actions, t, noise)
    }
    fn sample(&self, c: &Conditioning, state: &Tensor, noise: &Tensor, sampler: Sampler, rng: &mut dyn RngCore) -> Result<Tensor> {
        euler_sample(self, c, state, noise, sampler, rng)
    }
    fn behaviour_cloning_loss(&self, obs: &Observation, actions: &Tensor, weights: &Tensor, mut rng: &mut dyn RngCore) -> Result<Tensor> {
        let (b, h, a) = actions.dims3()?;
        let c = self.condition(obs)?;
        // One (t, ε) per chunk, t uniform away from the end points.
        let t: Vec<f32> = (0..b).map(|_| rng.random_range(0.001f32..0.999)).collect();
        let noise = gaussian(&mut rng, &[b, h, a], &self.device)?;
        let e = self.flow_matching_error(&c, &obs.state, actions, &t, &noise)?;
        Ok(e.broadcast_mul(weights)?.flatten_from(1)?.sum(1)?.mean_all()?)
    }
    fn with_params(&self, params: &Params) -> Result<Box<dyn FlowPolicy>> {
        Ok(Box::new(MlpFlowPolicy::new(&self.cfg, params, &self.device)?))
    }
}

impl PolicyArchitecture for MlpFlowConfig {
    fn action_horizon(&self) -> usize {
        self.action_horizon
    }
    fn build(&self, params: &Params, device: &Device) -> Result<Box<dyn FlowPolicy>> {
        Ok(Box::new(MlpFlowPolicy::new(self, params, device)?))
    }
    /// One parameter group: every scope but LoRA trains all of the MLP (it has no frozen backbone).
    fn trains(&self, scope: TrainScope, _name: &str) -> bool {
        scope != TrainScope::Lora
    }
    fn add_lora(&self, _params: &mut Params, _cfg: &RlConfig, _seed: u64, _device: &Device) -> Result<()> {
        bail!("rl.train_scope = \"lora\" adapts π0's Gemma linears; the MLP flow policy trains all its weights (train_scope = \"full\" or \"expert\")")
    }
}
