//! `RobomimicEnv`: Robomimic's state-only tasks (Lift, Can, Square, Transport on robosuite 1.5) behind
//! robofft's `VecEnv`, on the generic simulator worker pool — local processes or Ray actors alike.
//!
//! Its Python side is `python/robomimic_sim.py` (compiled in; the conventions are DPPO's and listed there);
//! this file is its small description to the pool plus the episode bookkeeping DPPO's wrappers do:
//! - every action is one low-level env step (20 Hz OSC_POSE); the episode cap counts those (300 / 300 / 400 /
//!   800) and truncates, as DPPO's `MultiStep` wrapper does;
//! - the reward is robosuite's sparse one (1 on every step the task's success condition holds); success does
//!   not end a training episode (robosuite's `ignore_done`, DPPO keeps stepping and keeps being rewarded);
//! - an episode succeeded when some chunk of `act_steps` executed actions (counted from the episode's start)
//!   was rewarded at every step: DPPO's `max(chunk reward sum) / act_steps ≥ 1`. A run's `replan_steps` must
//!   equal the task's `act_steps` for its chunks to be those chunks (`factory.rs` checks it). An evaluation
//!   ends an episode at its first successful chunk (the outcome cannot change after it);
//! - episode `e` of the run is robosuite's placement draw `SeedSequence([ENV_SEED, e])`, the same on whichever
//!   worker or slot runs it; evaluations use ids from [`EVAL_EPISODE_BASE`], which training never reaches.
//!
//! Several envs share a worker process (a process costs ~0.74 GB, each further env ~0.13 GB): slot `i` lives
//! in worker `i % num_workers`.

use crate::pool::{available_memory_gib, Pool, SimSpec, WorkerFailure};
use crate::protocol::Request;
use crate::venv::{PyVenv, VenvRule};
use anyhow::{bail, ensure, Context, Result};
use robofft_env::evaluation::{run_episodes, Actor, EvalProtocol};
use robofft_env::report::{EpisodeReport, EvalReport, ProtocolInfo, TaskReport};
use robofft_env::{EnvObservation, EpisodeRecord, StepOutcome, VecEnv};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The Python side of a Robomimic worker.
pub const SIM_PY: &str = include_str!("../python/robomimic_sim.py");

pub const SETUP_HINT: &str = "run `bash scripts/setup_robomimic.sh` from the robofft checkout (it makes .venv-robomimic with robosuite 1.5.2 and MuJoCo 3.3)";

/// Where the Robomimic venv is found (`scripts/setup_robomimic.sh` makes `.venv-robomimic`); robosuite is what
/// it must hold.
pub const ROBOMIMIC_VENV: VenvRule =
    VenvRule { env_var: "ROBOFFT_ROBOMIMIC_VENV", dir_name: ".venv-robomimic", installed: "robosuite", name: "Robomimic (robosuite)", setup_hint: SETUP_HINT };

/// The robosuite seed base of every episode (`SeedSequence([ENV_SEED, episode])`); demonstrations are recorded
/// with other bases (`robomimic_demos.py --seed`, 1 by default), so they never replay a training episode.
pub const ENV_SEED: u64 = 0;
/// Evaluation episodes are ids from here on: training ids (`seed·1000003 + 2^40 + n`) stay far below.
pub const EVAL_EPISODE_BASE: u64 = 1 << 50;
/// Noise seed of evaluations (the policy's draws; the episodes are fixed by their ids).
pub const EVAL_SEED: u64 = 7;

/// One of Robomimic's four tasks, with DPPO's numbers for it (`cfg/robomimic/finetune/<task>/*.yaml`): the
/// state width, action width, chunk length (`act_steps`) and episode cap in low-level steps. The worker's
/// `describe` must agree (checked at start).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    Lift,
    Can,
    Square,
    Transport,
}

impl Task {
    pub const ALL: [Task; 4] = [Task::Lift, Task::Can, Task::Square, Task::Transport];

