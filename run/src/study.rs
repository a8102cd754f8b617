//! `robofft study`: arms (algorithms, or one setting changed at a time) × seeds, each a `robofft finetune` run
//! of one base config — the same start, budget, evaluation and code path for every arm — then one table and
//! one plot: held-out success against environment steps and against wall-clock seconds, mean and spread over
//! the seeds, with the update time per iteration.
//!
//! A study file (`configs/study_*.toml`):
//! ```toml
//! [study]
//! title = "…"
//! base = "configs/arena_bc.toml"   # the run config every arm starts from
//! seeds = [0, 1, 2]
//! iterations = 40
//! eval_every = 10
//! eval_episodes = 200
//! early_iteration = 10             # the "fixed early budget" column
//! jobs = 2                         # runs at once, each on cores / jobs threads
//! set = []                         # --set overrides for every arm
//! [[arm]]
//! name = "RoboFFT"
//! set = ["rl.preset=arena_robofft"]
//! ```
//! Runs are child processes (`robofft finetune --run-dir <out>/runs/<arm>-s<seed>`), so each has its own run
//! directory, log and metrics; a finished run whose resolved config is still the arm's is kept and not rerun,
//! an interrupted run, or a finished one when `study.iterations` grows, is continued from its newest checkpoint
//! (resume is exact, so it ends as a fresh run of that length would), and an edited arm runs again — the earlier
//! run moved aside (`runs/<run>.superseded-<time>`), not deleted, unless `--rerun` asks to replace it.

