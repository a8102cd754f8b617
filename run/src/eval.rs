//! `robofft eval`: openpi's LIBERO protocol — per task the benchmark's fixed init states (trial i uses init
//! state i), 10 no-op warm-up steps, a policy call every 5 actions, the suite's max steps, ODE sampling,
//! fixed seeds. Prints a per-task success table and writes `eval_info.json` (lerobot's layout: per_task,
//! per_group, overall) and up to N videos per task.

use crate::video::write_video;
use anyhow::{ensure, Context, Result};

use rand::SeedableRng;
use robofft_libero_bridge::{EvalSettings, LiberoConfig, LiberoEnv, StepLimit, Suite};
use robofft_model::Pi0;
use robofft_policy::policy_io::PolicyIo;
use robofft_rl::rollout::evaluate;
use serde_json::json;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Where the model runs: cpu, cuda or cuda:N (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Checkpoint directory or Hugging Face hub id.
    #[arg(long)]
    checkpoint: String,
    /// `f32`; `bf16`: the weights' matrices kept in bf16 (half the memory; products in f32); `bf16-compute`:
    /// kept and multiplied in bf16, as openpi runs its frozen weights.
    #[arg(long, default_value = "f32")]
    precision: String,
    #[arg(long, default_value = "main")]
    revision: String,
    /// libero_spatial | libero_object | libero_goal | libero_10 | libero_90
    #[arg(long)]
    suite: String,
    /// Comma-separated task ids (default: all of the suite).
    #[arg(long)]
    tasks: Option<String>,
    /// Trials per task (init states 0..trials; openpi: 50).
    #[arg(long, default_value_t = 50)]
    trials: usize,
    /// Worker processes (one env each unless --envs says otherwise).
    #[arg(long, default_value_t = 1)]
    workers: usize,
    #[arg(long)]
    envs: Option<usize>,
    /// Videos kept per task.
    #[arg(long, default_value_t = 0)]
    video: usize,
    /// Output directory (default: runs/eval-<suite>-<timestamp>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Denoising steps of the ODE sampler.
    #[arg(long, default_value_t = 10)]
    denoise_steps: usize,
    #[arg(long, default_value_t = 5)]
    replan_steps: usize,
    /// Override the suite's max steps.
    #[arg(long)]
    max_steps: Option<usize>,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// No shadows/reflections/MSAA (smoke tests only: not what pretrained policies saw).
    #[arg(long)]
    fast_render: bool,
    /// Override the checkpoint's action convention: true = the first 6 dims relative to the state (openpi's
    /// `pi0_libero`), false = absolute. Default: the checkpoint's (`robofft info`).
    #[arg(long)]
    delta_actions: Option<bool>,
    /// A tokenizer file instead of the checkpoint's (`tokenizer.json` or a SentencePiece `.model`).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
}

fn parse_tasks(s: &str) -> Result<Vec<usize>> {
    s.split(',').filter(|t| !t.trim().is_empty()).map(|t| t.trim().parse::<usize>().with_context(|| format!("--tasks: `{t}` is not a task id"))).collect()
}

