//! `robofft eval`: openpi's LIBERO protocol (`robofft_libero_bridge::libero_eval`, its constants in
//! `robofft_env::evaluation`) — per task the benchmark's fixed init states (trial i uses init state i), 10
//! no-op warm-up steps, a policy call every 5 actions, the suite's max steps, ODE sampling, fixed seeds.
//! Prints a per-task success table and writes `eval_info.json` (lerobot's layout: per_task, per_group,
//! overall) and up to N videos per task.

use crate::video::write_video;
use anyhow::{ensure, Context, Result};
use robofft_env::evaluation::{EvalProtocol, EVAL_DENOISE_STEPS, EVAL_REPLAN_STEPS, LIBERO_EVAL_SEED, LIBERO_TRIALS};
use robofft_env::report::EvalReport;
use robofft_libero_bridge::{evaluate_libero, LiberoConfig, LiberoEnv, StepLimit, Suite};
use robofft_policy::actor::OdeActor;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Where the model runs: cpu, cuda or cuda:N (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: crate::device::DeviceSpec,
    /// Checkpoint directory or Hugging Face hub id.
    #[arg(long)]
    checkpoint: String,
    /// `f32`; `bf16`: the weights' matrices kept in bf16 (half the memory; products in f32); `bf16-compute`:
    /// kept and multiplied in bf16, as openpi runs its frozen weights.
    #[arg(long, default_value = "f32")]
    precision: crate::choices::PrecisionArg,
    /// With a hub id: the branch, tag or commit.
    #[arg(long, default_value = "main")]
    revision: String,
    /// libero_spatial | libero_object | libero_goal | libero_10 | libero_90
    #[arg(long, conflicts_with = "robomimic", required_unless_present = "robomimic")]
    suite: Option<String>,
    /// Instead of LIBERO: a Robomimic task (lift | can | square | transport) on robosuite, held-out episodes
    /// (`--episodes`), a state policy (the flow MLP bundle).
    #[arg(long)]
    robomimic: Option<String>,
    /// With --robomimic: held-out episodes (episode ids 2^50 + 0..N, never trained on).
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Comma-separated task ids (default: all of the suite).
    #[arg(long)]
    tasks: Option<String>,
    /// Trials per task (init states 0..trials; openpi: 50).
    #[arg(long, default_value_t = LIBERO_TRIALS)]
    trials: usize,
    /// Worker processes (one env each unless --envs says otherwise).
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Environments in all, spread over the workers (default: one per worker).
    #[arg(long)]
    envs: Option<usize>,
    /// Run the workers as Ray actors on this cluster (the head's `host:port`, or `auto`); `--workers` is then
    /// the number of actors (README "Many machines").
    #[arg(long)]
    ray_address: Option<String>,
    /// With --ray-address: custom resources each actor needs, as JSON (e.g. `{"sim": 1}`).
    #[arg(long, default_value = "{}")]
    ray_resources: String,
    /// With --ray-address: where actors listen, `node` (their node's cluster address), `loopback` or an IP.
    #[arg(long, default_value = "node")]
    ray_host: String,
    /// With --ray-address: how often Ray may restart each actor.
    #[arg(long, default_value_t = 3)]
    ray_max_restarts: u32,
    /// Videos kept per task.
    #[arg(long, default_value_t = 0)]
    video: usize,
    /// Output directory (default: runs/eval-<suite>-<timestamp>): new, empty, or an earlier `eval --out`
    /// holding nothing else (a robofft report directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Denoising steps of the ODE sampler.
    #[arg(long, default_value_t = EVAL_DENOISE_STEPS)]
    denoise_steps: usize,
    /// Actions per policy call (LIBERO: openpi's 5; Robomimic: the task's act_steps, the only value it takes).
    #[arg(long)]
    replan_steps: Option<usize>,
    /// Override the suite's max steps.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Seed of the environments and the sampler's noise (openpi's LIBERO evaluation seed by default).
    #[arg(long, default_value_t = LIBERO_EVAL_SEED)]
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
    let dev = args.device.open()?;
    crate::finetune::install_stop_handler();
    if let Some(task) = &args.robomimic {
        return run_robomimic(&args, task, &dev);
    }
    let suite = Suite::parse(args.suite.as_deref().context("--suite or --robomimic is required")?)?;
    let replan_steps = args.replan_steps.unwrap_or(EVAL_REPLAN_STEPS);
    let tasks = match &args.tasks {
        Some(t) => parse_tasks(t)?,
        None => (0..suite.num_tasks()).collect(),
    };
    let precision = args.precision.into();
    let opts =
        robofft_policy::LoadOptions { revision: &args.revision, tokenizer: args.tokenizer.as_deref(), precision, ..robofft_policy::LoadOptions::new(&dev) };
    let mut policy = robofft_policy::load(&args.checkpoint, &opts)?;
    if let Some(d) = args.delta_actions {
        policy.io.delta_action_mask = robofft_policy::conventions::delta_mask(d);
    }
    println!("{}: {}; delta mask {:?}", policy.source, policy.io_report, policy.io.delta_action_mask);
    let pcfg = policy.pi0_cfg().context("LIBERO evaluates π0 / π0.5 policies (a state policy: --robomimic TASK)")?.clone();
    ensure!(
        pcfg.action_dim >= 7 && pcfg.num_cameras >= 2,
        "{}: LIBERO needs ≥ 7 action dims and ≥ 2 cameras, the model has {} and {}",
        policy.source,
        pcfg.action_dim,
        pcfg.num_cameras
    );
    let model = robofft_model::Pi0::new(&pcfg, &policy.params, &dev)?;
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(format!("eval-{}-{}", suite.name(), crate::run_dir::utc_timestamp())));
    // A report directory (its table and videos), checked before any work: a user's directory is never
    // written into, and a report robofft wrote is replaced only where it holds nothing else.
    robofft_model::owned::refuse_overlap(&out, "--out", &[("--checkpoint", std::path::Path::new(&args.checkpoint))])?;
    robofft_model::owned::check_report_dir(&out, &["videos"])?;
    let envs = args.envs.unwrap_or(args.workers);
    let step_limit = args.max_steps.map(StepLimit::Custom).unwrap_or(StepLimit::Eval);
    let ray = match &args.ray_address {
        None => None,
        Some(address) => {
            let section = robofft_libero_bridge::factory::RaySection {
                address: address.clone(),
                actors: Some(args.workers),
                envs_per_actor: None,
                resources: serde_json::from_str(&args.ray_resources)
                    .with_context(|| format!("--ray-resources {:?} is not a JSON object of resource amounts (e.g. {{\"sim\": 1}})", args.ray_resources))?,
                max_restarts: args.ray_max_restarts,
                host: args.ray_host.clone(),
            };
            section.validate(envs, args.workers).context("--ray-address / --ray-* / --workers")?;
            Some(section.config(envs, args.workers, robofft_libero_bridge::ray::run_namespace())?)
        }
    };
    let cfg = LiberoConfig {
        suite,
        tasks: tasks.clone(),
        num_envs: envs,
        num_workers: args.workers,
        step_limit,
        seed: args.seed,
        fast_render: args.fast_render,
        num_cameras: pcfg.num_cameras,
        record_frames: args.video > 0,
        ray,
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
    let protocol = EvalProtocol {
        tasks: tasks.clone(),
        episodes: args.trials,
        denoise_steps: args.denoise_steps,
        replan_steps,
        seed: args.seed,
        max_steps: args.max_steps,
        videos_per_task: args.video,
    };
    let stop = crate::finetune::stop_requested;
    let mut actor = OdeActor { stop: Some(&stop), ..OdeActor::new(&model, &policy.io, args.denoise_steps, replan_steps) };
    let bar = crate::progress::bar((tasks.len() * args.trials) as u64, "eval");
    let mut successes = 0;
    let mut on_end = |r: &robofft_env::EpisodeRecord| {
        bar.inc(1);
        successes += r.success as usize;
        bar.set_message(format!("{successes} successes"));
    };
    let report = evaluate_libero(&mut env, &mut actor, &protocol, &mut on_end);
    bar.finish_and_clear();
    let mut report = report?;
    // The results first: whatever happens to the directory now, the table has been seen.
    print_table(&report);
    // Checked again now that there is something to write (the directory may have changed meanwhile).
    robofft_model::owned::prepare_report_dir(&out, &["videos"])?;
    report.write_videos(&out, &out.join("videos"), &write_video)?;
    robofft_model::fsio::write_atomic(&out.join("eval_info.json"), serde_json::to_string_pretty(&report.to_json())?.as_bytes())?;
    robofft_model::owned::write_marker(&out, robofft_model::owned::Kind::Report)?;
    println!("wrote {}", out.join("eval_info.json").display());
    Ok(())
}

