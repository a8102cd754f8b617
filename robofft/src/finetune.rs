//! `robofft finetune`: a config (+ `--set` overrides) → a run directory with metrics, checkpoints, plots,
//! videos; `--resume RUN_DIR` continues from `checkpoints/last` exactly (every random stream is derived from
//! (seed, iteration), and the training state holds the optimiser moments, heads and counters).
//! Ctrl-C finishes the running iteration, saves a checkpoint and exits.

use crate::eval::evaluate_libero;
use crate::policy::resolve_policy;
use crate::run_config::{EnvKind, RunConfig};
use crate::run_dir::{utc_timestamp, RunDir};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use robofft_libero_bridge::{LiberoConfig, LiberoEnv, StepLimit};
use robofft_model::weights::Layout;
use robofft_model::Pi0Config;
use robofft_rl::arena::{Arena, Demonstrator};
use robofft_rl::builtin::{arena_config, eval_success, pretrain_builtin_with_progress};
use robofft_rl::env::VecEnv;
use robofft_rl::loaded_policy::LoadedPolicy;
use robofft_rl::pretrain::PretrainConfig;
use robofft_rl::Trainer;
use serde_json::json;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(clap::Args)]
pub struct FinetuneArgs {
    /// Run config (TOML), e.g. configs/quickstart.toml.
    #[arg(long, required_unless_present = "resume")]
    config: Option<PathBuf>,
    /// Override a config value: `--set rl.iterations=20 --set env.num_workers=2` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Continue the run in RUN_DIR from its last checkpoint (its resolved config.toml, plus any --set).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "config")]
    resume: Option<PathBuf>,
    /// The run directory (default: <run.out_dir>/<name>-<timestamp>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Replace an existing, non-empty --run-dir.
    #[arg(long)]
    overwrite: bool,
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
    // A second Ctrl-C kills at once.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_DFL);
    }
}

enum Envs {
    Arena(Arena),
    Libero(Box<LiberoEnv>),
}

impl Envs {
    fn vec_env(&mut self) -> &mut dyn VecEnv {
        match self {
            Envs::Arena(a) => a,
            Envs::Libero(l) => l.as_mut(),
        }
    }
}

/// Builds the policy RL starts from, writing it to `initial_policy/` when the run made it (so a resume
/// neither re-pretrains nor depends on a random seed).
fn start_policy(cfg: &RunConfig, rd: &RunDir, dev: &Device) -> Result<LoadedPolicy> {
    let init_dir = rd.root.join("initial_policy");
    if init_dir.join("model.safetensors").is_file() {
        return LoadedPolicy::from_dir(&init_dir, dev);
    }
    let made = if let Some(p) = &cfg.pretrain {
        if cfg.policy.checkpoint != "builtin:tiny" {
            bail!("[pretrain] starts from policy.checkpoint = \"builtin:tiny\", not `{}`", cfg.policy.checkpoint);
        }
        println!("[pretrain] behaviour cloning the tiny π0 on {} built-in demonstrations, {} steps", p.demos, p.steps);
        let t0 = std::time::Instant::now();
        let pcfg = PretrainConfig { steps: p.steps, batch_size: p.batch_size, lr: p.lr, seed: cfg.rl.seed, ..Default::default() };
        let bar = crate::progress::steps_bar(p.steps as u64, "BC");
        let (pre, curve) = pretrain_builtin_with_progress(&Pi0Config::tiny(), None, &Demonstrator::default(), p.demos, &pcfg, dev, &|s, loss| {
            bar.set_position(s as u64);
            bar.set_message(format!("loss {loss:.3}"));
        })?;
        bar.finish_and_clear();
        println!("[pretrain] loss {:.3} → {:.3} in {:.0} s", curve[0], curve.last().copied().unwrap_or(f32::NAN), t0.elapsed().as_secs_f64());
        Some(LoadedPolicy { source: "builtin:tiny + behaviour cloning".into(), ..pre })
    } else if cfg.policy.checkpoint == "builtin:tiny" {
        Some(resolve_policy("builtin:tiny", "", cfg.rl.seed, dev)?)
    } else {
        None
    };
    match made {
        Some(p) => {
            let tmp = rd.root.join(".tmp-initial_policy");
            let _ = std::fs::remove_dir_all(&tmp);
            p.write(&tmp, &p.params, Layout::Lerobot, DType::F32, "robofft", cfg.rl.rollout.replan_steps)?;
            std::fs::rename(&tmp, &init_dir)?;
            Ok(p)
        }
        None => resolve_policy(&cfg.policy.checkpoint, &cfg.policy.revision, cfg.rl.seed, dev),
    }
}

fn make_env(cfg: &RunConfig, model_cfg: &Pi0Config) -> Result<Envs> {
    Ok(match cfg.env.kind {
        EnvKind::Arena => Envs::Arena(Arena::new(arena_config(model_cfg), cfg.rl.rollout.num_envs)),
        EnvKind::Libero => Envs::Libero(Box::new(LiberoEnv::new(LiberoConfig {
            suite: cfg.env.suite()?,
            tasks: cfg.env.tasks.clone(),
            num_envs: cfg.rl.rollout.num_envs,
            num_workers: cfg.env.num_workers,
            step_limit: cfg.env.step_limit()?,
            num_steps_wait: cfg.env.num_steps_wait,
            fast_render: cfg.env.fast_render,
            num_cameras: model_cfg.num_cameras,
            record_frames: cfg.eval.videos > 0,
            ..Default::default()
        })?)),
    })
}