use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use robofft_rl::metrics as key;
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct StudyArgs {
    /// The study file (TOML), e.g. configs/study_methods.toml.
    #[arg(long)]
    config: PathBuf,
    /// Output directory (default: results/<study file stem>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Runs at once (default: the study file's `jobs`).
    #[arg(long)]
    jobs: Option<usize>,
    /// Comma-separated seeds instead of the study file's.
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    /// Iterations instead of the study file's (a quick check of the set-up, or more of them: shorter runs are
    /// continued from their checkpoints).
    #[arg(long)]
    iterations: Option<usize>,
    /// Only the arms whose names contain one of these (comma-separated).
    #[arg(long, value_delimiter = ',')]
    arms: Vec<String>,
    /// Threads per run (default: the cores divided by the runs at once).
    #[arg(long)]
    threads: Option<usize>,
    /// Rerun finished runs, replacing them, instead of keeping them (without it, a run whose config changed is
    /// moved aside and run again).
    #[arg(long)]
    rerun: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StudyFile {
    study: Section,
    arm: Vec<Arm>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Section {
    title: String,
    base: PathBuf,
    seeds: Vec<u64>,
    iterations: usize,
    eval_every: usize,
    eval_episodes: usize,
    early_iteration: usize,
    #[serde(default = "one")]
    jobs: usize,
    #[serde(default)]
    set: Vec<String>,
}

fn one() -> usize {
    1
}

#[derive(Deserialize, Clone)]
#[serde(deny_unknown_fields)]
struct Arm {
    name: String,
    #[serde(default)]
    set: Vec<String>,
}

/// One held-out evaluation of a run: iteration, cumulative env steps, cumulative training seconds (rollout
/// + update, evaluations excluded), success.
#[derive(Clone, Copy, Debug)]
struct Point {
    iteration: usize,
    env_steps: f64,
    train_s: f64,
    success: f64,
}

struct RunResult {
    points: Vec<Point>,
    /// The training rollouts' success (`env/success_once`) per iteration, in order; empty where not reported.
    rollout_success: Vec<f64>,
    update_s: f64,
    rollout_s: f64,
    /// Means over the run of the update's statistics (absent where the algorithm does not report them):
    /// PPO clip fraction, approx KL(θ_old ‖ θ) per update (the k3 estimator (r − 1) − log r ≈ ½ (log r)²), and the KL to θ_ref over the last quarter.
    clip_fraction: Option<f64>,
    approx_kl: Option<f64>,
    kl_ref_late: Option<f64>,
}

/// A run directory's name for an arm: lower-case ASCII, the Greek letters of the paper's symbols spelled out.
fn slug(name: &str) -> String {
    let spelled = |c: char| -> Option<&'static str> {
        Some(match c {
            'α' => "alpha",
            'β' => "beta",
            'ε' => "eps",
            'η' => "eta",
            'θ' => "theta",
            'π' => "pi",
            'σ' => "sigma",
            _ => return None,
        })
    };
    let s: String = name
        .chars()
        .map(|c| match spelled(c) {
            Some(w) => format!("_{w}_"),
            None if c.is_ascii_alphanumeric() => c.to_ascii_lowercase().to_string(),
            None => "_".into(),
        })
        .collect();
    s.split('_').filter(|p| !p.is_empty()).collect::<Vec<_>>().join("_")
}

/// A run's evaluations and mean per-iteration times from its `metrics.jsonl`; `None` until it has all
/// `iterations` and its last evaluation.
/// Moves the run directory `dir` under `<out>/runs` and its log beside it to `<name>.superseded-<UTC time>[-k]`
/// (no existing name is replaced; the run keeps its own ownership marker); returns the directory's new path.
fn set_aside_run(out: &Path, dir: &Path) -> Result<PathBuf> {
    let name = dir.file_name().and_then(|n| n.to_str()).context("a run directory's name")?.to_string();
    let runs = out.join("runs");
    let stamp = crate::run_dir::utc_timestamp();
    let free = |k: usize| {
        let base = if k == 0 { format!("{name}.superseded-{stamp}") } else { format!("{name}.superseded-{stamp}-{k}") };
        (runs.join(&base), runs.join(format!("{base}.log")))
    };
    let (to, log_to) = (0..).map(free).find(|(d, l)| !d.exists() && !l.exists()).context("a free name to set a run aside")?;
    robofft_model::owned::rename_noreplace(dir, &to).with_context(|| format!("moving {} aside to {}", dir.display(), to.display()))?;
    let log = runs.join(format!("{name}.log"));
    if std::fs::symlink_metadata(&log).is_ok_and(|m| m.is_file()) {
        robofft_model::owned::rename_noreplace(&log, &log_to).with_context(|| format!("moving {} aside to {}", log.display(), log_to.display()))?;
    }
    Ok(to)
}

fn read_run(dir: &Path, iterations: usize) -> Result<Option<RunResult>> {
    let path = dir.join("metrics.jsonl");
    let Ok(text) = robofft_model::fsio::read_text(&path, 1 << 30) else { return Ok(None) };
    let (mut points, mut train_s, mut upd, mut roll, mut n) = (Vec::new(), 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut clip, mut kl, mut kl_ref, mut rollout_success) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut last_it = 0;
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let r: serde_json::Value = serde_json::from_str(line).with_context(|| format!("{}: line {}", path.display(), i + 1))?;
        let it = r[key::ITERATION].as_u64().unwrap_or(0) as usize;
        let f = |k: &str| r.get(k).and_then(|v| v.as_f64());
        if let (Some(u), Some(ro)) = (f(key::TIME_UPDATE), f(key::TIME_ROLLOUT)) {
            train_s += u + ro;
            (upd, roll, n) = (upd + u, roll + ro, n + 1.0);
        }
        rollout_success.extend(f(key::ENV_SUCCESS));
        clip.extend(f(key::CLIP_FRACTION));
        kl.extend(f(key::APPROX_KL));
        if 4 * it > 3 * iterations {
            kl_ref.extend(f(key::KL_REF));
        }
        if let Some(s) = f(key::EVAL_SUCCESS) {
            points.push(Point { iteration: it, env_steps: f(key::ENV_STEPS).unwrap_or(0.0), train_s, success: s });
        }
        last_it = last_it.max(it);
    }
    if last_it < iterations || points.last().is_none_or(|p| p.iteration != iterations) {
        return Ok(None);
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| mean_sd(v).0);
    Ok(Some(RunResult {
        points,
        rollout_success,
        update_s: upd / n.max(1.0),
        rollout_s: roll / n.max(1.0),
        clip_fraction: mean(&clip),
        approx_kl: mean(&kl),
        kl_ref_late: mean(&kl_ref),
    }))
}

impl StudyFile {
    fn load(path: &Path) -> Result<Self> {
        let text = robofft_model::fsio::read_text(path, 16 << 20).with_context(|| format!("reading the study file {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}: not a valid study file", path.display()))
    }

    /// The `--set` overrides of one run of `arm` (the study's, the arm's, then the schedule's).
    fn overrides(&self, arm: &Arm, seed: u64) -> Vec<String> {
        let st = &self.study;
        st.set
            .iter()
            .chain(&arm.set)
            .cloned()
            .chain([
                format!("rl.seed={seed}"),
                format!("eval.every={}", st.eval_every),
                format!("eval.episodes={}", st.eval_episodes),
                format!("name=\"{}-s{seed}\"", slug(&arm.name)),
            ])
            .chain(schedule_overrides(st.iterations))
            .collect()
    }

