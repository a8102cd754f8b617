//! The evaluation protocol, in one place: its constants (openpi's LIBERO protocol: ODE sampling with 10
//! denoising steps, seed 7, 50 trials per task; the arena's held-out episodes on 50 envs), what a run's
//! `[eval]` settings become for an env ([`EvalProtocol`]), and the episode loop that drives a policy
//! ([`Actor`]: observations → action chunks) through a `VecEnv` — the same loop for `robofft eval`, a run's
//! evaluations and the built-in task's figures.

use crate::{EnvObservation, EpisodeRecord, VecEnv};
use anyhow::Result;
use rand::RngCore;

/// Denoising steps of the ODE sampler in every evaluation (openpi's LIBERO client); a run whose rollouts
/// denoise more evaluates with its own count.
pub const EVAL_DENOISE_STEPS: usize = 10;
/// openpi's LIBERO evaluation seed: the policy's noise draws of `robofft eval` and of a run's LIBERO evaluations.
pub const LIBERO_EVAL_SEED: u64 = 7;
/// Trials per task of openpi's LIBERO protocol (init states 0..50).
pub const LIBERO_TRIALS: usize = 50;
/// Actions executed per policy call (openpi's `replan_steps`).
pub const EVAL_REPLAN_STEPS: usize = 5;
/// Envs the arena's held-out evaluation steps at once (its results do not depend on it: each episode's
/// start comes from its id, and the batch only groups the policy calls).
pub const ARENA_EVAL_ENVS: usize = 50;
/// The arena's held-out evaluation episodes start here (demonstrations and training use ids far below).
pub const ARENA_EVAL_EPISODE_BASE: u64 = 1 << 50;

/// A policy as an evaluation drives it: one call per executed chunk.
pub trait Actor {
    /// Env actions executed per call.
    fn replan_steps(&self) -> usize;
    /// For each observation, the next `replan_steps()` env actions of `env_dims` each.
    fn act(&mut self, obs: &[&EnvObservation], env_dims: usize, rng: &mut dyn RngCore) -> Result<Vec<Vec<Vec<f32>>>>;
}

/// What a run's `[eval]` section and its rollout settings ask of an evaluation.
#[derive(Debug, Clone)]
pub struct EvalRequest {
    /// Arena: held-out episodes. LIBERO: trials per task.
    pub episodes: usize,
    /// LIBERO tasks evaluated (empty = the training tasks).
    pub tasks: Vec<usize>,
    /// Videos kept per task.
    pub videos_per_task: usize,
    /// Episode limit of evaluations (default: the env's evaluation limit).
    pub max_steps: Option<usize>,
    /// The rollouts' denoising and replanning steps, and the run's seed.
    pub rollout_denoise_steps: usize,
    pub replan_steps: usize,
    pub run_seed: u64,
}

/// One evaluation, as an env runs it.
#[derive(Debug, Clone)]
pub struct EvalProtocol {
    /// Task ids evaluated (empty for an env without tasks).
    pub tasks: Vec<usize>,
    /// Episodes per task (the arena: in all).
    pub episodes: usize,
    pub denoise_steps: usize,
    pub replan_steps: usize,
    /// Seed of the policy's noise draws.
    pub seed: u64,
    pub max_steps: Option<usize>,
    pub videos_per_task: usize,
}

/// Runs `episodes` with `actor`, one episode per env and round (`env.num_envs()` at a time), and returns
/// their records in the order the rounds finish them. Environments without an episode in the last round
/// stay idle.
pub fn run_episodes(
    actor: &mut dyn Actor,
    env: &mut dyn VecEnv,
    episodes: &[u64],
    rng: &mut dyn RngCore,
    on_episode_end: &mut dyn FnMut(&EpisodeRecord),
) -> Result<Vec<EpisodeRecord>> {
    let (n, dims, replan) = (env.num_envs(), env.action_dim(), actor.replan_steps());
    let mut out = Vec::with_capacity(episodes.len());
    for round in episodes.chunks(n) {
        let resets: Vec<(usize, u64)> = round.iter().copied().enumerate().collect();
        // Idle environments keep a placeholder observation that is never shown to the policy.
        let mut obs: Vec<EnvObservation> = vec![EnvObservation { images: vec![], image_masks: vec![], prompt: String::new(), state: vec![] }; n];
        for ((i, _), o) in resets.iter().zip(env.reset_batch(&resets)?) {
            obs[*i] = o;
        }
        let mut records: Vec<EpisodeRecord> = round.iter().map(|&e| EpisodeRecord { episode: e, ..Default::default() }).collect();
        let mut active: Vec<usize> = (0..round.len()).collect();
        while !active.is_empty() {
            let batch: Vec<&EnvObservation> = active.iter().map(|&i| &obs[i]).collect();
            let plan = actor.act(&batch, dims, rng)?;
            let mut ended = vec![false; active.len()];
            // `step` indexes the inner (time) axis of every live env's plan.
            #[allow(clippy::needless_range_loop)]
            for step in 0..replan {
                let live: Vec<usize> = (0..active.len()).filter(|&j| !ended[j]).collect();
                if live.is_empty() {
                    break;
                }
                let ids: Vec<usize> = live.iter().map(|&j| active[j]).collect();
                let acts: Vec<Vec<f32>> = live.iter().map(|&j| plan[j][step].clone()).collect();
                for (&j, (o, step_out)) in live.iter().zip(env.step(&ids, &acts)?) {
                    let i = active[j];
                    records[i].record_step(&step_out);
                    obs[i] = o;
                    if step_out.done() {
                        ended[j] = true;
                        on_episode_end(&records[i]);
                    }
                }
            }
            active = active.iter().zip(&ended).filter(|(_, &e)| !e).map(|(&i, _)| i).collect();
        }
        out.extend(records);
    }
    Ok(out)
}
