//! The trainer's policy as the environment layer's `Actor` in evaluations (a run's evaluations, the built-in
//! task's): the policy crate's one `OdeActor`, with the run's stop request checked before each policy call, as
//! the rollouts check it.

use crate::flow_policy::FlowPolicy;
use robofft_policy::actor::OdeActor;
use robofft_policy::policy_io::PolicyIo;

/// `crate::interrupt::check` as the actor's stop check.
fn stop_requested() -> anyhow::Result<()> {
    // `?` keeps the `Interrupted` error inside, which the run's exit code is read from.
    Ok(crate::interrupt::check()?)
}

/// The current policy `model` with its I/O, sampling with `denoise_steps` ODE steps, `replan_steps` actions per call.
pub fn trainer_actor<'a>(model: &'a dyn FlowPolicy, io: &'a PolicyIo, denoise_steps: usize, replan_steps: usize) -> OdeActor<'a> {
    OdeActor { stop: Some(&stop_requested), ..OdeActor::new(model, io, denoise_steps, replan_steps) }
}
