//! `LiberoEnv`: a batch of real LIBERO environments behind robofft's `VecEnv`, spread over worker processes.
//!
//! LIBERO is one client of the generic Python-simulator worker (`pool`, `worker`, `protocol`): its Python
//! side is `python/libero_worker.py`, compiled in; [`libero_sim`] is its description to the pool. Env slot
//! `i` lives in worker `i % num_workers`. A batched call sends every request first and then collects the
//! replies, so the workers simulate and render in parallel while the parent waits. Episode ids map to the
//! benchmark's fixed init states through `robofft_env::episode::TaskEpisodes` (50 init states per task).

use crate::observation::{env_observation, raw_images, FrameMeta};
use crate::pool::{available_memory_gib, Pool, SimSpec, WorkerFailure};
use crate::protocol::Request;
use crate::suite::{StepLimit, Suite};
use crate::venv::{PyVenv, VenvRule};
use anyhow::{bail, ensure, Context, Result};
use robofft_env::episode::{EpisodeRecord, TaskEpisodes};
use robofft_env::{EnvObservation, StepOutcome, VecEnv};
use robofft_model::preprocess::RgbImage;
use serde_json::json;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The Python side of a LIBERO worker.
pub const WORKER_PY: &str = include_str!("../python/libero_worker.py");

pub const SETUP_HINT: &str = "run `bash scripts/setup_libero.sh` from the robofft checkout (it installs the rendering libraries and the venv)";

/// Where LIBERO's venv is found (`scripts/setup_libero.sh` makes `.venv-libero`).
pub const LIBERO_VENV: VenvRule =
    VenvRule { env_var: "ROBOFFT_LIBERO_VENV", dir_name: ".venv-libero", installed: "libero/libero", name: "LIBERO", setup_hint: SETUP_HINT };

/// LIBERO's venv: an explicit path, `$ROBOFFT_LIBERO_VENV`, or `.venv-libero` above the robofft binary.
pub fn libero_venv(explicit: Option<&Path>) -> Result<PyVenv> {
    PyVenv::locate(&LIBERO_VENV, explicit)
}

/// LIBERO as the generic worker pool serves it: `libero_worker.py` in the venv's interpreter, rendering with
/// `mujoco_gl` (`egl` or `osmesa`; both render the same pixels on Mesa's llvmpipe).
pub fn libero_sim(exe: PathBuf, venv: &PyVenv, mujoco_gl: &str, verbose: bool) -> SimSpec {
    SimSpec {
        name: "LIBERO".into(),
        exe,
        module: "libero_worker".into(),
        source: Some(WORKER_PY.into()),
        sys_path: vec![],
        site_packages: Some(venv.site_packages.clone()),
        python: Some(venv.python.clone()),
        env: vec![
            ("MUJOCO_GL".into(), mujoco_gl.into()),
            ("PYOPENGL_PLATFORM".into(), mujoco_gl.into()),
            // One llvmpipe thread per env: more threads only fight over the two cores (libero.md §4).
            ("LP_NUM_THREADS".into(), std::env::var("LP_NUM_THREADS").unwrap_or_else(|_| "1".into())),
        ],
        verbose,
        setup_hint: SETUP_HINT.into(),
        requires: "libero".into(),
    }
}

