//! `robofft finetune`: a config (+ `--set` overrides) → a run directory with metrics, checkpoints, plots,
//! videos; `--resume RUN_DIR` continues from `checkpoints/last` exactly (every random stream is derived from
//! (seed, iteration), and the training state holds the optimiser moments, heads and counters).
//! Ctrl-C (or SIGTERM) is acknowledged at once and honoured at the next safe point: a finished iteration is
//! saved, one part-way through is not; the command then exits with 130 (143), naming where it stopped.

use crate::run_config::RunConfig;
use crate::run_dir::{utc_timestamp, RunDir, RunLock};
use crate::runner::{Ended, Run};
use anyhow::{bail, Context, Result};
use robofft_model::owned;
use std::path::PathBuf;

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
    /// Replace an existing --run-dir that robofft wrote as a run (its `.robofft` marker) and that holds
    /// nothing else; a directory of other files is never replaced.
    #[arg(long)]
    overwrite: bool,
    /// Print the resolved config (presets expanded, --set applied; with --resume, the run's) as TOML and exit,
    /// creating and changing nothing. The output is a config `--config` reads.
    #[arg(long)]
    print_config: bool,
}

/// `Err(Interrupted)` once a stop was requested: the check of loops outside the RL crate (`robofft eval`'s).
pub fn stop_requested() -> Result<()> {
    robofft_rl::interrupt::check()?;
    Ok(())
}

/// Turns Ctrl-C and SIGTERM into a stop request (see `robofft_rl::interrupt`) for the long commands, with
/// signal-hook: the first signal is acknowledged at once on stderr and honoured at the next safe point; a
/// second one (of either kind) takes the signal's default action, ending the process at once.
pub fn install_stop_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        use signal_hook::consts::{SIGINT, SIGTERM};
        const OFF: &str = "a stop request ends the process at once";
        let seen = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        for signal in [SIGINT, SIGTERM] {
            // Registered before the flag's own handler, so it sees the flag as the previous signal left it.
            let registered = signal_hook::flag::register_conditional_default(signal, seen.clone()).and_then(|_| signal_hook::flag::register(signal, seen.clone()));
            if let Err(e) = registered {
                eprintln!("warning: Ctrl-C handling is off ({e}); {OFF}");
                return;
            }
        }
        match signal_hook::iterator::Signals::new([SIGINT, SIGTERM]) {
            Ok(mut signals) => {
                std::thread::spawn(move || {
                    for signal in signals.forever() {
                        robofft_rl::interrupt::request(signal);
                        crate::say_err!(
                            "\nrobofft: stop requested - stopping at the next safe point, within seconds (nothing half-updated is saved); press Ctrl-C again to stop at once"
                        );
                    }
                });
            }
            Err(e) => eprintln!("warning: Ctrl-C handling is off ({e}); {OFF}"),
        }
    });
}

