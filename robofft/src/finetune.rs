//! `robofft finetune`: a config (+ `--set` overrides) → a run directory with metrics, checkpoints, plots,
//! videos; `--resume RUN_DIR` continues from `checkpoints/last` exactly (every random stream is derived from
//! (seed, iteration), and the training state holds the optimiser moments, heads and counters).
//! Ctrl-C finishes the running iteration, saves a checkpoint and exits.

use crate::run_config::RunConfig;
use crate::run_dir::{utc_timestamp, RunDir};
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

/// Runs (or, with `resume`, continues) the run `cfg` in `rd`; Ctrl-C finishes the running iteration, saves
/// it and stops.
pub fn run_in(cfg: RunConfig, rd: RunDir, resume: bool) -> Result<()> {
    robofft_model::checkpoint::write_atomic(&rd.root.join("config.toml"), cfg.to_resolved_toml()?.as_bytes())?;
    unsafe {
        libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t);
    }
    let mut run = Run::open(cfg, rd)?;
    run.resume_or_start(resume)?;
    run.run(&|| INTERRUPTED.load(Ordering::SeqCst))?;
    Ok(())
}