/// LIBERO's dummy action while objects settle: no motion, gripper open.
pub const NOOP_ACTION: [f64; 7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
pub const ACTION_DIM: usize = 7;

/// A worker's answer to one request: an observation (header + image blob) or why there is none.
type FrameReply = std::result::Result<(FrameMeta, Vec<u8>), WorkerFailure>;
pub const STATE_DIM: usize = 8;

#[derive(Debug, Clone)]
pub struct LiberoConfig {
    pub suite: Suite,
    /// Task ids of the suite the episodes cycle through; empty = all.
    pub tasks: Vec<usize>,
    pub num_envs: usize,
    pub num_workers: usize,
    pub step_limit: StepLimit,
    /// No-op steps after the init state before the policy acts (openpi 10; RLinf 15).
    pub num_steps_wait: usize,
    /// Camera resolution rendered (openpi 256; the model's pre-processing resizes with pad).
    pub resolution: usize,
    /// Base of the per-episode seed (openpi seeds 7): fixtures are re-placed randomly at every hard reset,
    /// the init states do not cover them. Each reset is seeded from (seed, task, init state).
    pub seed: u64,
    /// No shadows, reflections or MSAA: about 2× faster, but not the images pretrained policies saw.
    pub fast_render: bool,
    /// Camera slots of the model (π0: 3; the third is a masked black image).
    pub num_cameras: usize,
    /// Keep every agentview frame of an episode in its record (videos).
    pub record_frames: bool,
    pub venv: Option<PathBuf>,
    /// The executable that serves `sim-worker` (default: this one).
    pub worker_exe: Option<PathBuf>,
    pub mujoco_gl: String,
    pub step_timeout: Duration,
    /// Env construction plus reset (first use in a fresh venv JIT-compiles numba and fills Mesa's cache).
    pub reset_timeout: Duration,
    pub gib_per_env: f64,
    pub verbose: bool,
    /// The workers as Ray actors (`env.backend = "ray"`); `num_workers` is then their number.
    pub ray: Option<crate::ray::RayConfig>,
}

impl Default for LiberoConfig {
    fn default() -> Self {
        Self {
            suite: Suite::Spatial,
            tasks: vec![],
            num_envs: 1,
            num_workers: 1,
            step_limit: StepLimit::Eval,
            num_steps_wait: 10,
            resolution: 256,
            seed: 7,
            fast_render: false,
            num_cameras: 3,
            record_frames: false,
            venv: None,
            worker_exe: None,
            mujoco_gl: std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()),
            step_timeout: Duration::from_secs(60),
            reset_timeout: Duration::from_secs(300),
            gib_per_env: 2.0,
            verbose: std::env::var("ROBOFFT_LIBERO_VERBOSE").is_ok_and(|v| v == "1"),
            ray: None,
        }
    }
}

/// A task of a suite, as LIBERO describes it.
#[derive(Debug, Clone)]
pub struct TaskInfo {
    pub id: usize,
    pub name: String,
    pub language: String,
    pub num_init_states: usize,
}

/// One finished episode.
#[derive(Debug, Clone)]
pub struct LiberoEpisode {
    /// Its id, success, policy steps (after the warm-up), return and infrastructure failure.
    pub record: EpisodeRecord,
    pub task: usize,
    pub init_state: usize,
    /// Agentview frames, as the policy saw them (when `record_frames`).
    pub frames: Vec<RgbImage>,
}

#[derive(Debug, Default)]
struct SlotState {
    episode: Option<LiberoEpisode>,
    last: Option<EnvObservation>,
    last_raw: Option<(FrameMeta, Vec<u8>)>,
    prompt: String,
    /// The slot's env died with its worker: its episode ends as an infrastructure failure.
    lost: bool,
    done: bool,
    recording: bool,
}

/// Per-step timing, for the overhead benchmark.
#[derive(Debug, Default, Clone, Copy)]
pub struct StepTiming {
    pub steps: u64,
    /// Parent wall time of batched step calls.
    pub wall_seconds: f64,
    /// Σ over envs of time inside `env.step` in Python.
    pub python_seconds: f64,
    /// Σ over envs of the parent's per-reply conversion (frame → EnvObservation).
    pub convert_seconds: f64,
}

pub struct LiberoEnv {
    cfg: LiberoConfig,
    pool: Pool,
    slots: Vec<SlotState>,
    pub tasks: Vec<TaskInfo>,
    finished: Vec<LiberoEpisode>,
    pub timing: StepTiming,
    /// With `record_frames`: only these episodes keep frames (None = all). A 220-step episode is 43 MB of
    /// 256² frames, so evaluations record only the episodes they make videos of. Set by an `EvalSession`.
    record_only: Option<HashSet<u64>>,
}

/// What an evaluation changes about the training envs, for its duration.
#[derive(Debug, Clone)]
pub struct EvalSettings {
    /// The tasks the evaluation's episode ids map to (see the module doc).
    pub tasks: Vec<usize>,
    pub step_limit: StepLimit,
    /// With `record_frames`: the episodes that keep their frames (videos); the others record none.
    pub record: HashSet<u64>,
}

/// The envs under an evaluation's settings; the training settings come back when it is dropped, whatever
/// happened in between. Episodes finished before it began are not mixed into its own.
pub struct EvalSession<'a> {
    env: &'a mut LiberoEnv,
    saved: Option<(Vec<usize>, StepLimit)>,
}