    pub fn parse(name: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .with_context(|| format!("env.task = {name:?} is not a Robomimic task (valid: {})", Self::ALL.map(|t| format!("{:?}", t.name())).join(", ")))
    }
    pub fn name(self) -> &'static str {
        match self {
            Task::Lift => "lift",
            Task::Can => "can",
            Task::Square => "square",
            Task::Transport => "transport",
        }
    }
    /// The observation width (the paper's table: 19 / 23 / 23 / 59).
    pub fn obs_dim(self) -> usize {
        match self {
            Task::Lift => 19,
            Task::Can | Task::Square => 23,
            Task::Transport => 59,
        }
    }
    /// The action width: OSC_POSE (3 + 3) and the gripper, per arm.
    pub fn action_dim(self) -> usize {
        if self == Task::Transport {
            14
        } else {
            7
        }
    }
    /// DPPO's `act_steps`: actions executed per policy call, and the chunk its success criterion counts.
    pub fn act_steps(self) -> usize {
        if self == Task::Transport {
            8
        } else {
            4
        }
    }
    /// DPPO's `env.max_episode_steps`, in low-level steps.
    pub fn max_episode_steps(self) -> usize {
        match self {
            Task::Lift | Task::Can => 300,
            Task::Square => 400,
            Task::Transport => 800,
        }
    }
    /// Resident memory of a worker process with `envs` of this task (measured: robomimic.md), in GiB.
    pub fn worker_gib(self, envs: usize) -> f64 {
        let (first, more) = if self == Task::Transport { (0.97, 0.23) } else { (0.74, 0.13) };
        first + more * envs.saturating_sub(1) as f64
    }
}

/// The Robomimic simulator as the generic worker pool serves it: `robomimic_sim.py` in the venv's interpreter.
/// Nothing renders, so no GL variable is set.
pub fn robomimic_sim(exe: PathBuf, venv: &PyVenv, verbose: bool) -> SimSpec {
    SimSpec {
        name: "Robomimic".into(),
        exe,
        module: "robomimic_sim".into(),
        source: Some(SIM_PY.into()),
        sys_path: vec![],
        site_packages: Some(venv.site_packages.clone()),
        python: Some(venv.python.clone()),
        // MuJoCo's own threads only fight over the cores the workers share.
        env: vec![("OMP_NUM_THREADS".into(), "1".into()), ("MKL_NUM_THREADS".into(), "1".into())],
        verbose,
        setup_hint: SETUP_HINT.into(),
        requires: "robosuite".into(),
    }
}

/// The Robomimic venv: an explicit path, `$ROBOFFT_ROBOMIMIC_VENV`, or `.venv-robomimic` above the robofft binary.
pub fn robomimic_venv(explicit: Option<&Path>) -> Result<PyVenv> {
    PyVenv::locate(&ROBOMIMIC_VENV, explicit)
}

#[derive(Debug, Clone)]
pub struct RobomimicConfig {
    pub task: Task,
    pub num_envs: usize,
    pub num_workers: usize,
    pub venv: Option<PathBuf>,
    /// The executable that serves `sim-worker` (default: this one).
    pub worker_exe: Option<PathBuf>,
    pub step_timeout: Duration,
    /// Worker start-up plus an env's first build (0.5–4 s each).
    pub reset_timeout: Duration,
    pub verbose: bool,
    /// The workers as Ray actors (`env.backend = "ray"`); `num_workers` is then their number.
    pub ray: Option<crate::ray::RayConfig>,
}

impl Default for RobomimicConfig {
    fn default() -> Self {
        Self {
            task: Task::Lift,
            num_envs: 1,
            num_workers: 1,
            venv: None,
            worker_exe: None,
            step_timeout: Duration::from_secs(60),
            reset_timeout: Duration::from_secs(300),
            verbose: std::env::var("ROBOFFT_SIM_VERBOSE").is_ok_and(|v| v == "1"),
            ray: None,
        }
    }
}

#[derive(Debug, Default, Clone)]
struct Slot {
    record: Option<EpisodeRecord>,
    last: Option<EnvObservation>,
    /// Low-level steps of the running episode.
    steps: usize,
    /// Rewarded steps in the current chunk window (DPPO's chunk success).
    chunk_rewarded: usize,
    /// The slot's env died with its worker: its episode ends as an infrastructure failure.
    lost: bool,
    done: bool,
}

pub struct RobomimicEnv {
    cfg: RobomimicConfig,
    pool: Pool,
    slots: Vec<Slot>,
    /// End an episode at its first successful chunk (evaluations).
    end_on_success: bool,
    finished: Vec<EpisodeRecord>,
    /// Σ of the workers' time inside robosuite, and wall time of the batched step calls.
    pub python_seconds: f64,
    pub step_wall_seconds: f64,
}