pub fn run(args: FinetuneArgs) -> Result<()> {
    if args.print_config {
        let cfg = match (&args.resume, &args.config) {
            (Some(dir), _) => RunConfig::load(&dir.join("config.toml"), &args.set)?,
            (None, Some(c)) => RunConfig::load(c, &args.set)?,
            (None, None) => bail!("--print-config needs --config or --resume"),
        };
        print!("{}", cfg.to_resolved_toml()?);
        return Ok(());
    }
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
            refuse_unresumable(&RunConfig::load(&path, &[])?, &cfg, &args.set, dir)?;
            run_in(cfg, rd, true, lock, &args.set)
        }
        None => {
            let cfg = RunConfig::load(args.config.as_deref().context("--config or --resume is required")?, &args.set)?;
            let root = args.run_dir.clone().unwrap_or_else(|| cfg.run.out_dir.join(format!("{}-{}", cfg.name, utc_timestamp())));
            if root.exists() && !root.is_dir() {
                bail!("--run-dir {} is a file, not a directory", root.display());
            }
            // The run directory is replaced with --overwrite and written into: never the start policy's home.
            if !cfg.policy.checkpoint.starts_with("builtin:") {
                owned::refuse_overlap(&root, "the run directory", &[("policy.checkpoint", std::path::Path::new(&cfg.policy.checkpoint))])?;
            }
            let existed = root.exists();
            if let Some(pid) = crate::run_dir::lock_holder(&root) {
                bail!(
                    "{} is in use by another robofft process{}; wait for it to finish (or stop it), or choose another --run-dir",
                    root.display(),
                    if pid.is_empty() { String::new() } else { format!(" (pid {pid})") }
                );
            }
            // Checked before anything is made there: a directory of other files is never touched, and only a run
            // robofft wrote (its marker) with nothing foreign in it is replaced, and only with --overwrite.
            let existing = owned::check_writable(&root, owned::Kind::Run, args.overwrite, "--overwrite", &RunDir::foreign).map_err(|e| {
                match (e, root.join("config.toml").is_file()) {
                    (robofft_model::Error::Input(m), true) if m.contains("pass --overwrite") => {
                        anyhow::anyhow!(
                            "{} already exists and holds a run: continue it with --resume {}, or pass --overwrite to replace it",
                            root.display(),
                            root.display()
                        )
                    }
                    (e, _) => e.into(),
                }
            })?;
            std::fs::create_dir_all(&root).with_context(|| format!("creating the run directory {}", root.display()))?;
            let rd = RunDir { root: root.clone() };
            let lock = rd.lock()?;
            // Again under the lock: another process may have written there between the check and the lock.
            let changed = if existing == owned::Existing::Owned { RunDir::foreign(&root)? } else { run_contents(&root)? };
            if !changed.is_empty() {
                bail!("{} changed while it was being prepared ({} appeared); nothing was replaced", root.display(), owned::describe(&changed));
            }
            if existing == owned::Existing::Owned {
                rd.clear()?;
            }
            rd.mark()?;
            // An initial policy that is a copy of a built-in one costs nothing to make again; a behaviour-cloned one is work.
            let copied_start = cfg.pretrain.is_none();
            let result = run_in(cfg, rd, false, lock, &args.set);
            // A run that failed before it produced anything leaves no empty directory behind.
            let nothing_made = |p: &PathBuf| {
                p.ends_with("config.toml")
                    || p.ends_with(crate::log::FILE)
                    || p.ends_with(crate::provenance::FILE)
                    || p.ends_with(crate::tensorboard::DIR)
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

/// Settings a resume cannot honour: they decide the start policy (made once, kept in `initial_policy/`) or the
/// shapes and meaning of the trained state in the checkpoints. Every other setting may change on resume.
const FIXED_ON_RESUME: [&str; 9] =
    ["policy.checkpoint", "policy.revision", "policy.tokenizer", "pretrain", "env.kind", "rl.algorithm", "rl.train_scope", "rl.lora", "rl.critic.hidden"];

/// Refuses a resume whose `--set`s change a [`FIXED_ON_RESUME`] setting, naming the override and both values.
fn refuse_unresumable(stored: &RunConfig, new: &RunConfig, overrides: &[String], dir: &std::path::Path) -> Result<()> {
    let flat = |c: &RunConfig| -> Result<Vec<(String, String)>> {
        let mut out = Vec::new();
        let t: toml::Table = toml::from_str(&c.to_resolved_toml()?)?;
        flatten("", &toml::Value::Table(t), &mut out);
        Ok(out)
    };
    let (a, b) = (flat(stored)?, flat(new)?);
    let get = |v: &[(String, String)], k: &str| v.iter().filter(|(key, _)| key == k || key.starts_with(&format!("{k}."))).cloned().collect::<Vec<_>>();
    for key in FIXED_ON_RESUME {
        let (was, now) = (get(&a, key), get(&b, key));
        if was != now {
            let show = |v: &[(String, String)]| {
                if v.is_empty() {
                    "unset".to_string()
                } else {
                    v.iter().map(|(k, x)| format!("{k} = {x}")).collect::<Vec<_>>().join(", ")
                }
            };
            let culprit: Vec<&String> =
                overrides.iter().filter(|o| o.split('=').next().is_some_and(|k| k.trim().starts_with(key) || key.starts_with(k.trim()))).collect();
            bail!(
                "--resume {}: {} cannot change on resume (the run was made with {}; {} asks for {}) — the run's start policy and trained state depend on it. Drop that --set, or start a new run with it",
                dir.display(),
                if culprit.is_empty() { format!("`{key}`") } else { culprit.iter().map(|c| format!("`--set {c}`")).collect::<Vec<_>>().join(", ") },
                show(&was),
                if culprit.len() == 1 { "it" } else { "this resume" },
                show(&now)
            );
        }
    }
    Ok(())
}

/// `a.b.c = value` pairs of a TOML value.
fn flatten(prefix: &str, v: &toml::Value, out: &mut Vec<(String, String)>) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, x, out);
            }
        }
        x => out.push((prefix.to_string(), x.to_string())),
    }
}