impl EvalSession<'_> {
    pub fn env(&self) -> &LiberoEnv {
        self.env
    }
    /// The evaluation's finished episodes so far.
    pub fn take_episodes(&mut self) -> Vec<LiberoEpisode> {
        self.env.take_episodes()
    }
}

impl Drop for EvalSession<'_> {
    fn drop(&mut self) {
        if let Some((tasks, limit)) = self.saved.take() {
            self.env.cfg.tasks = tasks;
            self.env.cfg.step_limit = limit;
        }
        self.env.record_only = None;
    }
}

impl VecEnv for EvalSession<'_> {
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }
    fn action_dim(&self) -> usize {
        self.env.action_dim()
    }
    fn max_steps(&self) -> usize {
        self.env.max_steps()
    }
    fn reset(&mut self, i: usize, episode: u64) -> Result<EnvObservation> {
        self.env.reset(i, episode)
    }
    fn reset_batch(&mut self, resets: &[(usize, u64)]) -> Result<Vec<EnvObservation>> {
        self.env.reset_many(resets)
    }
    fn step(&mut self, active: &[usize], actions: &[Vec<f32>]) -> Result<Vec<(EnvObservation, StepOutcome)>> {
        self.env.step(active, actions)
    }
}

impl LiberoEnv {
    pub fn new(mut cfg: LiberoConfig) -> Result<Self> {
        if let Some(r) = &cfg.ray {
            cfg.num_workers = r.actors;
        }
        ensure!(cfg.num_envs >= 1, "num_envs must be at least 1");
        ensure!(cfg.num_workers >= 1 && cfg.num_workers <= cfg.num_envs, "num_workers must be in 1..=num_envs ({}), got {}", cfg.num_envs, cfg.num_workers);
        ensure!(cfg.resolution >= 32, "resolution {} is too small", cfg.resolution);
        // Ray's envs render on their own nodes: this machine's memory is not theirs to check.
        if let Some(avail) = available_memory_gib().filter(|_| cfg.ray.is_none()) {
            let need = cfg.num_envs as f64 * cfg.gib_per_env + 0.5;
            if need > avail {
                let fit = ((avail - 0.5) / cfg.gib_per_env).floor().max(0.0) as usize;
                bail!(
                    "{} LIBERO envs need about {need:.1} GiB ({:.1} GiB per rendering env) but {avail:.1} GiB is available: use at most {fit} envs",
                    cfg.num_envs,
                    cfg.gib_per_env
                );
            }
        }
        let venv = libero_venv(cfg.venv.as_deref())?;
        let exe = match &cfg.worker_exe {
            Some(p) => p.clone(),
            None => std::env::current_exe().context("locating the robofft executable for the workers")?,
        };
        let spec = libero_sim(exe, &venv, &cfg.mujoco_gl, cfg.verbose);
        let mut pool = match &cfg.ray {
            None => Pool::start(spec, cfg.num_workers, cfg.reset_timeout)?,
            Some(r) => {
                let pool = Pool::start_ray(spec, r, &venv.root, cfg.reset_timeout)?;
                // The run's first lines say where its simulators are (and let a test find the actors).
                for p in pool.places() {
                    eprintln!("[env] ray: {p}");
                }
                pool
            }
        };
        let (reply, _) = pool
            .call(0, &Request::call("describe_suite", vec![json!(cfg.suite.name())]), cfg.reset_timeout)
            .map_err(|e| anyhow::anyhow!("describing {}: {e}", cfg.suite.name()))?;
        let all: Vec<serde_json::Value> = serde_json::from_value(reply.value.unwrap_or_default())?;
        let tasks: Vec<TaskInfo> = all
            .iter()
            .enumerate()
            .map(|(id, t)| TaskInfo {
                id,
                name: t["name"].as_str().unwrap_or_default().into(),
                language: t["language"].as_str().unwrap_or_default().into(),
                num_init_states: t["num_init_states"].as_u64().unwrap_or(0) as usize,
            })
            .collect();
        for &t in &cfg.tasks {
            ensure!(t < tasks.len(), "{} has tasks 0..{}, not {t}", cfg.suite.name(), tasks.len() - 1);
        }
        let slots = (0..cfg.num_envs).map(|_| SlotState::default()).collect();
        Ok(Self { cfg, pool, slots, tasks, finished: vec![], timing: StepTiming::default(), record_only: None })
    }

    pub fn cfg(&self) -> &LiberoConfig {
        &self.cfg
    }