    /// Every arm's run config, resolved and checked before anything runs (a bad override in the last arm
    /// fails at once, not an hour in).
    /// Relative paths resolve against `root` (the directory the study runs in).
    fn check_arms(&self, path: &Path, root: &Path) -> Result<()> {
        for arm in &self.arm {
            let seed = self.study.seeds.first().copied().unwrap_or(0);
            crate::run_config::RunConfig::load(&root.join(&self.study.base), &self.overrides(arm, seed))
                .with_context(|| format!("{}: arm `{}`", path.display(), arm.name))?;
        }
        Ok(())
    }
}

/// The overrides that set a run's length: its iterations, and a checkpoint at the end of them (the one a longer
/// study continues from).
fn schedule_overrides(iterations: usize) -> [String; 2] {
    [format!("rl.iterations={iterations}"), format!("run.save_every={iterations}")]
}

/// What a study does with the run directory of one (arm, seed).
#[derive(Debug, PartialEq)]
enum Plan {
    /// Finished under the arm's config: kept.
    Keep,
    /// Continued (`finetune --resume`) from its newest checkpoint, at this iteration, to the study's length.
    Continue(usize),
    /// Run from the start (anything there with metrics is moved aside first).
    Fresh,
}

/// A run is continued when that gives exactly the run a fresh start would (resume is bit-exact): its config is
/// the arm's except for the length (an interrupted study, or `study.iterations` raised: 15 iterations taken on to
/// 30 cost 15, not 30), no schedule depends on the length (a cosine decay of the learning rate or of ReinFlow's
/// σ_max over `rl.iterations` would have decayed differently), and it has a checkpoint short of the study's length.
fn plan_run(dir: &Path, expected: &str, iterations: usize, finished: bool) -> Plan {
    let config = dir.join("config.toml");
    let Ok(stored) = robofft_model::fsio::read_text(&config, robofft_model::fsio::MAX_TEXT_BYTES) else { return Plan::Fresh };
    if stored == expected && finished {
        return Plan::Keep;
    }
    // The run's config with the study's length, resolved by this binary (an unreadable one, or one whose
    // presets resolve differently now, is no match).
    let Ok(lengthened) = crate::run_config::RunConfig::load(&config, &schedule_overrides(iterations)) else { return Plan::Fresh };
    let (Ok(own), Ok(resolved)) = (crate::run_config::RunConfig::load(&config, &[]), lengthened.to_resolved_toml()) else { return Plan::Fresh };
    let decays = |c: &crate::run_config::RunConfig| c.rl.depends_on_length();
    if resolved != expected || own.rl.iterations > iterations || !(stored == expected || !(decays(&lengthened) || decays(&own))) {
        return Plan::Fresh;
    }
    match (crate::run_dir::RunDir { root: dir.to_path_buf() }).last_checkpoint() {
        Ok(Some((from, _))) if from < iterations => Plan::Continue(from),
        _ => Plan::Fresh,
    }
}

/// Loads a study file and checks every arm's run config (the shipped-config test).
#[cfg(test)]
pub fn check_file(path: &Path, root: &Path) -> Result<usize> {
    let f = StudyFile::load(path)?;
    f.check_arms(path, root)?;
    Ok(f.arm.len())
}

