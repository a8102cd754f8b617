//! openpi's LIBERO evaluation protocol on a `LiberoEnv`: per task the benchmark's fixed init states (trial i
//! runs init state i), the suite's evaluation limit (or the protocol's), ODE sampling by the actor with the
//! protocol's seed; the result is the typed report, per task and per episode, with the frames of the
//! episodes that get videos.

use crate::libero_env::{EvalSettings, LiberoEnv};
use crate::suite::StepLimit;
use anyhow::{ensure, Result};
use rand::SeedableRng;
use robofft_env::evaluation::{run_episodes, Actor, EvalProtocol};
use robofft_env::report::{EpisodeReport, EvalReport, ProtocolInfo, TaskReport};
use robofft_env::EpisodeRecord;
use std::collections::HashSet;
use std::time::Instant;

/// Runs `p.episodes` trials of each of `p.tasks` (init states 0..trials) and reports them; the first
/// `p.videos_per_task` trials of each task keep their frames (when the env records frames).
pub fn evaluate_libero(env: &mut LiberoEnv, actor: &mut dyn Actor, p: &EvalProtocol, on_end: &mut dyn FnMut(&EpisodeRecord)) -> Result<EvalReport> {
    let ids_of = env.episode_ids();
    let per = ids_of.per_task;
    let trials = p.episodes;
    ensure!(trials >= 1 && trials <= per, "trials must be in 1..={per} (the benchmark's init states per task)");
    let ids: Vec<u64> = (0..p.tasks.len()).flat_map(|ti| (0..trials).map(move |k| ids_of.encode(ti, k))).collect();
    let record = ids.iter().copied().filter(|&e| ids_of.decode(e, p.tasks.len()).1 < p.videos_per_task).collect::<HashSet<u64>>();
    let step_limit = p.max_steps.map(StepLimit::Custom).unwrap_or(StepLimit::Eval);
    let mut session = env.evaluation(EvalSettings { tasks: p.tasks.clone(), step_limit, record })?;
    let t0 = Instant::now();
    let mut rng = rand::rngs::StdRng::seed_from_u64(p.seed);
    run_episodes(actor, &mut session, &ids, &mut rng, on_end)?;
    let eval_s = t0.elapsed().as_secs_f64();
    let mut episodes = session.take_episodes();
    let max_steps = session.env().max_episode_steps();
    drop(session);
    episodes.sort_by_key(|e| e.record.episode);
    let cfg = env.cfg();
    let protocol = ProtocolInfo {
        group: cfg.suite.name().into(),
        trials_per_task: trials,
        num_steps_wait: cfg.num_steps_wait,
        replan_steps: actor.replan_steps(),
        denoise_steps: p.denoise_steps,
        max_steps,
        seed: p.seed,
        fast_render: cfg.fast_render,
    };
    let tasks = p
        .tasks
        .iter()
        .map(|&task| {
            let info = &env.tasks[task];
            let episodes = episodes
                .iter_mut()
                .filter(|e| e.task == task)
                .map(|e| EpisodeReport { record: e.record.clone(), init_state: e.init_state, frames: std::mem::take(&mut e.frames), video: None })
                .collect();
            TaskReport { task_id: task, name: info.name.clone(), language: info.language.clone(), episodes }
        })
        .collect();
    Ok(EvalReport { protocol: Some(protocol), tasks, eval_s })
}