impl RobomimicEnv {
    pub fn new(mut cfg: RobomimicConfig) -> Result<Self> {
        if let Some(r) = &cfg.ray {
            cfg.num_workers = r.actors;
        }
        ensure!(cfg.num_envs >= 1, "num_envs must be at least 1");
        ensure!(
            cfg.num_workers >= 1 && cfg.num_workers <= cfg.num_envs,
            "env.num_workers = {} must be in 1..=rl.rollout.num_envs ({})",
            cfg.num_workers,
            cfg.num_envs
        );
        // Ray's envs run on their own nodes: this machine's memory is not theirs to check.
        if let Some(avail) = available_memory_gib().filter(|_| cfg.ray.is_none()) {
            let per_worker = cfg.num_envs.div_ceil(cfg.num_workers);
            let need = cfg.num_workers as f64 * cfg.task.worker_gib(per_worker) + 0.5;
            if need > avail {
                bail!(
                    "{} Robomimic {} envs in {} worker processes need about {need:.1} GiB, {avail:.1} GiB is available: use fewer workers (env.num_workers) or envs",
                    cfg.num_envs,
                    cfg.task.name(),
                    cfg.num_workers
                );
            }
        }
        let venv = robomimic_venv(cfg.venv.as_deref())?;
        let exe = match &cfg.worker_exe {
            Some(p) => p.clone(),
            None => std::env::current_exe().context("locating the robofft executable for the workers")?,
        };
        let spec = robomimic_sim(exe, &venv, cfg.verbose);
        let pool = match &cfg.ray {
            None => Pool::start(spec, cfg.num_workers, cfg.reset_timeout)?,
            Some(r) => {
                let pool = Pool::start_ray(spec, r, &venv.root, cfg.reset_timeout)?;
                for p in pool.places() {
                    eprintln!("[env] ray: {p}");
                }
                pool
            }
        };
        let mut env = Self {
            slots: vec![Slot::default(); cfg.num_envs],
            cfg,
            pool,
            end_on_success: false,
            finished: vec![],
            python_seconds: 0.0,
            step_wall_seconds: 0.0,
        };
        env.check_description()?;
        Ok(env)
    }

    /// The worker's own table for the task must be robofft's: a simulator module of another version would
    /// otherwise feed a policy observations of another layout.
    fn check_description(&mut self) -> Result<()> {
        let task = self.cfg.task;
        let (reply, _) = self
            .pool
            .call(0, &Request::call("describe", vec![json!(task.name())]), self.cfg.reset_timeout)
            .map_err(|e| anyhow::anyhow!("describing Robomimic task {}: {e}", task.name()))?;
        let d = reply.value.unwrap_or_default();
        let got = |k: &str| d[k].as_u64().unwrap_or(0) as usize;
        let want =
            [("obs_dim", task.obs_dim()), ("action_dim", task.action_dim()), ("act_steps", task.act_steps()), ("max_episode_steps", task.max_episode_steps())];
        for (k, v) in want {
            ensure!(
                got(k) == v,
                "the Robomimic worker describes {} with {k} = {}, robofft expects {v}: the simulator module is not this robofft's",
                task.name(),
                got(k)
            );
        }
        Ok(())
    }

    pub fn cfg(&self) -> &RobomimicConfig {
        &self.cfg
    }

    pub fn task(&self) -> Task {
        self.cfg.task
    }

    pub fn worker_pids(&self) -> Vec<u32> {
        self.pool.pids()
    }

    pub fn worker_of(&self, slot: usize) -> usize {
        self.pool.worker_of(slot)
    }

    pub fn worker_places(&self) -> Vec<String> {
        self.pool.places()
    }

    pub fn worker_versions(&self) -> &serde_json::Value {
        self.pool.versions()
    }

    /// Workers restarted so far (crashed or hung).
    pub fn restarts(&self) -> usize {
        self.pool.restarts
    }

    /// Ends every episode at its first successful chunk (evaluations), or not (training: DPPO's episodes run to
    /// the cap).
    pub fn set_end_on_success(&mut self, on: bool) {
        self.end_on_success = on;
    }

    /// Finished episodes since the last call.
    pub fn take_episodes(&mut self) -> Vec<EpisodeRecord> {
        std::mem::take(&mut self.finished)
    }

    fn observation(state: &serde_json::Value, what: &str, dim: usize) -> Result<EnvObservation> {
        let state: Vec<f32> = serde_json::from_value::<Vec<f64>>(state.clone())
            .with_context(|| format!("{what}: the worker's observation is not a list of numbers"))?
            .into_iter()
            .map(|x| x as f32)
            .collect();
        ensure!(state.len() == dim, "{what}: the worker gave an observation of {} numbers, the task has {dim}", state.len());
        ensure!(state.iter().all(|x| x.is_finite()), "{what}: the simulator gave a non-finite observation {state:?}");
        Ok(EnvObservation { images: vec![], image_masks: vec![], prompt: String::new(), state })
    }