/// `eval --robomimic TASK`: a state policy on robosuite's held-out episodes (`robomimic_env::evaluate_robomimic`),
/// the policy's widths checked against the task's before any simulator starts.
fn run_robomimic(args: &EvalArgs, task: &str, dev: &candle_core::Device) -> Result<()> {
    use robofft_libero_bridge::robomimic_env::{evaluate_robomimic, RobomimicConfig, RobomimicEnv, Task, EVAL_SEED};
    let task = Task::parse(task).map_err(|e| anyhow::anyhow!("--robomimic: {e}"))?;
    ensure!(
        args.tasks.is_none() && args.video == 0 && !args.fast_render && args.delta_actions.is_none(),
        "--tasks, --video, --fast-render and --delta-actions are LIBERO's"
    );
    let opts = robofft_policy::LoadOptions {
        revision: &args.revision,
        tokenizer: args.tokenizer.as_deref(),
        precision: args.precision.into(),
        ..robofft_policy::LoadOptions::new(dev)
    };
    let policy = robofft_policy::load(&args.checkpoint, &opts)?;
    crate::runner::check_policy_fits_env(&policy, &robofft_libero_bridge::EnvKind::Robomimic, Some(task))?;
    let replan_steps = args.replan_steps.unwrap_or(task.act_steps());
    ensure!(
        replan_steps == task.act_steps(),
        "--replan-steps {replan_steps}: Robomimic {} runs chunks of {} actions (DPPO's act_steps, which its success criterion counts)",
        task.name(),
        task.act_steps()
    );
    ensure!(args.episodes >= 1, "--episodes 0: evaluate at least one episode");
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(format!("eval-robomimic_{}-{}", task.name(), crate::run_dir::utc_timestamp())));
    robofft_model::owned::refuse_overlap(&out, "--out", &[("--checkpoint", std::path::Path::new(&args.checkpoint))])?;
    robofft_model::owned::check_report_dir(&out, &[])?;
    let model = robofft_rl::policies::architecture(&policy.arch).build(&policy.params, dev)?;
    let envs = args.envs.unwrap_or(args.workers);
    ensure!(
        args.ray_address.is_none(),
        "--ray-address with --robomimic: run the evaluation inside a finetuning run on Ray (env.backend = \"ray\"), or locally here"
    );
    let mut env = RobomimicEnv::new(RobomimicConfig { task, num_envs: envs, num_workers: args.workers, ..Default::default() })?;
    println!(
        "evaluating {} on Robomimic {}, {} held-out episodes, {envs} envs in {} workers → {}",
        policy.source,
        task.name(),
        args.episodes,
        args.workers,
        out.display()
    );
    let seed = if args.seed == LIBERO_EVAL_SEED { EVAL_SEED } else { args.seed };
    let protocol =
        EvalProtocol { tasks: vec![], episodes: args.episodes, denoise_steps: args.denoise_steps, replan_steps, seed, max_steps: None, videos_per_task: 0 };
    let stop = crate::finetune::stop_requested;
    let mut actor = OdeActor { stop: Some(&stop), ..OdeActor::new(&*model, &policy.io, args.denoise_steps, replan_steps) };
    let bar = crate::progress::bar(args.episodes as u64, "eval");
    let mut on_end = |_: &robofft_env::EpisodeRecord| bar.inc(1);
    let report = evaluate_robomimic(&mut env, &mut actor, &protocol, &mut on_end);
    bar.finish_and_clear();
    let report = report?;
    print_table(&report);
    robofft_model::owned::prepare_report_dir(&out, &[])?;
    robofft_model::fsio::write_atomic(&out.join("eval_info.json"), serde_json::to_string_pretty(&report.to_json())?.as_bytes())?;
    robofft_model::owned::write_marker(&out, robofft_model::owned::Kind::Report)?;
    println!("wrote {}", out.join("eval_info.json").display());
    Ok(())
}

pub fn print_table(report: &EvalReport) {
    for line in report.table() {
        println!("{line}");
    }
}