/// Held-out evaluation with the ODE sampler: `eval/success` (fraction) and friends.
fn run_eval(cfg: &RunConfig, trainer: &Trainer, start: &LoadedPolicy, envs: &mut Envs, rd: &RunDir, iteration: usize) -> Result<Vec<(String, f64)>> {
    let rl = &cfg.rl;
    match envs {
        Envs::Arena(_) => {
            let s = eval_success(&trainer.model, &start.io, cfg.eval.episodes, rl.rollout.denoise_steps.max(10), rl.rollout.replan_steps, 50, rl.seed)?;
            Ok(vec![("eval/success".into(), s), ("eval/episodes".into(), cfg.eval.episodes as f64)])
        }
        Envs::Libero(env) => {
            let tasks = if !cfg.eval.tasks.is_empty() {
                cfg.eval.tasks.clone()
            } else if !cfg.env.tasks.is_empty() {
                cfg.env.tasks.clone()
            } else {
                (0..env.tasks.len()).collect()
            };
            let limit = std::mem::replace(&mut env.cfg.step_limit, cfg.eval.max_steps.map(StepLimit::Custom).unwrap_or(StepLimit::Eval));
            let out = rd.root.join("eval").join(format!("iteration_{iteration:06}"));
            let videos = rd.root.join("videos").join(format!("iteration_{iteration:06}"));
            let info = evaluate_libero(&trainer.model, &start.io, env, &tasks, cfg.eval.episodes, 10, rl.rollout.replan_steps, cfg.eval.videos, &videos, 7);
            env.cfg.step_limit = limit;
            let info = info?;
            std::fs::create_dir_all(&out)?;
            robofft_model::checkpoint::write_atomic(&out.join("eval_info.json"), serde_json::to_string_pretty(&info)?.as_bytes())?;
            let o = &info["overall"];
            Ok(vec![
                ("eval/success".into(), o["pc_success"].as_f64().unwrap_or(0.0) / 100.0),
                ("eval/episodes".into(), o["n_episodes"].as_f64().unwrap_or(0.0)),
                ("eval/episode_len".into(), o["episode_len_mean"].as_f64().unwrap_or(0.0)),
                ("eval/infra_failures".into(), o["infra_failures"].as_f64().unwrap_or(0.0)),
            ])
        }
    }
}

pub fn run(args: FinetuneArgs) -> Result<()> {
    let (cfg, rd) = match &args.resume {
        Some(dir) => {
            let path = dir.join("config.toml");
            if !path.is_file() {
                bail!("{} is not a robofft run directory (no config.toml)", dir.display());
            }
            (RunConfig::load(&path, &args.set)?, RunDir { root: dir.clone() })
        }
        None => {
            let cfg = RunConfig::load(args.config.as_deref().expect("clap: --config or --resume"), &args.set)?;
            let root = args.run_dir.clone().unwrap_or_else(|| cfg.run.out_dir.join(format!("{}-{}", cfg.name, utc_timestamp())));
            if root.exists() && std::fs::read_dir(&root)?.next().is_some() {
                if !args.overwrite {
                    bail!(
                        "{} already exists and is not empty: continue it with --resume {}, or pass --overwrite to replace it",
                        root.display(),
                        root.display()
                    );
                }
                std::fs::remove_dir_all(&root).with_context(|| format!("removing {}", root.display()))?;
            }
            std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
            (cfg, RunDir { root })
        }
    };
    run_in(cfg, rd, args.resume.is_some())
}