/// What a run directory holds, apart from its lock file and marker.
fn run_contents(root: &std::path::Path) -> Result<Vec<PathBuf>> {
    Ok(std::fs::read_dir(root)
        .with_context(|| format!("reading {}", root.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n != ".lock" && n != owned::MARKER))
        .collect())
}

/// Runs (or, with `resume`, continues) the run `cfg` in `rd`, whose lock `lock` is held; a stop request ends
/// it with the interruption as the error. A resumed run's config.toml is rewritten only once its
/// checkpoint has loaded, so a refused change leaves the run resumable as it was. The session is logged
/// (`train.log`) and recorded (`provenance.json`, with `overrides`, the `--set`s that made this session's config).
pub fn run_in(cfg: RunConfig, rd: RunDir, resume: bool, lock: RunLock, overrides: &[String]) -> Result<()> {
    let config_path = rd.root.join("config.toml");
    let resolved = cfg.to_resolved_toml()?;
    if !resume {
        robofft_model::fsio::write_atomic(&config_path, resolved.as_bytes())?;
    }
    crate::log::open(&rd)?;
    crate::say!(
        "[finetune] {} of {} with robofft {} ({}{}): {}",
        if resume { "resume" } else { "start" },
        rd.root.display(),
        env!("CARGO_PKG_VERSION"),
        env!("ROBOFFT_GIT_COMMIT"),
        if env!("ROBOFFT_GIT_DIRTY") == "true" { " with uncommitted changes" } else { "" },
        std::env::args().collect::<Vec<_>>().join(" ")
    );
    crate::provenance::append_session(&rd, if resume { "resume" } else { "start" }, overrides, &cfg.run.device, &resolved)?;
    install_stop_handler();
    let result = run_session(cfg, rd, resume, lock, &config_path, &resolved);
    if let Err(e) = &result {
        crate::log::line(&format!("error: {e:#}"));
    }
    crate::log::close();
    result
}

fn run_session(cfg: RunConfig, rd: RunDir, resume: bool, lock: RunLock, config_path: &std::path::Path, resolved: &str) -> Result<()> {
    let mut run = Run::open(cfg, rd)?;
    run.resume_or_start(resume)?;
    if resume && robofft_model::fsio::read_text(config_path, robofft_model::fsio::MAX_TEXT_BYTES).ok().as_deref() != Some(resolved) {
        robofft_model::fsio::write_atomic(config_path, resolved.as_bytes())?;
    }
    let ended = run.run()?;
    drop(lock);
    match (ended, robofft_rl::interrupt::requested()) {
        (Ended::Stopped, Some(signal)) => Err(robofft_rl::interrupt::Interrupted { signal }.into()),
        _ => Ok(()),
    }
}
