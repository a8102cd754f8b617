//! The built-in arena as a run's environment: its training batch, and its held-out evaluation (episodes
//! from `ARENA_EVAL_EPISODE_BASE` on, ODE sampling, `ARENA_EVAL_ENVS` envs at a time).

use crate::arena::{Arena, ArenaConfig, ArenaObservation};
use crate::evaluation::{run_episodes, Actor, EvalProtocol, EvalRequest, ARENA_EVAL_ENVS, ARENA_EVAL_EPISODE_BASE, EVAL_DENOISE_STEPS};
use crate::report::EvalReport;
use crate::{EpisodeRecord, RunEnv, VecEnv};
use anyhow::Result;
use rand::SeedableRng;

/// The arena rendered at a model's image resolution, with its camera slots; for a model that reads no camera
/// (a state-input policy), the state-only variant. The one place that picks the variant from the policy.
pub fn arena_for_model(image_size: usize, num_cameras: usize) -> ArenaConfig {
    let observation = if num_cameras == 0 { ArenaObservation::State } else { ArenaObservation::Image };
    ArenaConfig { image_size, num_cameras, observation, ..Default::default() }
}

pub struct ArenaRun {
    cfg: ArenaConfig,
    train: Arena,
}

impl ArenaRun {
    pub fn new(cfg: ArenaConfig, num_envs: usize) -> Self {
        Self { train: Arena::new(cfg.clone(), num_envs), cfg }
    }
}

/// The arena's held-out evaluation of `episodes` episodes with the noise draws of `seed`.
pub fn evaluate_arena(
    cfg: &ArenaConfig,
    actor: &mut dyn Actor,
    episodes: usize,
    num_envs: usize,
    seed: u64,
    on_end: &mut dyn FnMut(&EpisodeRecord),
) -> Result<EvalReport> {
    let mut env = Arena::new(cfg.clone(), num_envs);
    let ids: Vec<u64> = (0..episodes as u64).map(|i| ARENA_EVAL_EPISODE_BASE + i).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let t0 = std::time::Instant::now();
    let records = run_episodes(actor, &mut env, &ids, &mut rng, on_end)?;
    Ok(EvalReport::untitled(records, t0.elapsed().as_secs_f64()))
}

impl RunEnv for ArenaRun {
    fn vec_env(&mut self) -> &mut dyn VecEnv {
        &mut self.train
    }

    fn eval_protocol(&self, r: &EvalRequest) -> EvalProtocol {
        EvalProtocol {
            tasks: vec![],
            episodes: r.episodes,
            // A run whose rollouts denoise more than the evaluation default evaluates with its own count.
            denoise_steps: r.rollout_denoise_steps.max(EVAL_DENOISE_STEPS),
            replan_steps: r.replan_steps,
            seed: r.run_seed,
            max_steps: None,
            videos_per_task: 0,
        }
    }

    fn evaluate(&mut self, actor: &mut dyn Actor, p: &EvalProtocol, on_end: &mut dyn FnMut(&EpisodeRecord)) -> Result<EvalReport> {
        evaluate_arena(&self.cfg, actor, p.episodes, ARENA_EVAL_ENVS, p.seed, on_end)
    }
}