pub fn run(args: StudyArgs) -> Result<()> {
    let mut file = StudyFile::load(&args.config)?;
    if !args.seeds.is_empty() {
        file.study.seeds = args.seeds.clone();
    }
    if let Some(n) = args.iterations {
        file.study.iterations = n;
    }
    let st = &file.study;
    let jobs = args.jobs.unwrap_or(st.jobs);
    let problems: Vec<String> = [
        (st.seeds.is_empty(), "study.seeds is empty".to_string()),
        (st.iterations == 0, "study.iterations = 0 (≥ 1)".into()),
        (st.eval_every == 0, "study.eval_every = 0 (≥ 1: the curves are its evaluations)".into()),
        (st.eval_episodes == 0, "study.eval_episodes = 0 (≥ 1)".into()),
        (jobs == 0, "jobs = 0 (≥ 1)".into()),
        (file.arm.is_empty(), "no [[arm]]".into()),
        (!st.base.is_file(), format!("study.base = {} is not a file", st.base.display())),
    ]
    .into_iter()
    .filter_map(|(bad, msg)| bad.then_some(msg))
    .collect();
    if !problems.is_empty() {
        bail!("{}: {}", args.config.display(), problems.join("; "));
    }
    let mut seen = std::collections::BTreeSet::new();
    for a in &file.arm {
        if !seen.insert(slug(&a.name)) {
            bail!("{}: two arms named like `{}` (their run directories would collide)", args.config.display(), a.name);
        }
    }
    file.check_arms(&args.config, Path::new("."))?;
    let arms: Vec<Arm> = file.arm.iter().filter(|a| args.arms.is_empty() || args.arms.iter().any(|f| a.name.contains(f.as_str()))).cloned().collect();
    if arms.is_empty() {
        bail!("--arms {:?} matches no arm of {}", args.arms, args.config.display());
    }
    // A study run for some of its arms is titled as such, so its table and figure are not read as the whole study.
    let title = if arms.len() == file.arm.len() {
        file.study.title.clone()
    } else {
        format!("{} (arms: {})", file.study.title, arms.iter().map(|a| a.name.as_str()).collect::<Vec<_>>().join(", "))
    };
    let stem = args.config.file_stem().and_then(|s| s.to_str()).unwrap_or("study").to_string();
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("results").join(&stem));
    // A report directory (its table, its figure, `runs/`): refused unless robofft wrote it or it is new, so a
    // user's own files of those names are never replaced.
    robofft_model::owned::prepare_report_dir(&out, &["runs"])?;
    robofft_model::fsio::create_dirs_below(&out, Path::new("runs"))?;
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) / jobs).max(1);
    let exe = std::env::current_exe()?;

    // Every (arm, seed) not yet finished, run `jobs` at a time: continued from its newest checkpoint where that
    // gives exactly the run the arm asks for, otherwise run from the start.
    let mut todo = Vec::new();
    for a in &arms {
        for &seed in &st.seeds {
            let dir = out.join("runs").join(format!("{}-s{seed}", slug(&a.name)));
            // Kept only when finished *and* made by this arm's settings as they are now: a run whose resolved
            // config differs (the study file was edited) is run again.
            let expected = crate::run_config::RunConfig::load(&st.base, &file.overrides(a, seed))?.to_resolved_toml()?;
            let finished = read_run(&dir, st.iterations)?.is_some();
            let plan = if args.rerun { Plan::Fresh } else { plan_run(&dir, &expected, st.iterations, finished) };
            // A run that got anywhere under other settings (an edited study file, or presets that changed with
            // robofft) is hours of simulation: moved aside with its log, never deleted, unless --rerun says so.
            if plan == Plan::Fresh && !args.rerun && dir.join("metrics.jsonl").exists() {
                let aside = set_aside_run(&out, &dir)?;
                println!("[study] set aside: {} → {} (its config is not the arm's as it resolves now; nothing deleted)", dir.display(), aside.display());
            }
            match plan {
                Plan::Keep => {}
                Plan::Continue(from) => {
                    println!("[study] continuing {} from its checkpoint at iteration {from} to {}", dir.display(), st.iterations);
                    todo.push((a.clone(), seed, dir, true));
                }
                Plan::Fresh => todo.push((a.clone(), seed, dir, false)),
            }
        }
    }
    // From here on a stop request is the study's to pass on and report (before its first line is printed).
    crate::finetune::install_stop_handler();
    let total = arms.len() * st.seeds.len();
    println!(
        "[study] {}: {} arms × {} seeds, {} to run ({} kept), {jobs} at a time on {threads} thread(s) each → {}",
        title,
        arms.len(),
        st.seeds.len(),
        todo.len(),
        total - todo.len(),
        out.display()
    );
    let t0 = std::time::Instant::now();
    let mut running: Vec<(String, std::process::Child, std::time::Instant)> = Vec::new();
    let mut queue = todo.into_iter();
    let mut failed = Vec::new();
    let mut interrupted = Vec::new();
    let mut forwarded = false;
    loop {
        let stop = robofft_rl::interrupt::requested();
        if let (Some(signal), false) = (stop, forwarded) {
            // Ctrl-C in a terminal reaches the runs too; a SIGTERM sent to the study alone is passed on, so each
            // run stops at its next safe point and stays resumable.
            for (_, child, _) in &running {
                if let (Some(pid), Some(sig)) = (rustix::process::Pid::from_raw(child.id() as i32), rustix::process::Signal::from_named_raw(signal)) {
                    let _ = rustix::process::kill_process(pid, sig);
                }
            }
            forwarded = true;
        }
        while running.len() < jobs && stop.is_none() {
            let Some((arm, seed, dir, resume)) = queue.next() else { break };
            let mut cmd = std::process::Command::new(&exe);
            if resume {
                // Only the schedule differs from the run's own config (plan_run): the resumed run rewrites its
                // config.toml to the arm's, so the next study call keeps it.
                cmd.arg("finetune").arg("--resume").arg(&dir);
                for s in schedule_overrides(st.iterations) {
                    cmd.arg("--set").arg(s);
                }
            } else {
                cmd.arg("finetune").arg("--config").arg(&st.base);
                for s in file.overrides(&arm, seed) {
                    cmd.arg("--set").arg(s);
                }
                cmd.arg("--run-dir").arg(&dir).arg("--overwrite");
            }
            robofft_model::fsio::create_dirs_below(&out, &Path::new("runs").join(dir.file_name().expect("a run name")))?;
            let log_path = out.join("runs").join(format!("{}-s{seed}.log", slug(&arm.name)));
            // Never through a link planted at the log's name.
            let log = {
                use std::os::unix::fs::OpenOptionsExt;
                std::fs::OpenOptions::new().write(true).create(true).truncate(true).custom_flags(libc::O_NOFOLLOW).open(&log_path)
            }
            .with_context(|| format!("opening the run log {} (a link there is refused)", log_path.display()))?;
            cmd.stdout(log.try_clone()?).stderr(log).env("RAYON_NUM_THREADS", threads.to_string());
            let child = cmd.spawn().with_context(|| format!("starting {}", exe.display()))?;
            running.push((format!("{} seed {seed}", arm.name), child, std::time::Instant::now()));
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
        let mut i = 0;
        while i < running.len() {
            if let Some(status) = running[i].1.try_wait()? {
                let (label, _, started) = running.remove(i);
                let secs = started.elapsed().as_secs_f64();
                if status.success() {
                    println!("[study] done: {label} ({secs:.0} s; {:.0} s into the study)", t0.elapsed().as_secs_f64());
                } else if matches!(status.code(), Some(130 | 143)) || std::os::unix::process::ExitStatusExt::signal(&status).is_some() {
                    println!("[study] interrupted: {label} ({status}; {secs:.0} s); rerun the same command to resume it");
                    interrupted.push(label);
                } else {
                    println!("[study] FAILED: {label} ({status}); its log is under {}", out.join("runs").display());
                    failed.push(label);
                }
            } else {
                i += 1;
            }
        }
    }
    if let Some(signal) = robofft_rl::interrupt::requested() {
        println!(
            "[study] interrupted: {} run(s) stopped ({}); finished runs are kept, rerun the same command to go on",
            interrupted.len(),
            interrupted.join(", ")
        );
        return Err(robofft_rl::interrupt::Interrupted { signal }.into());
    }
    if !failed.is_empty() || !interrupted.is_empty() {
        failed.extend(interrupted);
        bail!("{} run(s) failed: {} (finished runs are kept; rerun the same command to retry the rest)", failed.len(), failed.join(", "));
    }

    // Aggregate.
    let mut results = Vec::new();
    for a in &arms {
        let mut runs = Vec::new();
        for &seed in &st.seeds {
            let dir = out.join("runs").join(format!("{}-s{seed}", slug(&a.name)));
            runs.push(
                read_run(&dir, st.iterations)?
                    .with_context(|| format!("{}: the run did not finish ({} iterations with a final evaluation)", dir.display(), st.iterations))?,
            );
        }
        results.push((a.name.clone(), runs));
    }
    let table = render_table(st, &title, &results, &args.config);
    // The results first: whatever happens to the directory now, the table has been seen.
    println!("{table}");
    robofft_model::fsio::write_atomic(&out.join("study.md"), table.as_bytes())?;
    let plot = out.join("curves.png");
    draw_curves(&plot, &title, &results).map_err(|e| anyhow::anyhow!("{}: {e}", plot.display()))?;
    robofft_model::owned::write_marker(&out, robofft_model::owned::Kind::Report)?;
    println!("[study] wrote {} and {} ({:.0} s)", out.join("study.md").display(), plot.display(), t0.elapsed().as_secs_f64());
    Ok(())
}

