//! The environment interface every rollout uses: the built-in arena implements it, and so does the
//! LIBERO bridge. A `VecEnv` steps a batch of environments with one action per environment. This crate is
//! all the two sides share: the bridge sees neither the model's training nor the trainer.

pub mod arena;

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

/// What a rollout records of one finished episode.
#[derive(Debug, Clone, Default)]
pub struct EpisodeRecord {
    pub episode: u64,
    pub success: bool,
    pub length: usize,
    pub ret: f32,
    pub infra_failure: bool,
}

/// Success rate over the episodes that count (infrastructure failures do not); 0 when none does.
pub fn success_rate(records: &[EpisodeRecord]) -> f64 {
    let counted: Vec<&EpisodeRecord> = records.iter().filter(|r| !r.infra_failure).collect();
    if counted.is_empty() {
        return 0.0;
    }
    counted.iter().filter(|r| r.success).count() as f64 / counted.len() as f64
}