/// Runs (or, with `resume`, continues) the run `cfg` in `rd`.
pub fn run_in(cfg: RunConfig, rd: RunDir, resume: bool) -> Result<()> {
    let dev = Device::Cpu;
    robofft_model::checkpoint::write_atomic(&rd.root.join("config.toml"), cfg.to_resolved_toml()?.as_bytes())?;
    unsafe {
        libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t);
    }

    let start = start_policy(&cfg, &rd, &dev)?;
    println!(
        "[finetune] run {} — policy {}, {:?} on {:?} with {} envs, {} iterations",
        rd.root.display(),
        start.source,
        cfg.rl.algorithm,
        cfg.env.kind,
        cfg.rl.rollout.num_envs,
        cfg.rl.iterations
    );
    let mut envs = make_env(&cfg, start.cfg())?;
    let mut trainer = Trainer::new(cfg.rl.clone(), start.cfg(), start.params.clone(), &dev)?;
    let update_bar = crate::progress::steps_bar(0, "update");
    {
        let bar = update_bar.clone();
        trainer.on_update_step = Some(Box::new(move |done, planned| {
            bar.set_length(planned as u64);
            bar.set_position(done as u64);
            if done == planned {
                bar.reset();
            }
        }));
    }
    let mut env_steps = 0u64;
    match rd.last_checkpoint()? {
        Some((it, dir)) if resume => {
            let c = trainer.load_training_state(&dir.join("training_state"), &dev)?;
            env_steps = c.env_steps;
            rd.truncate_metrics(it)?;
            println!("[finetune] resumed from {} (iteration {it}, {env_steps} env steps)", dir.display());
        }
        _ => {
            rd.truncate_metrics(0)?;
            if cfg.eval.every > 0 {
                let ev = run_eval(&cfg, &trainer, &start, &mut envs, &rd, 0)?;
                println!("[eval] iteration 0: success {:.1}%", 100.0 * ev[0].1);
                let mut rec = json!({ "iteration": 0, "env_steps": 0 });
                for (k, v) in ev {
                    rec[k] = json!(v);
                }
                rd.append_metrics(&rec)?;
            }
        }
    }

    let total = cfg.rl.iterations;
    while trainer.iteration < total {
        if let Envs::Libero(env) = &mut envs {
            env.progress = Some(crate::progress::bar((cfg.rl.rollout.num_envs * cfg.rl.rollout.episodes_per_env) as u64, "rollout"));
        }
        let m = trainer.iterate(&start.io, envs.vec_env())?;
        if let Envs::Libero(env) = &mut envs {
            if let Some(p) = env.progress.take() {
                p.finish_and_clear();
            }
        }
        let it = trainer.iteration;
        let counted = m["env/episodes"] - m.get("env/infra_failures").copied().unwrap_or(0.0);
        env_steps += (m["env/episode_len"] * counted).round() as u64;
        let mut rec = json!({ "iteration": it, "env_steps": env_steps });
        for (k, v) in &m {
            if k != "iteration" {
                rec[k] = json!(v);
            }
        }
        let interrupted = INTERRUPTED.load(Ordering::SeqCst);
        let last = it == total;
        if !interrupted && cfg.eval.every > 0 && (it % cfg.eval.every == 0 || last) || (last && cfg.eval.every == 0) {
            for (k, v) in run_eval(&cfg, &trainer, &start, &mut envs, &rd, it)? {
                rec[k] = json!(v);
            }
        }
        rd.append_metrics(&rec)?;
        let g = |k: &str| m.get(k).copied().unwrap_or(f64::NAN);
        let eval = rec.get("eval/success").and_then(|v| v.as_f64()).map(|s| format!("  eval {:.1}%", 100.0 * s)).unwrap_or_default();
        println!(
            "[it {it:>4}/{total}] success {:.2}  len {:.0}  ratio {:.3} [{:.2}, {:.2}]  clip {:.2}  KL(ref) {:.4}  KL(old) {:.4}  loss π {:.4} V {:.4}  EV {:.2}  {:.1}s + {:.1}s{eval}",
            g("env/success_once"),
            g("env/episode_len"),
            g("train/actor/ratio"),
            g("train/actor/ratio_min"),
            g("train/actor/ratio_max"),
            g("train/actor/clip_fraction"),
            g("train/actor/kl_ref"),
            g("train/actor/approx_kl"),
            g("train/actor/policy_loss"),
            g("train/critic/value_loss"),
            g("train/critic/explained_variance"),
            g("time/rollout_s"),
            g("time/update_s"),
        );
        if it % cfg.run.save_every == 0 || last || interrupted {
            let dir = rd.save_checkpoint(it, |tmp| {
                start.write(&tmp.join("pretrained_model"), &trainer.params, Layout::Lerobot, DType::F32, "robofft", cfg.rl.rollout.replan_steps)?;
                trainer.save_training_state(&tmp.join("training_state"), env_steps)?;
                Ok(())
            })?;
            rd.prune(cfg.run.keep)?;
            if let Err(e) = crate::plots::write_plots(&rd) {
                tracing::warn!("plots not written: {e:#}");
            }
            if interrupted {
                println!("[finetune] interrupted: saved {}; continue with `robofft finetune --resume {}`", dir.display(), rd.root.display());
                return Ok(());
            }
        }
    }
    summary(&rd)?;
    Ok(())
}

/// Before/after table from the metrics file.
fn summary(rd: &RunDir) -> Result<()> {
    let recs = rd.read_metrics()?;
    let evals: Vec<(u64, f64)> = recs.iter().filter_map(|r| Some((r["iteration"].as_u64()?, r.get("eval/success")?.as_f64()?))).collect();
    println!("[finetune] done: {}", rd.root.display());
    if let (Some(first), Some(last)) = (evals.first(), evals.last()) {
        println!("      | policy                 | held-out success |");
        println!("      |------------------------|------------------|");
        println!("      | iteration {:>4}         | {:>15.1}% |", first.0, 100.0 * first.1);
        if last.0 != first.0 {
            println!("      | iteration {:>4}         | {:>15.1}% |", last.0, 100.0 * last.1);
        }
    }
    if let Some((it, dir)) = rd.last_checkpoint()? {
        println!("      last checkpoint: {} (iteration {it}); export with `robofft export --run {} --out DIR`", dir.display(), rd.root.display());
    }
    Ok(())
}