/// The command as it was run (`robofft study --config …` and any overrides), for the table's header.
fn command_line(file: &Path) -> String {
    let rest: Vec<String> = std::env::args().skip(2).collect();
    if rest.is_empty() {
        format!("robofft study --config {}", file.display())
    } else {
        format!("robofft study {}", rest.join(" "))
    }
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (m, var.sqrt())
}

/// How many of a run's last held-out evaluations the table also averages: a single 50-episode evaluation
/// scatters by ±7 points at 50 % (binomial), so the final one alone can over- or under-read a run; three of them
/// (150 episodes) halve that while still describing the end of the run.
const LATE_EVALUATIONS: usize = 3;
/// Iterations at each end of a run over which the training rollouts' success is averaged (8 episodes an
/// iteration in the Robomimic studies: one iteration alone says little).
const ROLLOUT_WINDOW: usize = 5;

/// A run's mean held-out success over its last `LATE_EVALUATIONS` evaluations after the start (fewer where the
/// run has fewer; the start itself only when it is the run's one evaluation).
fn late_success(run: &RunResult) -> f64 {
    let after: Vec<f64> = run.points.iter().filter(|p| p.iteration > 0).map(|p| p.success).collect();
    let pool = if after.is_empty() { run.points.iter().map(|p| p.success).collect() } else { after };
    mean_sd(&pool[pool.len().saturating_sub(LATE_EVALUATIONS)..]).0
}

