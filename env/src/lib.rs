//! The environment layer: the interface every rollout uses (`VecEnv`: a batch of environments stepped
//! with one action per environment), the built-in arena, episode bookkeeping (`episode`), the evaluation
//! protocol and its episode loop over a small policy trait (`evaluation`), the typed evaluation report
//! (`report`), and what a run asks of its environment (`RunEnv`). The LIBERO bridge implements `VecEnv` and
//! `RunEnv` beside it; neither side sees the model's training or the trainer.

pub mod arena;
pub mod arena_run;
pub mod episode;
pub mod evaluation;
pub mod interrupt;
pub mod report;

use robofft_model::preprocess::RgbImage;

/// What the policy sees of one environment, before model pre-processing.
#[derive(Debug, Clone)]
pub struct EnvObservation {
    /// One image per camera slot of the model, already in the orientation the policy was trained on.
    pub images: Vec<RgbImage>,
    /// Which camera slots are real.
    pub image_masks: Vec<bool>,
    pub prompt: String,
    /// Raw (unnormalised, unpadded) proprioceptive state.
    pub state: Vec<f32>,
}

/// The result of one environment step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    pub reward: f32,
    pub success: bool,
    /// The episode ended by the task (success): no bootstrapping past it.
    pub terminated: bool,
    /// The episode was cut by the time limit: the value of the last observation still counts.
    pub truncated: bool,
    /// The environment failed for reasons outside the policy (crashed worker); the episode does not count.
    pub infra_failure: bool,
}

impl StepOutcome {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated || self.infra_failure
    }
}

pub trait VecEnv {
    fn num_envs(&self) -> usize;
    /// Action width the environments take (the first dims of the model's padded action).
    fn action_dim(&self) -> usize;
    /// Maximum number of environment steps of an episode.
    fn max_steps(&self) -> usize;
    /// Starts a new episode in environment `i`; `episode` picks its initial state (reproducible).
    fn reset(&mut self, i: usize, episode: u64) -> anyhow::Result<EnvObservation>;
    /// Starts several episodes; environments whose resets are slow (LIBERO: seconds) do them in parallel.
    fn reset_batch(&mut self, resets: &[(usize, u64)]) -> anyhow::Result<Vec<EnvObservation>> {
        resets.iter().map(|&(i, e)| self.reset(i, e)).collect()
    }
    /// Steps the environments in `active` with one action each; returns the new observation and outcome.
    fn step(&mut self, active: &[usize], actions: &[Vec<f32>]) -> anyhow::Result<Vec<(EnvObservation, StepOutcome)>>;
}

pub use episode::{success_rate, EpisodeRecord};

/// What a finetuning run asks of its environments, whatever their kind: the batch its rollouts step, and
/// evaluations of the current policy under the env's protocol. Made by the one factory keyed by `env.kind`
/// (`robofft_libero_bridge::factory`), so a run never names a kind.
pub trait RunEnv {
    /// The training environments.
    fn vec_env(&mut self) -> &mut dyn VecEnv;
    /// The evaluation protocol of this env for a run's `[eval]` settings.
    fn eval_protocol(&self, request: &evaluation::EvalRequest) -> evaluation::EvalProtocol;
    /// Runs the protocol's episodes with `actor`; `on_episode_end` sees each record as it ends.
    fn evaluate(
        &mut self,
        actor: &mut dyn evaluation::Actor,
        protocol: &evaluation::EvalProtocol,
        on_episode_end: &mut dyn FnMut(&EpisodeRecord),
    ) -> anyhow::Result<report::EvalReport>;
}