    fn batch(&mut self, reqs: Vec<(usize, Request)>, timeout: Duration) -> Result<Vec<std::result::Result<serde_json::Value, WorkerFailure>>> {
        let (replies, restarted) = self.pool.batch(&reqs, timeout)?;
        for w in restarted {
            for (i, s) in self.slots.iter_mut().enumerate() {
                if self.pool.worker_of(i) == w {
                    s.lost = true;
                }
            }
        }
        Ok(replies.into_iter().map(|r| r.map(|(reply, _)| reply.value.unwrap_or_default())).collect())
    }

    /// Starts the given episodes, in parallel over the workers.
    pub fn reset_many(&mut self, resets: &[(usize, u64)]) -> Result<Vec<EnvObservation>> {
        for &(i, _) in resets {
            ensure!(i < self.slots.len(), "env {i} out of range: {} envs", self.slots.len());
        }
        let task = self.cfg.task.name();
        let make = |(slot, episode): (usize, u64)| (slot, Request::call("reset", vec![json!(slot), json!(task), json!(ENV_SEED), json!(episode)]));
        let mut replies = self.batch(resets.iter().map(|&r| make(r)).collect(), self.cfg.reset_timeout)?;
        // A reset is not part of an episode: a worker that died in it is retried once, then it is an error.
        for (k, &r) in resets.iter().enumerate() {
            if let Err(WorkerFailure::Dead(_)) = &replies[k] {
                replies[k] = self.batch(vec![make(r)], self.cfg.reset_timeout)?.pop().expect("one reply");
            }
        }
        let dim = self.cfg.task.obs_dim();
        let mut out = Vec::with_capacity(resets.len());
        for (r, &(slot, episode)) in replies.into_iter().zip(resets) {
            let v = r.map_err(|e| anyhow::anyhow!("resetting Robomimic env {slot} for episode {episode}: {e}"))?;
            let obs = Self::observation(&v["obs"], &format!("env {slot}, episode {episode}"), dim)?;
            self.slots[slot] = Slot { record: Some(EpisodeRecord { episode, ..Default::default() }), last: Some(obs.clone()), ..Default::default() };
            out.push(obs);
        }
        Ok(out)
    }

    fn finish(&mut self, slot: usize, infra: bool) {
        let s = &mut self.slots[slot];
        s.done = true;
        if let Some(mut r) = s.record.take() {
            r.infra_failure |= infra;
            self.finished.push(r);
        }
    }
}

impl VecEnv for RobomimicEnv {
    fn num_envs(&self) -> usize {
        self.cfg.num_envs
    }

    fn action_dim(&self) -> usize {
        self.cfg.task.action_dim()
    }

    fn max_steps(&self) -> usize {
        self.cfg.task.max_episode_steps()
    }

    fn reset(&mut self, i: usize, episode: u64) -> Result<EnvObservation> {
        Ok(self.reset_many(&[(i, episode)])?.pop().expect("one observation"))
    }

    fn reset_batch(&mut self, resets: &[(usize, u64)]) -> Result<Vec<EnvObservation>> {
        self.reset_many(resets)
    }

