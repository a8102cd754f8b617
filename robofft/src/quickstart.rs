//! `robofft quickstart`: the embedded default job — `configs/quickstart.toml` (compiled in) run by
//! `robofft finetune`: the tiny π0 behaviour-cloned on the built-in arena's imperfect demonstrations
//! (`builtin:arena_bc`, compiled in) finetuned with RoboFFT, a before/after held-out success table, and the
//! finetuned checkpoint exported. With `--policy mlp`, the second policy family's job instead: the state-input
//! MLP flow policy behaviour-cloned from random weights on the arena's state-only variant, then RoboFFT through
//! the same trainer (`robofft_rl::builtin::StateArenaJob`), over several seeds, with a table and a figure.

use anyhow::{bail, Result};
use robofft_rl::builtin::{run_state_arena, CurvePoint, StateArenaJob, StateArenaRun};
use robofft_run::run_config::RunConfig;
use robofft_run::run_dir::{utc_timestamp, RunDir};
use std::path::PathBuf;

const QUICKSTART_TOML: &str = include_str!("../../configs/quickstart.toml");

#[derive(clap::Args)]
pub struct QuickstartArgs {
    /// Override a config value, as with `robofft finetune --set` (e.g. `rl.iterations=100`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Where the finetuned checkpoint is exported (lerobot layout); with `--policy mlp`, where its figure
    /// (`curves.png`) and table (`summary.md`) are written [default: checkpoints/quickstart; runs/quickstart_mlp].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Which policy family: π0 (the tiny π0 on the rendered arena) or the state-input MLP flow policy on the
    /// arena's state-only variant.
    #[arg(long, value_enum, default_value_t = QuickstartPolicy::Pi0)]
    policy: QuickstartPolicy,
    /// `--policy mlp`: seeds run one after the other (0, 1, …), BC's and RL's [default: 3]. π0's job runs one
    /// seed, `rl.seed` (`--set rl.seed=N`).
    #[arg(long)]
    seeds: Option<u64>,
    /// Replace what an earlier quickstart wrote at --out (a robofft checkpoint or report, nothing else).
    #[arg(long)]
    force: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum QuickstartPolicy {
    Pi0,
    Mlp,
}

pub fn run(args: QuickstartArgs) -> Result<()> {
    if args.policy == QuickstartPolicy::Mlp {
        return run_mlp(args);
    }
    if let Some(n) = args.seeds {
        bail!("--seeds {n} is read by --policy mlp only; π0's quickstart runs one seed: give it with --set rl.seed=N");
    }
    let out = args.out.unwrap_or_else(|| PathBuf::from("checkpoints/quickstart"));
    let cfg = RunConfig::parse(QUICKSTART_TOML, &args.set)?;
    // Checked before the run, not after it: the export replaces only a checkpoint robofft wrote there (an
    // earlier quickstart's), and only with --force, never a directory of other files.
    crate::export::check_out_dir(&out, args.force)?;
    let root = cfg.run.out_dir.join(format!("{}-{}", cfg.name, utc_timestamp()));
    std::fs::create_dir_all(&root).map_err(|e| anyhow::anyhow!("creating {}: {e}", root.display()))?;
    let rd = RunDir { root: root.clone() };
    let lock = rd.lock()?;
    rd.mark()?;
    robofft_run::finetune::run_in(cfg, rd, false, lock, &[])?;
    crate::export::export_run(&root, None, &out, robofft_model::weights::Layout::Lerobot, candle_core::DType::F32, args.force)?;
    println!("exported the finetuned policy to {} (lerobot layout); run directory {}", out.display(), root.display());
    Ok(())
}

/// Files `--policy mlp` writes into its `--out` directory, a robofft report directory (`owned::prepare_report_dir`).
const MLP_FIGURE: &str = "curves.png";
const MLP_SUMMARY: &str = "summary.md";

/// `--policy mlp`: the job of `StateArenaJob::default()` for `--seeds` seeds, each on a fresh state-only arena
/// from the env factory; prints each evaluation, then the table, and writes the figure and the table.
fn run_mlp(args: QuickstartArgs) -> Result<()> {
    if !args.set.is_empty() {
        bail!("--set overrides configs/quickstart.toml, π0's job; --policy mlp runs the built-in StateArenaJob (rl/src/builtin.rs) and takes no --set");
    }
    let seeds = args.seeds.unwrap_or(3);
    if seeds == 0 {
        bail!("--seeds = 0: at least one seed is needed");
    }
    let out = args.out.unwrap_or_else(|| PathBuf::from("runs/quickstart_mlp"));
    let job = StateArenaJob::default();
    let section: robofft_libero_bridge::EnvSection = serde_json::from_value(serde_json::json!({ "kind": "arena", "observation": "state" }))?;
    let facts = robofft_libero_bridge::factory::RunFacts {
        num_envs: job.rl.rollout.num_envs,
        eval_tasks: &[],
        eval_episodes: job.eval_episodes,
        pretrain: true,
        replan_steps: job.rl.rollout.replan_steps,
    };
    section.validate(&facts)?;
    // A report directory: refused unless absent, empty, or a report robofft wrote with nothing else in it, so
    // a user's own `curves.png` or `summary.md` there is never replaced.
    if robofft_model::owned::check_report_dir(&out, &[])? == robofft_model::owned::Existing::Owned && !args.force {
        bail!("{} already holds a robofft report (an earlier quickstart's); pass --force to replace it", out.display());
    }
    let t0 = std::time::Instant::now();
    let mut runs = Vec::new();
    for seed in 0..seeds {
        let mut env = robofft_libero_bridge::make_env_for(&section, job.rl.rollout.num_envs, job.mlp.cameras, false)?;
        let run = run_state_arena(&job, seed, &mut *env, &candle_core::Device::Cpu, &mut |p: &CurvePoint| {
            println!("[mlp seed {seed}] iteration {:>3}  {:>6} env steps  held-out success {:.1}%", p.iteration, p.env_steps, p.success * 100.0)
        })?;
        runs.push(run);
    }
    let table = mlp_table(&job, &runs);
    print!("{table}");
    let series: Vec<(String, Vec<(f64, f64)>)> =
        runs.iter().map(|r| (format!("seed {}", r.seed), r.curve.iter().map(|p| (p.env_steps as f64, p.success * 100.0)).collect())).collect();
    let series: Vec<(&str, Vec<(f64, f64)>)> = series.iter().map(|(n, p)| (n.as_str(), p.clone())).collect();
    // Checked again now that there is something to write, and made.
    robofft_model::owned::prepare_report_dir(&out, &[])?;
    robofft_run::plots::write_figure(&out.join(MLP_FIGURE), "MLP flow policy, state-only arena: held-out success (%)", &series)?;
    let summary = format!(
        "# MLP flow policy on the state-only arena\n\nWritten by `robofft quickstart --policy mlp --seeds {} --out {}` ({:.0} s on this machine).\n\n{table}\n![held-out success against env steps]({MLP_FIGURE})\n",
        seeds,
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    robofft_model::fsio::write_atomic(&out.join(MLP_SUMMARY), summary.as_bytes())?;
    robofft_model::owned::write_marker(&out, robofft_model::owned::Kind::Report)?;
    println!("wrote {} and {} in {}", MLP_FIGURE, MLP_SUMMARY, out.display());
    Ok(())
}

/// The job's settings and each evaluation's held-out success per seed, with the mean ± sd, as markdown.
fn mlp_table(job: &StateArenaJob, runs: &[StateArenaRun]) -> String {
    let m = &job.mlp;
    let mut t = format!(
        "MLP {}×{} (width × hidden layers), {} time features, state {} → chunks {}×{}; BC {} steps on {} demonstrations; {:?} (arena_robofft with KL β {}, α {}, N_mc {}) {} iterations × {} episodes; {} held-out episodes per evaluation.\n\n",
        m.width,
        m.depth,
        m.time_features,
        m.state_dim,
        m.action_horizon,
        m.action_dim,
        job.pretrain.steps,
        job.demos,
        job.rl.algorithm,
        job.rl.surrogate.kl_beta,
        job.rl.surrogate.alpha_ratio,
        job.rl.surrogate.n_mc,
        job.rl.iterations,
        job.rl.rollout.num_envs * job.rl.rollout.episodes_per_env,
        job.eval_episodes
    );
    t += "| iteration | env steps (mean) |";
    for r in runs {
        t += &format!(" seed {} |", r.seed);
    }
    t += " mean ± sd |\n|---|---|";
    t += &"---|".repeat(runs.len() + 1);
    t += "\n";
    for (i, p) in runs[0].curve.iter().enumerate() {
        let at: Vec<&CurvePoint> = runs.iter().filter_map(|r| r.curve.get(i)).collect();
        let v: Vec<f64> = at.iter().map(|p| p.success * 100.0).collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let sd = if v.len() > 1 { (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt() } else { 0.0 };
        let steps = at.iter().map(|p| p.env_steps as f64).sum::<f64>() / at.len() as f64;
        let name = if p.iteration == 0 { "0 (BC)".to_string() } else { p.iteration.to_string() };
        t += &format!("| {name} | {steps:.0} |");
        for x in &v {
            t += &format!(" {x:.1}% |");
        }
        t += &format!(" {mean:.1} ± {sd:.1}% |\n");
    }
    t
}
