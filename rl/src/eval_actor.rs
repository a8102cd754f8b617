//! The trainer's policy as the environment layer's `Actor` in evaluations (`builtin::eval_success`, a run's
//! evaluations): one ODE sample of an action chunk per call through the model interface, with the stop request
//! checked before each policy call, as the rollouts check it. The same draws in the same order as the
//! loaded bundle's `OdeActor` (`robofft_policy::actor`) and the rollout's ODE call: the noise [B, H, A] from
//! the evaluation's generator, then the sampler.

use crate::flow_policy::FlowPolicy;
use anyhow::Result;
use rand::RngCore;
use robofft_env::evaluation::Actor;
use robofft_env::EnvObservation;
use robofft_model::flow::{gaussian, Sampler};
use robofft_policy::policy_io::PolicyIo;

pub struct TrainerActor<'a> {
    pub model: &'a dyn FlowPolicy,
    pub io: &'a PolicyIo,
    pub denoise_steps: usize,
    pub replan_steps: usize,
}

/// The current policy `model` with its I/O, sampling with `denoise_steps` ODE steps, `replan_steps` actions per call.
pub fn trainer_actor<'a>(model: &'a dyn FlowPolicy, io: &'a PolicyIo, denoise_steps: usize, replan_steps: usize) -> TrainerActor<'a> {
    TrainerActor { model, io, denoise_steps, replan_steps }
}

impl Actor for TrainerActor<'_> {
    fn replan_steps(&self) -> usize {
        self.replan_steps
    }

    fn act(&mut self, obs: &[&EnvObservation], env_dims: usize, mut rng: &mut dyn RngCore) -> Result<Vec<Vec<Vec<f32>>>> {
        crate::interrupt::check()?;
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
