//! `robofft finetune`: a config (+ `--set` overrides) → a run directory with metrics, checkpoints, plots,
//! videos; `--resume RUN_DIR` continues from `checkpoints/last` exactly (every random stream is derived from
//! (seed, iteration), and the training state holds the optimiser moments, heads and counters).
//! Ctrl-C finishes the running iteration, saves a checkpoint and exits.

use crate::run_config::RunConfig;
use crate::run_dir::{utc_timestamp, RunDir, RunLock};
use crate::runner::Run;
use anyhow::{bail, Context, Result};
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

pub fn run(args: FinetuneArgs) -> Result<()> {
    match &args.resume {
        Some(dir) => {
            let path = dir.join("config.toml");
            if !path.is_file() {
                bail!("{} is not a robofft run directory (no config.toml)", dir.display());
            }
            let rd = RunDir { root: dir.clone() };
            let lock = rd.lock()?;
            // Validated before anything is written: a refused --set leaves the run as it was.
            let cfg = RunConfig::load(&path, &args.set)?;
            run_in(cfg, rd, true, lock)
        }
        None => {
            let cfg = RunConfig::load(args.config.as_deref().context("--config or --resume is required")?, &args.set)?;
            let root = args.run_dir.clone().unwrap_or_else(|| cfg.run.out_dir.join(format!("{}-{}", cfg.name, utc_timestamp())));
            if root.exists() && !root.is_dir() {
                bail!("--run-dir {} is a file, not a directory", root.display());
            }
            let existed = root.exists();
            std::fs::create_dir_all(&root).with_context(|| format!("creating the run directory {}", root.display()))?;
            let rd = RunDir { root: root.clone() };
            let lock = rd.lock()?;
            let contents = run_contents(&root)?;
            if !contents.is_empty() {
                if !args.overwrite {
                    bail!(
                        "{} already exists and is not empty: continue it with --resume {}, or pass --overwrite to replace it",
                        root.display(),
                        root.display()
                    );
                }
                for p in contents {
                    let r = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
                    r.with_context(|| format!("removing {} (--overwrite)", p.display()))?;
                }
            }
            // An initial policy that is a copy of a built-in one costs nothing to make again; a behaviour-cloned one is work.
            let copied_start = cfg.pretrain.is_none();
            let result = run_in(cfg, rd, false, lock);
            // A run that failed before it produced anything leaves no empty directory behind.
            let nothing_made = |p: &PathBuf| {
                p.ends_with("config.toml")
                    || (p.ends_with("metrics.jsonl") && std::fs::metadata(p).is_ok_and(|m| m.len() == 0))
                    || (copied_start && p.ends_with("initial_policy"))
            };
            if result.is_err() && !existed && run_contents(&root).is_ok_and(|c| c.iter().all(nothing_made)) {
                let _ = std::fs::remove_dir_all(&root);
            }
            result
        }
    }
}

/// What a run directory holds, apart from its lock file.
fn run_contents(root: &std::path::Path) -> Result<Vec<PathBuf>> {
    Ok(std::fs::read_dir(root)
        .with_context(|| format!("reading {}", root.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n != ".lock"))
        .collect())
}

/// Runs (or, with `resume`, continues) the run `cfg` in `rd`, whose lock `lock` is held; Ctrl-C finishes
/// the running iteration, saves it and stops. A resumed run's config.toml is rewritten only once its
/// checkpoint has loaded, so a refused change leaves the run resumable as it was.
pub fn run_in(cfg: RunConfig, rd: RunDir, resume: bool, lock: RunLock) -> Result<()> {
    let config_path = rd.root.join("config.toml");
    let resolved = cfg.to_resolved_toml()?;
    if !resume {
        robofft_model::checkpoint::write_atomic(&config_path, resolved.as_bytes())?;
    }
    unsafe {
        libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t);
    }
    let mut run = Run::open(cfg, rd)?;
    run.resume_or_start(resume)?;
    if resume && std::fs::read_to_string(&config_path).ok().as_deref() != Some(resolved.as_str()) {
        robofft_model::checkpoint::write_atomic(&config_path, resolved.as_bytes())?;
    }
    run.run(&|| INTERRUPTED.load(Ordering::SeqCst))?;
    drop(lock);
    Ok(())
}