    fn step(&mut self, active: &[usize], actions: &[Vec<f32>]) -> Result<Vec<(EnvObservation, StepOutcome)>> {
        ensure!(active.len() == actions.len(), "{} envs stepped with {} actions", active.len(), actions.len());
        let task = self.cfg.task;
        let mut reqs = Vec::new();
        for (&i, a) in active.iter().zip(actions) {
            ensure!(i < self.slots.len(), "env {i} out of range: {} envs", self.slots.len());
            ensure!(a.len() == task.action_dim(), "Robomimic {} takes {}-D actions, env {i} got {}", task.name(), task.action_dim(), a.len());
            let s = &self.slots[i];
            if s.record.is_none() || s.done {
                bail!("env {i} is stepped without a running episode: reset it first");
            }
            if !s.lost {
                if let Some(bad) = a.iter().find(|x| !x.is_finite()) {
                    bail!("non-finite action {bad} for env {i}");
                }
                let action: Vec<f64> = a.iter().map(|&x| x as f64).collect();
                // One low-level step per call: the chunk bookkeeping (DPPO's success) is done here.
                reqs.push((i, Request::call("step", vec![json!(i), json!([action])])));
            }
        }
        let slots_of: Vec<usize> = reqs.iter().map(|(i, _)| *i).collect();
        let t0 = Instant::now();
        let replies = self.batch(reqs, self.cfg.step_timeout)?;
        self.step_wall_seconds += t0.elapsed().as_secs_f64();
        let mut by_slot: std::collections::HashMap<usize, _> = slots_of.into_iter().zip(replies).collect();
        let (dim, act_steps, cap) = (task.obs_dim(), task.act_steps(), task.max_episode_steps());
        let mut out = Vec::with_capacity(active.len());
        for &i in active {
            let infra = |env: &mut Self, why: Option<String>| {
                if let Some(w) = why {
                    tracing::warn!("Robomimic env {i}: episode lost to an infrastructure failure: {w}");
                }
                env.finish(i, true);
                let obs = env.slots[i].last.clone().expect("a reset env has an observation");
                (obs, StepOutcome { reward: 0.0, success: false, terminated: false, truncated: false, infra_failure: true })
            };
            match by_slot.remove(&i) {
                None => out.push(infra(self, None)),
                Some(Err(WorkerFailure::Dead(w))) => out.push(infra(self, Some(w))),
                Some(Err(WorkerFailure::Python(w))) => {
                    // The env raised (e.g. unstable physics): it is rebuilt at the next reset.
                    let t = self.cfg.step_timeout;
                    let _ = self.pool.call(i, &Request::call("close", vec![json!(i)]), t);
                    out.push(infra(self, Some(w)))
                }
                Some(Ok(v)) => {
                    self.python_seconds += v["python_seconds"].as_f64().unwrap_or(0.0);
                    let obs = Self::observation(&v["obs"], &format!("env {i}"), dim)?;
                    let reward = v["rewards"].get(0).and_then(|r| r.as_f64()).context("the worker's step reply has no reward")? as f32;
                    let end_on_success = self.end_on_success;
                    let s = &mut self.slots[i];
                    s.steps += 1;
                    if reward >= 1.0 {
                        s.chunk_rewarded += 1;
                    }
                    // A chunk window closes every act_steps steps from the episode's start.
                    let mut success = false;
                    if s.steps.is_multiple_of(act_steps) {
                        success = s.chunk_rewarded == act_steps;
                        s.chunk_rewarded = 0;
                    }
                    let rec = s.record.as_mut().expect("checked above");
                    let terminated = success && end_on_success;
                    let truncated = !terminated && s.steps >= cap;
                    let outcome = StepOutcome { reward, success, terminated, truncated, infra_failure: false };
                    rec.record_step(&outcome);
                    s.last = Some(obs.clone());
                    if terminated || truncated {
                        self.finish(i, false);
                    }
                    out.push((obs, outcome));
                }
            }
        }
        Ok(out)
    }
}

/// The held-out evaluation: episodes `EVAL_EPISODE_BASE + k` for k < `p.episodes`, each ended at its first
/// successful chunk or at the cap, the policy's noise from `p.seed`.
pub fn evaluate_robomimic(env: &mut RobomimicEnv, actor: &mut dyn Actor, p: &EvalProtocol, on_end: &mut dyn FnMut(&EpisodeRecord)) -> Result<EvalReport> {
    use rand::SeedableRng;
    let task = env.task();
    ensure!(
        actor.replan_steps() == task.act_steps(),
        "Robomimic {} is evaluated with chunks of {} actions (DPPO's act_steps, which its success criterion counts), the actor executes {}",
        task.name(),
        task.act_steps(),
        actor.replan_steps()
    );
    ensure!(
        p.max_steps.is_none_or(|m| m == task.max_episode_steps()),
        "Robomimic episodes end at the task's cap ({}); eval.max_steps cannot change it",
        task.max_episode_steps()
    );
    let ids: Vec<u64> = (0..p.episodes as u64).map(|k| EVAL_EPISODE_BASE + k).collect();
    let _ = env.take_episodes();
    env.set_end_on_success(true);
    let mut rng = rand::rngs::StdRng::seed_from_u64(p.seed);
    let t0 = Instant::now();
    let result = run_episodes(actor, env, &ids, &mut rng, on_end);
    env.set_end_on_success(false);
    let mut records = result?;
    let _ = env.take_episodes();
    records.sort_by_key(|r| r.episode);
    let protocol = ProtocolInfo {
        group: format!("robomimic_{}", task.name()),
        trials_per_task: p.episodes,
        num_steps_wait: 0,
        replan_steps: actor.replan_steps(),
        denoise_steps: p.denoise_steps,
        max_steps: task.max_episode_steps(),
        seed: p.seed,
        fast_render: false,
    };
    let episodes =
        records.into_iter().map(|r| EpisodeReport { init_state: (r.episode - EVAL_EPISODE_BASE) as usize, record: r, frames: vec![], video: None }).collect();
    let name = task.name().to_string();
    Ok(EvalReport {
        protocol: Some(protocol),
        tasks: vec![TaskReport { task_id: 0, language: format!("Robomimic {name} (state)"), name, episodes }],
        eval_s: t0.elapsed().as_secs_f64(),
    })
}

