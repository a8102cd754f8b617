//! The trainer's policy as the environment layer's `Actor` in evaluations (`rollout::evaluate`, a run's
//! evaluations): the bundle's ODE actor, with the stop request checked before each policy call, as the
//! rollouts check it.

use robofft_model::Pi0;
use robofft_policy::actor::OdeActor;
use robofft_policy::policy_io::PolicyIo;

fn stop_requested() -> anyhow::Result<()> {
    crate::interrupt::check()?;
    Ok(())
}

/// The current policy `model` with its I/O, sampling with `denoise_steps` ODE steps, `replan_steps` actions per call.
pub fn trainer_actor<'a>(model: &'a Pi0, io: &'a PolicyIo, denoise_steps: usize, replan_steps: usize) -> OdeActor<'a> {
    OdeActor { stop: Some(&stop_requested), ..OdeActor::new(model, io, denoise_steps, replan_steps) }
}
