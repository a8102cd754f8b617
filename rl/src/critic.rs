//! The critic: a value head on the policy's action-step features averaged over the chunk
//! (`FlowPolicy::critic_features`; π0 in RLinf: the action expert's output),
//! MLP (512, 256, 128) with ReLU, input detached so that the value loss trains the head only; Huber loss
//! (δ = 10) with value clipping. Also the small MLP type the Flow-Noise head reuses.

use anyhow::Result;
use candle_core::{Device, Module, Tensor, Var};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use robofft_model::layers::Linear;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Relu,
    Tanh,
}

/// A stack of biased Linear layers with an activation between them (none after the last).
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub vars: Vec<(String, Var)>,
    pub act: Activation,
}

impl Mlp {
    /// Hidden layers Kaiming-normal (fan-out), last layer N(0, `last_std`), biases zero (RLinf's value head).
    pub fn new(name: &str, sizes: &[usize], act: Activation, last_std: f64, rng: &mut impl Rng, device: &Device) -> Result<Self> {
        let mut layers = Vec::new();
        let mut vars = Vec::new();
        for (i, w) in sizes.windows(2).enumerate() {
            let (fan_in, fan_out) = (w[0], w[1]);
            let last = i + 2 == sizes.len();
            let std = if last { last_std } else { (2.0 / fan_out as f64).sqrt() };
            let dist = Normal::new(0.0, std).expect("valid std");
            let wv: Vec<f32> = (0..fan_in * fan_out).map(|_| dist.sample(rng) as f32).collect();
            let weight = Var::from_tensor(&Tensor::from_vec(wv, (fan_out, fan_in), device)?)?;
            let bias = Var::from_tensor(&Tensor::zeros(fan_out, candle_core::DType::F32, device)?)?;
            layers.push(Linear::new(weight.as_tensor().clone(), Some(bias.as_tensor().clone())));
            vars.push((format!("{name}.{i}.weight"), weight));
            vars.push((format!("{name}.{i}.bias"), bias));
        }
        Ok(Self { layers, vars, act })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if i + 1 < self.layers.len() {
                x = match self.act {
                    Activation::Relu => x.relu()?,
                    Activation::Tanh => x.tanh()?,
                };
            }
        }
        Ok(x)
    }
}

pub struct ValueHead {
    pub mlp: Mlp,
}

impl ValueHead {
    pub fn new(input: usize, hidden: &[usize], rng: &mut impl Rng, device: &Device) -> Result<Self> {
        let mut sizes = vec![input];
        sizes.extend_from_slice(hidden);
        sizes.push(1);
        Ok(Self { mlp: Mlp::new("value_head", &sizes, Activation::Relu, 0.02, rng, device)? })
    }
    /// [B, D] features → [B] values.
    pub fn forward(&self, features: &Tensor) -> Result<Tensor> {
        Ok(self.mlp.forward(features)?.squeeze(1)?)
    }
}

fn huber(x: &Tensor, delta: f64) -> Result<Tensor> {
    let a = x.abs()?;
    let quad = (x.sqr()? * 0.5)?;
    let lin = ((&a - 0.5 * delta)? * delta)?;
    Ok(a.le(delta)?.where_cond(&quad, &lin)?)
}

/// `max(huber(R − V), huber(R − (V_old + clip(V − V_old, ±c))))`, averaged (RLinf `compute_ppo_critic_loss`).
/// Returns the loss and the fraction of samples where the clipped branch was larger.
pub fn value_loss(values: &Tensor, old_values: &Tensor, returns: &Tensor, clip: f64, delta: f64) -> Result<(Tensor, f64)> {
    let clipped_v = (old_values + (values - old_values)?.clamp(-clip, clip)?)?;
    let l1 = huber(&(returns - values)?, delta)?;
    let l2 = huber(&(returns - &clipped_v)?, delta)?;
    let frac = robofft_model::host::scalar(&l2.gt(&l1)?.to_dtype(candle_core::DType::F32)?.mean_all()?)?;
    Ok((l1.maximum(&l2)?.mean_all()?, frac))
}