pub fn run(args: EvalArgs) -> Result<()> {
    let dev = crate::device::parse(&args.device)?;
    crate::finetune::install_stop_handler();
    let suite = Suite::parse(&args.suite)?;
    let tasks = match &args.tasks {
        Some(t) => parse_tasks(t)?,
        None => (0..suite.num_tasks()).collect(),
    };
    let precision = robofft_policy::resolve::parse_precision(&args.precision)?;
    let opts =
        robofft_policy::LoadOptions { revision: &args.revision, tokenizer: args.tokenizer.as_deref(), precision, ..robofft_policy::LoadOptions::new(&dev) };
    let mut policy = robofft_policy::load(&args.checkpoint, &opts)?;
    if let Some(d) = args.delta_actions {
        policy.io.delta_action_mask = robofft_model::checkpoint::delta_mask(d);
    }
    println!("{}: {}; delta mask {:?}", policy.source, policy.io_report, policy.io.delta_action_mask);
    ensure!(
        policy.cfg().action_dim >= 7 && policy.cfg().num_cameras >= 2,
        "{}: LIBERO needs ≥ 7 action dims and ≥ 2 cameras, the model has {} and {}",
        policy.source,
        policy.cfg().action_dim,
        policy.cfg().num_cameras
    );
    let model = Pi0::new(policy.cfg(), &policy.params, &dev)?;
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(format!("eval-{}-{}", suite.name(), crate::run_dir::utc_timestamp())));
    let envs = args.envs.unwrap_or(args.workers);
    let step_limit = args.max_steps.map(StepLimit::Custom).unwrap_or(StepLimit::Eval);
    let cfg = LiberoConfig {
        suite,
        tasks: tasks.clone(),
        num_envs: envs,
        num_workers: args.workers,
        step_limit,
        seed: args.seed,
        fast_render: args.fast_render,
        num_cameras: policy.cfg().num_cameras,
        record_frames: args.video > 0,
        ..Default::default()
    };
    let mut env = LiberoEnv::new(cfg)?;
    println!(
        "evaluating {} on {} tasks {:?}, {} trials each, {} envs in {} workers → {}",
        policy.source,
        suite.name(),
        tasks,
        args.trials,
        envs,
        args.workers,
        out.display()
    );
    let info = evaluate_libero(
        &model,
        &policy.io,
        &mut env,
        &tasks,
        args.trials,
        args.denoise_steps,
        args.replan_steps,
        step_limit,
        args.video,
        &out.join("videos"),
        args.seed,
    )?;
    print_table(&info);
    std::fs::create_dir_all(&out)?;
    robofft_model::fsio::write_atomic(&out.join("eval_info.json"), serde_json::to_string_pretty(&info)?.as_bytes())?;
    println!("wrote {}", out.join("eval_info.json").display());
    Ok(())
}

