//! A flow policy as the environment layer's [`Actor`]: one ODE sample of an action chunk per call, through the
//! model interface with the bundle's I/O conventions — the evaluation's sampler (openpi's deterministic flow).
//! `robofft eval` drives a loaded bundle with it and the trainer its current θ (`robofft_rl::eval_actor`, which
//! adds the run's stop check). The same draws in the same order as a rollout's ODE policy call: the noise
//! [B, H, A] from the evaluation's generator, then the sampler.

use anyhow::Result;
use rand::RngCore;
use robofft_env::evaluation::Actor;
use robofft_env::EnvObservation;
use robofft_model::flow::{gaussian, Sampler};

use crate::flow_policy::FlowPolicy;
use crate::policy_io::PolicyIo;

pub struct OdeActor<'a> {
    pub model: &'a dyn FlowPolicy,
    pub io: &'a PolicyIo,
    pub denoise_steps: usize,
    pub replan_steps: usize,
    /// Checked before each policy call (a stop request ends the evaluation there).
    pub stop: Option<&'a dyn Fn() -> Result<()>>,
}

impl<'a> OdeActor<'a> {
    pub fn new(model: &'a dyn FlowPolicy, io: &'a PolicyIo, denoise_steps: usize, replan_steps: usize) -> Self {
        Self { model, io, denoise_steps, replan_steps, stop: None }
    }
}

impl Actor for OdeActor<'_> {
    fn replan_steps(&self) -> usize {
        self.replan_steps
    }

    fn act(&mut self, obs: &[&EnvObservation], env_dims: usize, mut rng: &mut dyn RngCore) -> Result<Vec<Vec<Vec<f32>>>> {
        if let Some(stop) = self.stop {
            stop()?;
        }
        let m = self.model;
        let dev = m.device().clone();
        let o = self.io.observation(obs, &dev)?;
        let cache = m.detach(&m.condition(&o)?)?;
        let noise = gaussian(&mut rng, &[obs.len(), m.action_horizon(), m.action_dim()], &dev)?;
        let chunks = m.sample(&cache, &o.state, &noise, Sampler::Ode { steps: self.denoise_steps }, rng)?;
        let rows = robofft_model::host::to_vec3(&chunks)?;
        let states: Vec<&[f32]> = obs.iter().map(|o| o.state.as_slice()).collect();
        self.io.env_actions_from_rows(rows, &states, self.replan_steps, env_dims)
    }
}