/// The success of every run of an arm at `iteration` (the runs share the evaluation schedule).
fn at(runs: &[RunResult], iteration: usize) -> Vec<f64> {
    runs.iter().filter_map(|r| r.points.iter().find(|p| p.iteration == iteration).map(|p| p.success)).collect()
}

fn render_table(st: &Section, title: &str, results: &[(String, Vec<RunResult>)], file: &Path) -> String {
    let pct = |(m, s): (f64, f64)| if m.is_finite() { format!("{:.1} ± {:.1}", 100.0 * m, 100.0 * s) } else { "–".into() };
    let mut t = format!(
        "### {}\n\n`{}` — {} seeds per arm ({:?}), {} iterations from `{}`, held-out success (each policy's deterministic sampler: the ODE for a flow policy, DPPO's DDPM evaluation for a diffusion one) on {} episodes every {} iterations (mean ± sd over seeds, %); seconds are training time (rollout + update, evaluations excluded) per run, each run on its own core(s).\n\n",
        title,
        command_line(file),
        st.seeds.len(),
        st.seeds,
        st.iterations,
        st.base.display(),
        st.eval_episodes,
        st.eval_every
    );
    t += &format!(
        "| arm | start | it {} | final (it {}) | finals per seed | last {LATE_EVALUATIONS} evaluations | rollout success it 1–{w} → last {w} | env steps | train s | update s/it | rollout s/it |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        st.early_iteration,
        st.iterations,
        w = ROLLOUT_WINDOW
    );
    for (name, runs) in results {
        let finals = at(runs, st.iterations);
        let last = |f: &dyn Fn(&RunResult) -> f64| mean_sd(&runs.iter().map(f).collect::<Vec<_>>()).0;
        let rollouts = |pick: fn(&[f64]) -> &[f64]| {
            let v: Vec<f64> = runs.iter().map(|r| pick(&r.rollout_success)).filter(|w| !w.is_empty()).map(|w| mean_sd(w).0).collect();
            (v.len() == runs.len()).then(|| 100.0 * mean_sd(&v).0)
        };
        let rollout_cell = match (rollouts(|v| &v[..v.len().min(ROLLOUT_WINDOW)]), rollouts(|v| &v[v.len().saturating_sub(ROLLOUT_WINDOW)..])) {
            (Some(a), Some(b)) => format!("{a:.0} % → {b:.0} %"),
            _ => "–".into(),
        };
        t += &format!(
            "| {name} | {} | {} | {} | {} | {} | {rollout_cell} | {:.0} | {:.0} | {:.2} | {:.2} |\n",
            pct(mean_sd(&at(runs, 0))),
            pct(mean_sd(&at(runs, st.early_iteration))),
            pct(mean_sd(&finals)),
            finals.iter().map(|f| format!("{:.1}", 100.0 * f)).collect::<Vec<_>>().join(" / "),
            pct(mean_sd(&runs.iter().map(late_success).collect::<Vec<_>>())),
            last(&|r| r.points.last().map_or(0.0, |p| p.env_steps)),
            last(&|r| r.points.last().map_or(0.0, |p| p.train_s)),
            last(&|r| r.update_s),
            last(&|r| r.rollout_s),
        );
    }
    // How far each update moves the policy, and how far the run has moved from the reference: under a
    // tight clip and a KL term these say whether an arm is frozen (tiny moves, clip rarely binding) or held.
    t += "\nUpdate statistics (means over the run and the seeds; KL to θ_ref over the last quarter of the iterations; – where the algorithm has none):\n\n| arm | clip fraction | approx KL(θ_old ‖ θ) | √(2·KL) ≈ rms log-ratio | KL to θ_ref |\n|---|---|---|---|---|\n";
    for (name, runs) in results {
        let m = |f: &dyn Fn(&RunResult) -> Option<f64>| runs.iter().map(f).collect::<Option<Vec<f64>>>().map(|v| mean_sd(&v).0);
        let cell = |v: Option<f64>, fmt: &dyn Fn(f64) -> String| v.filter(|x| x.is_finite()).map_or("–".into(), fmt);
        let kl = m(&|r| r.approx_kl);
        t += &format!(
            "| {name} | {} | {} | {} | {} |\n",
            cell(m(&|r| r.clip_fraction), &|x| format!("{x:.3}")),
            cell(kl, &|x| format!("{x:.2e}")),
            cell(kl, &|x| format!("{:.3}", (2.0 * x.max(0.0)).sqrt())),
            cell(m(&|r| r.kl_ref_late), &|x| format!("{x:.3}")),
        );
    }
    let its: Vec<usize> = results.first().map(|(_, r)| r[0].points.iter().map(|p| p.iteration).collect()).unwrap_or_default();
    t += &format!(
        "\nMean held-out success (%) at each evaluation:\n\n| arm | {} |\n|---|{}\n",
        its.iter().map(|i| format!("it {i}")).collect::<Vec<_>>().join(" | "),
        "---|".repeat(its.len())
    );
    for (name, runs) in results {
        t += &format!("| {name} | {} |\n", its.iter().map(|&i| format!("{:.1}", 100.0 * mean_sd(&at(runs, i)).0)).collect::<Vec<_>>().join(" | "));
    }
    t
}