/// A demonstration set of a Robomimic task, raw (robosuite's units), as `robomimic_sim.read_dataset` read it.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// "dppo" (train.npz [+ normalization.npz]) or "robomimic" (low-dim HDF5).
    pub layout: String,
    /// [n][obs_dim] and [n][action_dim], trajectories back to back.
    pub states: Vec<Vec<f32>>,
    pub actions: Vec<Vec<f32>>,
    pub traj_lengths: Vec<usize>,
    /// DPPO's normalization.npz, when the set came with one: (obs_min, obs_max, action_min, action_max).
    pub normalization: Option<[Vec<f32>; 4]>,
}

impl Dataset {
    /// The (first index, length) of each trajectory.
    pub fn trajectories(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.traj_lengths.iter().scan(0, |start, &n| {
            let s = *start;
            *start += n;
            Some((s, n))
        })
    }
}

/// Reads `path` (DPPO's directory or robomimic's HDF5) for `task` in a worker of the Robomimic venv (h5py and
/// numpy are there; `worker_exe` serves it, default this executable); no simulator is built. Every problem — a
/// missing file, another layout, a width that is not the task's — is an error naming the file and the value.
pub fn read_dataset(path: &Path, task: Task, venv: Option<&Path>, worker_exe: Option<&Path>) -> Result<Dataset> {
    let venv = robomimic_venv(venv)?;
    let exe = match worker_exe {
        Some(p) => p.to_path_buf(),
        None => std::env::current_exe().context("locating the robofft executable for the worker")?,
    };
    let mut pool = Pool::start(robomimic_sim(exe, &venv, false), 1, Duration::from_secs(300))?;
    let req = Request::call("read_dataset", vec![json!(path.display().to_string()), json!(task.name())]);
    let (reply, blob) = pool.call(0, &req, Duration::from_secs(600)).map_err(|e| anyhow::anyhow!("reading the dataset {}: {e}", path.display()))?;
    let v = reply.value.unwrap_or_default();
    let n = v["n"].as_u64().context("the dataset reply has no `n`")? as usize;
    let (od, ad) = (task.obs_dim(), task.action_dim());
    let sizes: Vec<usize> = reply.arrays.iter().map(|s| s.iter().product()).collect();
    ensure!(
        sizes == [n * od * 8, n * ad * 8] && blob.len() == sizes.iter().sum::<usize>(),
        "the dataset reply's arrays {:?} are not [{n}×{od}, {n}×{ad}] float64",
        reply.arrays
    );
    let floats = |bytes: &[u8], d: usize| -> Vec<Vec<f32>> {
        let all: Vec<f32> = bytes.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32).collect();
        all.chunks(d).map(|r| r.to_vec()).collect()
    };
    let (s, a) = blob.split_at(sizes[0]);
    let traj_lengths: Vec<usize> = serde_json::from_value(v["traj_lengths"].clone()).context("the dataset reply's traj_lengths")?;
    let normalization = match &v["normalization"] {
        serde_json::Value::Null => None,
        m => {
            let get = |k: &str, d: usize| -> Result<Vec<f32>> {
                let x: Vec<f64> = serde_json::from_value(m[k].clone()).with_context(|| format!("normalization.npz's {k}"))?;
                ensure!(x.len() == d, "{}: normalization.npz's {k} has {} values, the task's width is {d}", path.display(), x.len());
                Ok(x.into_iter().map(|x| x as f32).collect())
            };
            Some([get("obs_min", od)?, get("obs_max", od)?, get("action_min", ad)?, get("action_max", ad)?])
        }
    };
    Ok(Dataset { layout: v["layout"].as_str().unwrap_or_default().into(), states: floats(s, od), actions: floats(a, ad), traj_lengths, normalization })
}