/// Runs `trials` episodes of each task (init states 0..trials) under `step_limit` and returns lerobot-style
/// eval info. Videos go to `video_dir/<suite>_<task>/eval_episode_<init state>_<success|failure>.{mp4,gif}`.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_libero(
    model: &dyn robofft_rl::flow_policy::FlowPolicy,
    io: &PolicyIo,
    env: &mut LiberoEnv,
    tasks: &[usize],
    trials: usize,
    denoise: usize,
    replan: usize,
    step_limit: StepLimit,
    videos_per_task: usize,
    video_dir: &Path,
    seed: u64,
) -> Result<serde_json::Value> {
    let per = env.tasks.first().map(|t| t.num_init_states).unwrap_or(50);
    ensure!(trials >= 1 && trials <= per, "trials must be in 1..={per} (the benchmark's init states per task)");
    // Episode id ti·50 + trial = task tasks[ti], init state `trial` (LiberoEnv's mapping).
    let ids: Vec<u64> = (0..tasks.len()).flat_map(|ti| (0..trials).map(move |k| (ti * per + k) as u64)).collect();
    let record = ids.iter().copied().filter(|&e| ((e as usize) % per) < videos_per_task).collect::<HashSet<u64>>();
    let mut session = env.evaluation(EvalSettings { tasks: tasks.to_vec(), step_limit, record })?;
    let t0 = Instant::now();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let bar = crate::progress::bar(ids.len() as u64, "eval");
    let mut successes = 0;
    let mut on_end = |r: &robofft_env::EpisodeRecord| {
        bar.inc(1);
        successes += r.success as usize;
        bar.set_message(format!("{successes} successes"));
    };
    let result = evaluate(model, io, &mut session, &ids, denoise, replan, &mut rng, &mut on_end);
    bar.finish_and_clear();
    result?;
    let eval_s = t0.elapsed().as_secs_f64();
    let mut episodes = session.take_episodes();
    let max_steps = session.env().max_episode_steps();
    drop(session);
    episodes.sort_by_key(|e| e.episode);
    let suite = env.cfg().suite.name();
    let mut per_task = Vec::new();
    let (mut all_succ, mut all_n, mut all_infra) = (0usize, 0usize, 0usize);
    let mut all_videos = Vec::new();
    for &task in tasks {
        let eps: Vec<_> = episodes.iter().filter(|e| e.task == task).collect();
        let counted: Vec<_> = eps.iter().filter(|e| !e.infra_failure).collect();
        let succ = counted.iter().filter(|e| e.success).count();
        let mut videos = Vec::new();
        for e in eps.iter().filter(|e| !e.frames.is_empty()) {
            let stem =
                video_dir.join(format!("{suite}_{task}")).join(format!("eval_episode_{}_{}", e.init_state, if e.success { "success" } else { "failure" }));
            videos.push(write_video(&stem, &e.frames)?.display().to_string());
        }
        all_succ += succ;
        all_n += counted.len();
        all_infra += eps.len() - counted.len();
        all_videos.extend(videos.clone());
        let info = &env.tasks[task];
        per_task.push(json!({
            "task_group": suite,
            "task_id": task,
            "task_name": info.name,
            "language": info.language,
            "pc_success": pct(succ, counted.len()),
            "n_episodes": counted.len(),
            "infra_failures": eps.len() - counted.len(),
            "metrics": {
                "init_states": eps.iter().map(|e| e.init_state).collect::<Vec<_>>(),
                "successes": eps.iter().map(|e| e.success).collect::<Vec<_>>(),
                "episode_lengths": eps.iter().map(|e| e.length).collect::<Vec<_>>(),
                "infra_failure": eps.iter().map(|e| e.infra_failure).collect::<Vec<_>>(),
                "sum_rewards": eps.iter().map(|e| if e.success { 1.0 } else { 0.0 }).collect::<Vec<f64>>(),
                "max_rewards": eps.iter().map(|e| if e.success { 1.0 } else { 0.0 }).collect::<Vec<f64>>(),
                "video_paths": videos,
            }
        }));
    }
    let mean_len = if episodes.is_empty() { 0.0 } else { episodes.iter().map(|e| e.length as f64).sum::<f64>() / episodes.len() as f64 };
    let group = json!({ "pc_success": pct(all_succ, all_n), "n_episodes": all_n, "avg_sum_reward": frac(all_succ, all_n), "avg_max_reward": frac(all_succ, all_n), "episode_len_mean": mean_len, "video_paths": all_videos });
    Ok(json!({
        "protocol": { "suite": suite, "trials_per_task": trials, "num_steps_wait": env.cfg().num_steps_wait, "replan_steps": replan, "denoise_steps": denoise, "sampler": "ode", "max_steps": max_steps, "seed": seed, "fast_render": env.cfg().fast_render },
        "per_task": per_task,
        "per_group": { suite: group },
        "overall": { "pc_success": pct(all_succ, all_n), "n_episodes": all_n, "infra_failures": all_infra, "avg_sum_reward": frac(all_succ, all_n), "avg_max_reward": frac(all_succ, all_n), "episode_len_mean": mean_len, "eval_s": eval_s, "eval_ep_s": eval_s / (all_n + all_infra).max(1) as f64, "video_paths": all_videos },
    }))
}

fn frac(a: usize, n: usize) -> f64 {
    if n == 0 {
        0.0
    } else {
        a as f64 / n as f64
    }
}

fn pct(a: usize, n: usize) -> f64 {
    100.0 * frac(a, n)
}

pub fn print_table(info: &serde_json::Value) {
    println!("| task | instruction | success | episodes |");
    println!("|---:|---|---:|---:|");
    for t in info["per_task"].as_array().into_iter().flatten() {
        println!("| {} | {} | {:.1}% | {} |", t["task_id"], t["language"].as_str().unwrap_or(""), t["pc_success"].as_f64().unwrap_or(0.0), t["n_episodes"]);
    }
    let o = &info["overall"];
    println!("| all | | **{:.1}%** | {} |", o["pc_success"].as_f64().unwrap_or(0.0), o["n_episodes"]);
    if o["infra_failures"].as_u64().unwrap_or(0) > 0 {
        println!("({} episodes lost to infrastructure failures are not counted)", o["infra_failures"]);
    }
}