/// Two panels — success against env steps, against training seconds — a mean line per arm and its
/// min–max band over seeds.
fn draw_curves(path: &Path, title: &str, results: &[(String, Vec<RunResult>)]) -> std::result::Result<(), Box<dyn std::error::Error>> {
    crate::plots::register_font();
    crate::plots::save_png(path, (1580, 560), &|root| {
        root.fill(&WHITE)?;
        let root = root.titled(title, ("sans-serif", 22))?;
        // The legend gets its own column: with many arms it would cover the curves.
        let (plots, legend) = root.split_horizontally(1580 - 300);
        let panels = plots.split_evenly((1, 2));
        // Twenty distinct colours (matplotlib's tab10, then the lighter halves of its tab20).
        let palette = [
            RGBColor(31, 119, 180),
            RGBColor(214, 39, 40),
            RGBColor(44, 160, 44),
            RGBColor(255, 127, 14),
            RGBColor(148, 103, 189),
            RGBColor(140, 86, 75),
            RGBColor(227, 119, 194),
            RGBColor(127, 127, 127),
            RGBColor(188, 189, 34),
            RGBColor(23, 190, 207),
            RGBColor(174, 199, 232),
            RGBColor(255, 152, 150),
            RGBColor(152, 223, 138),
            RGBColor(255, 187, 120),
            RGBColor(197, 176, 213),
            RGBColor(196, 156, 148),
            RGBColor(247, 182, 210),
            RGBColor(199, 199, 199),
            RGBColor(219, 219, 141),
            RGBColor(158, 218, 229),
        ];
        for (i, (name, _)) in results.iter().enumerate() {
            let c = palette[i % palette.len()];
            let y = 60 + 22 * i as i32;
            legend.draw(&PathElement::new(vec![(10, y), (34, y)], c.stroke_width(3)))?;
            legend.draw(&Text::new(name.clone(), (42, y - 8), ("sans-serif", 14)))?;
        }
        for (panel, (xlabel, xof)) in panels.iter().zip([("environment steps", 0usize), ("training seconds (rollout + update)", 1)]) {
            let x = |p: &Point| if xof == 0 { p.env_steps } else { p.train_s };
            let xmax = results.iter().flat_map(|(_, rs)| rs.iter().flat_map(|r| r.points.iter().map(x))).fold(1.0f64, f64::max);
            let mut chart = ChartBuilder::on(panel).margin(14).x_label_area_size(40).y_label_area_size(50).build_cartesian_2d(0.0..xmax * 1.02, 0.0..100.0)?;
            chart
                .configure_mesh()
                .x_desc(xlabel)
                .y_desc("held-out success %")
                .x_label_formatter(&|v| format!("{v:.0}"))
                .y_label_formatter(&|v| format!("{v:.0}"))
                .label_style(("sans-serif", 13))
                .draw()?;
            for (i, (_, runs)) in results.iter().enumerate() {
                let c = palette[i % palette.len()];
                let n_pts = runs[0].points.len();
                let col = |j: usize| -> (f64, f64, f64, f64) {
                    let xs: Vec<f64> = runs.iter().filter_map(|r| r.points.get(j).map(x)).collect();
                    let ys: Vec<f64> = runs.iter().filter_map(|r| r.points.get(j).map(|p| 100.0 * p.success)).collect();
                    let (lo, hi) = ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &y| (a.min(y), b.max(y)));
                    (mean_sd(&xs).0, mean_sd(&ys).0, lo, hi)
                };
                let cols: Vec<_> = (0..n_pts).map(col).collect();
                let band: Vec<(f64, f64)> = cols.iter().map(|c| (c.0, c.3)).chain(cols.iter().rev().map(|c| (c.0, c.2))).collect();
                chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.15).filled())))?;
                chart.draw_series(LineSeries::new(cols.iter().map(|c| (c.0, c.1)), c.stroke_width(2)))?;
                chart.draw_series(cols.iter().map(|k| Circle::new((k.0, k.1), 3, c.filled())))?;
            }
        }
        root.present()?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(evals: &[(usize, f64)], rollouts: &[f64]) -> RunResult {
        let points =
            evals.iter().map(|&(iteration, success)| Point { iteration, env_steps: 100.0 * iteration as f64, train_s: iteration as f64, success }).collect();
        RunResult { points, rollout_success: rollouts.to_vec(), update_s: 1.0, rollout_s: 2.0, clip_fraction: None, approx_kl: None, kl_ref_late: None }
    }

    #[test]
    fn the_table_averages_each_runs_last_evaluations_and_its_rollouts_at_both_ends() {
        // Hand-computed: seed a's last three evaluations (it 10, 15, 20) 0.5, 0.7, 0.6 → 0.6; seed b's 0.7, 0.8,
        // 0.9 → 0.8; mean 70.0, sd √((0.1² + 0.1²)/1) = 14.1. Rollouts, first five → last five of 12 iterations:
        // a 0.2 → 0.6, b 0.4 → 0.8: 30 % → 70 %.
        let a = run(&[(0, 0.4), (5, 0.9), (10, 0.5), (15, 0.7), (20, 0.6)], &[0.2, 0.2, 0.2, 0.2, 0.2, 0.9, 0.9, 0.6, 0.6, 0.6, 0.6, 0.6]);
        let b = run(&[(0, 0.4), (5, 0.1), (10, 0.7), (15, 0.8), (20, 0.9)], &[0.4, 0.4, 0.4, 0.4, 0.4, 0.0, 0.0, 0.8, 0.8, 0.8, 0.8, 0.8]);
        assert!((late_success(&a) - 0.6).abs() < 1e-12 && (late_success(&b) - 0.8).abs() < 1e-12);
        // A run with fewer evaluations averages those after the start; with only the start, the start.
        assert!((late_success(&run(&[(0, 0.4), (5, 0.5)], &[])) - 0.5).abs() < 1e-12);
        assert!((late_success(&run(&[(0, 0.4)], &[])) - 0.4).abs() < 1e-12);
        let st = Section {
            title: "t".into(),
            base: "b.toml".into(),
            seeds: vec![0, 1],
            iterations: 20,
            eval_every: 5,
            eval_episodes: 50,
            early_iteration: 5,
            jobs: 1,
            set: vec![],
        };
        let table = render_table(&st, "t (arms: X)", &[("X".into(), vec![a, b])], Path::new("s.toml"));
        assert!(table.starts_with("### t (arms: X)"), "{table}");
        let row = table.lines().find(|l| l.starts_with("| X | 40.0")).unwrap_or_else(|| panic!("{table}"));
        assert!(row.contains("| 70.0 ± 14.1 | 30 % → 70 % |"), "{row}");
        // Without rollout statistics (an algorithm that reports none) the cell says so instead of a number.
        let table = render_table(&st, "t", &[("X".into(), vec![run(&[(0, 0.4), (20, 0.5)], &[])])], Path::new("s.toml"));
        assert!(table.lines().any(|l| l.starts_with("| X |") && l.contains("| 50.0 ± 0.0 | – |")), "{table}");
    }

    #[test]
    fn run_directory_names_spell_the_greek_letters_out() {
        assert_eq!(slug("α 1"), "alpha_1");
        assert_eq!(slug("KL β 0.5"), "kl_beta_0_5");
        assert_eq!(slug("independent (t, ε) for θ_old"), "independent_t_eps_for_theta_old");
        assert_ne!(slug("α 1"), slug("β 1"), "arms that differ only in a Greek letter get different directories");
    }
}