    /// Seconds a step may take before its worker counts as hung (and is restarted).
    pub fn set_step_timeout(&mut self, t: Duration) {
        self.cfg.step_timeout = t;
    }

    /// Runs the envs under `settings` until the session is dropped (see `EvalSession`).
    pub fn evaluation(&mut self, settings: EvalSettings) -> Result<EvalSession<'_>> {
        for &t in &settings.tasks {
            ensure!(t < self.tasks.len(), "task {t} is not in {} (tasks 0..{})", self.cfg.suite.name(), self.tasks.len().saturating_sub(1));
        }
        let _ = self.take_episodes();
        let saved = (std::mem::replace(&mut self.cfg.tasks, settings.tasks), std::mem::replace(&mut self.cfg.step_limit, settings.step_limit));
        self.record_only = Some(settings.record);
        Ok(EvalSession { env: self, saved: Some(saved) })
    }

    pub fn max_episode_steps(&self) -> usize {
        self.cfg.suite.max_steps(self.cfg.step_limit)
    }

    fn task_ids(&self) -> Vec<usize> {
        if self.cfg.tasks.is_empty() {
            (0..self.tasks.len()).collect()
        } else {
            self.cfg.tasks.clone()
        }
    }

    /// The episode ids of this suite: its init states per task (the benchmark's 50).
    pub fn episode_ids(&self) -> TaskEpisodes {
        TaskEpisodes { per_task: self.tasks.first().map_or(1, |t| t.num_init_states) }
    }

    /// (task id, init state) of an episode id, over the current task list.
    pub fn episode_task(&self, episode: u64) -> (usize, usize) {
        let ids = self.task_ids();
        let (index, init_state) = self.episode_ids().decode(episode, ids.len());
        let task = ids[index];
        (task, init_state % self.tasks[task].num_init_states.max(1))
    }

    pub fn worker_of(&self, slot: usize) -> usize {
        self.pool.worker_of(slot)
    }

    pub fn worker_pids(&self) -> Vec<u32> {
        self.pool.pids()
    }

    /// Where each worker runs (a local pid, or a Ray actor's node and port).
    pub fn worker_places(&self) -> Vec<String> {
        self.pool.places()
    }

    /// The Ray actors' endpoints (`env.backend = "ray"`).
    pub fn ray_endpoints(&self) -> Option<Vec<crate::ray::Endpoint>> {
        self.pool.endpoints().map(|e| e.to_vec())
    }

    /// The run's secret for its Ray actors, for a tool or test in this process that talks to them itself.
    pub fn ray_secret(&self) -> Option<&[u8]> {
        self.pool.secret()
    }

    pub fn worker_versions(&self) -> &serde_json::Value {
        self.pool.versions()
    }

    /// Workers restarted so far (crashed or hung).
    pub fn restarts(&self) -> usize {
        self.pool.restarts
    }

    /// Finished episodes since the last call.
    pub fn take_episodes(&mut self) -> Vec<LiberoEpisode> {
        std::mem::take(&mut self.finished)
    }

    /// One request per (slot, request), the workers in parallel (see `Pool::batch`); the slots of a restarted
    /// worker lost their env, so their episodes end as infrastructure failures.
    fn batch(&mut self, reqs: Vec<(usize, Request)>, timeout: Duration) -> Result<Vec<FrameReply>> {
        let (replies, restarted) = self.pool.batch(&reqs, timeout)?;
        for w in restarted {
            for (i, s) in self.slots.iter_mut().enumerate() {
                if self.pool.worker_of(i) == w {
                    s.lost = true;
                }
            }
        }
        Ok(replies
            .into_iter()
            .map(|r| {
                r.and_then(|(reply, blob)| {
                    FrameMeta::from_reply(reply.value, &reply.arrays).map(|m| (m, blob)).map_err(|e| WorkerFailure::Python(format!("{e:#}")))
                })
            })
            .collect())
    }

    fn observation(&mut self, slot: usize, meta: &FrameMeta, blob: &[u8]) -> Result<EnvObservation> {
        if let Some(lang) = &meta.language {
            self.slots[slot].prompt = lang.clone();
        }
        env_observation(meta, blob, &self.slots[slot].prompt, self.cfg.num_cameras)
    }

    fn finish(&mut self, slot: usize, infra: bool) {
        let s = &mut self.slots[slot];
        s.done = true;
        if let Some(mut e) = s.episode.take() {
            e.record.infra_failure |= infra;
            self.finished.push(e);
        }
    }

    /// Resets several envs at once (env construction and reset take seconds: they run in parallel).
    pub fn reset_many(&mut self, resets: &[(usize, u64)]) -> Result<Vec<EnvObservation>> {
        for &(i, _) in resets {
            ensure!(i < self.slots.len(), "env {i} out of range: {} envs", self.slots.len());
        }
        let make = |env: &Self, (slot, episode): (usize, u64)| {
            let (task, init_state) = env.episode_task(episode);
            // Rebuilds the slot's env when the task or render settings changed, resets it to the init state and
            // runs the no-op warm-up.
            let c = &env.cfg;
            let args = vec![
                json!(slot),
                json!(c.suite.name()),
                json!(task),
                json!(init_state),
                json!(c.num_steps_wait),
                json!(c.resolution),
                json!(c.seed),
                json!(c.fast_render),
            ];
            (slot, Request::call("reset", args))
        };
        // An unfinished episode of a slot being reset is abandoned, not counted.
        for &(i, _) in resets {
            self.slots[i].episode = None;
        }
        let reqs: Vec<(usize, Request)> = resets.iter().map(|&r| make(self, r)).collect();
        let mut replies = self.batch(reqs, self.cfg.reset_timeout)?;
        // A reset is not part of an episode: a worker that died in it is retried once, then it is an error.
        for (k, &(slot, episode)) in resets.iter().enumerate() {
            if let Err(WorkerFailure::Dead(_)) = &replies[k] {
                let req = make(self, (slot, episode));
                replies[k] = self.batch(vec![req], self.cfg.reset_timeout)?.pop().expect("one reply");
            }
        }
        let mut out = Vec::with_capacity(resets.len());
        for (k, r) in replies.into_iter().enumerate() {
            let (slot, episode) = resets[k];
            let (meta, blob) = r.map_err(|e| anyhow::anyhow!("resetting LIBERO env {slot} for episode {episode}: {e}"))?;
            let obs = self.observation(slot, &meta, &blob)?;
            let (task, init_state) = self.episode_task(episode);
            let recording = self.cfg.record_frames && self.record_only.as_ref().is_none_or(|r| r.contains(&episode));
            let frames = if recording { vec![obs.images[0].clone()] } else { vec![] };
            let s = &mut self.slots[slot];
            s.recording = recording;
            s.episode = Some(LiberoEpisode { record: EpisodeRecord { episode, ..Default::default() }, task, init_state, frames });
            s.last = Some(obs.clone());
            s.last_raw = Some((meta, blob));
            s.lost = false;
            s.done = false;
            out.push(obs);
        }
        Ok(out)
    }

    /// robosuite's raw values of an env's last observation (test hook): eef pos/quat, gripper qpos and
    /// robosuite's own axis-angle of the quaternion.
    pub fn raw_state(&mut self, slot: usize) -> Result<serde_json::Value> {
        let t = self.cfg.step_timeout;
        self.pool.call(slot, &Request::call("raw_state", vec![json!(slot)]), t).map(|(r, _)| r.value.unwrap_or_default()).map_err(|e| anyhow::anyhow!("{e}"))
    }

    /// Moves `object` `dz` above `target` (test hook for success detection).
    pub fn place_object(&mut self, slot: usize, object: &str, target: &str, dz: f64) -> Result<()> {
        let t = self.cfg.step_timeout;
        self.pool
            .call(slot, &Request::call("place_object", vec![json!(slot), json!(object), json!(target), json!(dz)]), t)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    }

    /// The task's BDDL goal predicates, e.g. `[["in", "alphabet_soup_1", "basket_1_contain_region"]]`.
    pub fn goal_state(&mut self, slot: usize) -> Result<Vec<Vec<String>>> {
        let t = self.cfg.step_timeout;
        let (r, _) = self.pool.call(slot, &Request::call("goal_state", vec![json!(slot)]), t).map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(serde_json::from_value(r.value.unwrap_or_default())?)
    }

    /// robosuite's raw camera frames (unrotated) and values of an env's last observation.
    pub fn raw_frame(&self, slot: usize) -> Result<(FrameMeta, Vec<RgbImage>)> {
        let (meta, blob) = self.slots[slot].last_raw.as_ref().with_context(|| format!("env {slot} has no observation yet"))?;
        Ok((meta.clone(), raw_images(meta, blob)?))
    }
}

impl VecEnv for LiberoEnv {
    fn num_envs(&self) -> usize {
        self.cfg.num_envs
    }

    fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    fn max_steps(&self) -> usize {
        self.max_episode_steps()
    }

    fn reset(&mut self, i: usize, episode: u64) -> Result<EnvObservation> {
        Ok(self.reset_many(&[(i, episode)])?.pop().expect("one observation"))
    }

    fn reset_batch(&mut self, resets: &[(usize, u64)]) -> Result<Vec<EnvObservation>> {
        self.reset_many(resets)
    }

    fn step(&mut self, active: &[usize], actions: &[Vec<f32>]) -> Result<Vec<(EnvObservation, StepOutcome)>> {
        ensure!(active.len() == actions.len(), "{} envs stepped with {} actions", active.len(), actions.len());
        let max_steps = self.max_episode_steps();
        let mut reqs = Vec::new();
        let mut slot_of_req = Vec::new();
        for (&i, a) in active.iter().zip(actions) {
            ensure!(i < self.slots.len(), "env {i} out of range: {} envs", self.slots.len());
            ensure!(a.len() == ACTION_DIM, "LIBERO takes {ACTION_DIM}-D actions (6 delta EEF + gripper), env {i} got {}", a.len());
            let s = &self.slots[i];
            if s.episode.is_none() || s.done {
                bail!("env {i} is stepped without a running episode: reset it first");
            }
            if !s.lost {
                if let Some(bad) = a.iter().find(|x| !x.is_finite()) {
                    bail!("non-finite action {bad} for env {i}");
                }
                let action: Vec<f64> = a.iter().map(|&x| x as f64).collect();
                reqs.push((i, Request::call("step", vec![json!(i), json!(action)])));
                slot_of_req.push(i);
            }
        }
        let t0 = Instant::now();
        let replies = self.batch(reqs, self.cfg.step_timeout)?;
        let wall = t0.elapsed().as_secs_f64();
        let mut by_slot: std::collections::HashMap<usize, _> = slot_of_req.into_iter().zip(replies).collect();
        let mut out = Vec::with_capacity(active.len());
        let mut python = 0.0;
        let t1 = Instant::now();
        for &i in active {
            let infra = |env: &mut Self, why: Option<String>| {
                if let Some(w) = why {
                    tracing::warn!("LIBERO env {i}: episode lost to an infrastructure failure: {w}");
                }
                env.finish(i, true);
                let obs = env.slots[i].last.clone().expect("a reset env has an observation");
                (obs, StepOutcome { reward: 0.0, success: false, terminated: false, truncated: false, infra_failure: true })
            };
            match by_slot.remove(&i) {
                None => out.push(infra(self, None)),
                Some(Err(WorkerFailure::Dead(w))) => out.push(infra(self, Some(w))),
                Some(Err(WorkerFailure::Python(w))) => {
                    // The env raised (e.g. unstable physics): its state is unknown, so it is rebuilt at the next reset.
                    let t = self.cfg.step_timeout;
                    let _ = self.pool.call(i, &Request::call("close", vec![json!(i)]), t);
                    out.push(infra(self, Some(w)))
                }
                Some(Ok((meta, blob))) => {
                    python += meta.python_seconds;
                    let obs = self.observation(i, &meta, &blob)?;
                    let s = &mut self.slots[i];
                    let record = s.recording;
                    let ep = s.episode.as_mut().expect("checked above");
                    if record {
                        ep.frames.push(obs.images[0].clone());
                    }
                    // LIBERO's `done` is its success check; the reward is +1 at the first success.
                    let success = meta.success || meta.done;
                    let first = success && !ep.record.success;
                    let terminated = success;
                    let truncated = !terminated && ep.record.length + 1 >= max_steps;
                    let outcome = StepOutcome { reward: if first { 1.0 } else { 0.0 }, success, terminated, truncated, infra_failure: false };
                    ep.record.record_step(&outcome);
                    s.last = Some(obs.clone());
                    s.last_raw = Some((meta, blob));
                    if terminated || truncated {
                        self.finish(i, false);
                    }
                    out.push((obs, outcome));
                }
            }
        }
        self.timing.steps += out.len() as u64;
        self.timing.wall_seconds += wall;
        self.timing.python_seconds += python;
        self.timing.convert_seconds += t1.elapsed().as_secs_f64();
        Ok(out)
    }
}
