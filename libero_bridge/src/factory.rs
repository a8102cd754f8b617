//! The one factory of a run's environments, keyed by `env.kind`, and the `[env]` section it reads. This is
//! the only place that names the kinds: a run gets a `Box<dyn RunEnv>` and never matches on one. It lives
//! beside LIBERO because it is the crate that sees every environment (the arena comes from `robofft-env`).
//! A new simulator adds a kind here, its `[env]` keys, and a `RunEnv` (a `VecEnv` over the generic worker
//! pool plus its evaluation).

use crate::libero_env::{LiberoConfig, LiberoEnv};
use crate::libero_eval::evaluate_libero;
use crate::ray::RayConfig;
use crate::robomimic_env::{evaluate_robomimic, RobomimicConfig, RobomimicEnv, Task as RobomimicTask, EVAL_SEED as ROBOMIMIC_EVAL_SEED};
use crate::suite::{StepLimit, Suite};
use anyhow::{bail, Context, Result};
use robofft_env::arena::ArenaObservation;
use robofft_env::arena_run::{arena_for_model, ArenaRun};
use robofft_env::evaluation::{Actor, EvalProtocol, EvalRequest, EVAL_DENOISE_STEPS, LIBERO_EVAL_SEED, LIBERO_TRIALS};
use robofft_env::report::EvalReport;
use robofft_env::{EpisodeRecord, RunEnv, VecEnv};
use robofft_model::Pi0Config;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// What an arena evaluation holds per episode, at least: its id and its record.
const EVAL_BYTES_PER_EPISODE: f64 = 128.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvKind {
    /// The built-in 2-D arena (coloured targets, instruction).
    Arena,
    /// Real LIBERO through the bridge.
    Libero,
    /// Robomimic's state-only tasks on robosuite 1.5 (`robomimic_env.rs`), DPPO's conventions.
    Robomimic,
}

/// A run config's `[env]` section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    pub kind: EnvKind,
    /// LIBERO suite: libero_spatial | libero_object | libero_goal | libero_10 | libero_90.
    #[serde(default)]
    pub suite: Option<String>,
    /// Robomimic task: lift | can | square | transport.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// Task ids the training episodes cycle through (empty = all of the suite).
    #[serde(default)]
    pub tasks: Vec<usize>,
    /// Simulator worker processes, LIBERO's or Robomimic's (the envs, `rl.rollout.num_envs`, are spread over them).
    #[serde(default = "one")]
    pub num_workers: usize,
    /// "train" (RLinf: 240/240/320/480), "eval" (openpi: 220/280/300/520/400) or a number of steps.
    #[serde(default = "default_limit")]
    pub step_limit: toml::Value,
    #[serde(default = "default_wait")]
    pub num_steps_wait: usize,
    /// No shadows/reflections/MSAA: for smoke tests only.
    #[serde(default)]
    pub fast_render: bool,
    /// Arena only: "image" (rendered image + prompt, the default) or "state" (the state-only variant for
    /// state-input policies: agent and target positions, target colours and the instruction as one-hots).
    #[serde(default)]
    pub observation: Option<String>,
    /// Where LIBERO's workers run: "local" (processes on this machine, the default) or "ray" (actors on a Ray
    /// cluster, `[env.ray]`).
    #[serde(default, skip_serializing_if = "Backend::is_local")]
    pub backend: Backend,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ray: Option<RaySection>,
}

/// `env.backend`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    #[default]
    Local,
    Ray,
}

impl Backend {
    fn is_local(&self) -> bool {
        *self == Backend::Local
    }
}

/// `[env.ray]`: the Ray cluster and its env-pool actors (`ray.rs`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RaySection {
    /// `ray.init(address=…)`: the head's `host:port`, or "auto" (the cluster this machine belongs to).
    pub address: String,
    /// Actors (each one simulator process owning `envs_per_actor` envs); give this or `envs_per_actor`, or
    /// neither for as many as `env.num_workers`.
    #[serde(default)]
    pub actors: Option<usize>,
    #[serde(default)]
    pub envs_per_actor: Option<usize>,
    /// Custom resources each actor needs, e.g. `{ sim = 1 }` to keep actors on nodes started with
    /// `--resources '{"sim": N}'`.
    #[serde(default)]
    pub resources: BTreeMap<String, f64>,
    /// How often Ray may restart each actor.
    #[serde(default = "default_restarts")]
    pub max_restarts: u32,
    /// Where actors listen: "node" (their node's cluster address, the default), "loopback", or an IP address
    /// (a wildcard, 0.0.0.0 or ::, listens on every interface of the node and is advertised as its address).
    #[serde(default = "default_host")]
    pub host: String,
}

/// The step Ray counts resource amounts in: it keeps them as fixed-point integers of 1/10000 (Ray 2.60:
/// `ray._raylet.RESOURCE_UNIT_SCALING`, `MIN_RESOURCE_GRANULARITY` in ray/_private/ray_constants.py).
pub const RAY_RESOURCE_STEP: f64 = 1e-4;
/// The most of a resource a Ray node may offer (`MAX_RESOURCE_QUANTITY`, ray/_private/ray_constants.py), so the
/// most an actor can usefully ask for. Ray keeps the fixed-point amount in an int64: above ~9.2e14 it wraps
/// around, and the actor is placed as if it had asked for nothing.
pub const RAY_RESOURCE_MAX: f64 = 1e14;
/// Ray's own resources, which an actor's `resources` may not name (Ray refuses CPU and GPU there, and memory and
/// object_store_memory; each actor takes 1 CPU and no GPU).
const RAY_RESERVED_RESOURCES: [&str; 4] = ["CPU", "GPU", "memory", "object_store_memory"];

/// `env.ray.resources.<name> = amount`, checked against what Ray can represent and honour.
pub fn check_resource(name: &str, amount: f64) -> Result<()> {
    let key = format!("env.ray.resources.{name}");
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_graphic()) {
        bail!(
            "{key:?}: {name:?} is not a Ray resource name: Ray takes names of printable ASCII characters without spaces (e.g. sim), as `ray start --resources '{{\"sim\": 2}}'` gives them"
        );
    }
    if RAY_RESERVED_RESOURCES.contains(&name) || name.contains("_group_") {
        bail!(
            "{key}: `{name}` is one of Ray's own resources, not a custom one (each actor takes 1 CPU and no GPU); use a custom resource that the simulator nodes offer, e.g. {{ sim = 1 }} with `ray start --resources '{{\"sim\": N}}'`"
        );
    }
    if !amount.is_finite() || !(RAY_RESOURCE_STEP..=RAY_RESOURCE_MAX).contains(&amount) {
        bail!(
            "{key} = {amount} is outside Ray's range {RAY_RESOURCE_STEP} to {RAY_RESOURCE_MAX:e} (Ray counts amounts in steps of {RAY_RESOURCE_STEP} in a 64-bit integer; beyond that the request would be void)"
        );
    }
    let units = amount / RAY_RESOURCE_STEP;
    if (units - units.round()).abs() > 1e-6 * units.max(1.0) {
        bail!(
            "{key} = {amount} is not a multiple of {RAY_RESOURCE_STEP}, the step Ray counts resources in (it would ask for {})",
            units.round() * RAY_RESOURCE_STEP
        );
    }
    if name.starts_with("node:") && amount > 1.0 {
        bail!("{key} = {amount}: Ray gives each node exactly 1 of its `{name}` resource, so ask for at most 1");
    }
    Ok(())
}

fn default_restarts() -> u32 {
    3
}
fn default_host() -> String {
    "node".into()
}

impl RaySection {
    /// The actors for `num_envs` envs: `actors`, or one per `envs_per_actor` envs, or else as many as the local
    /// backend's `env.num_workers` (so a config written for local workers runs on Ray with one `--set`). Both
    /// given must agree.
    pub fn actors_for(&self, num_envs: usize, num_workers: usize) -> Result<usize> {
        let per = |n: usize| num_envs.div_ceil(n);
        let actors = match (self.actors, self.envs_per_actor) {
            (_, Some(0)) => bail!("env.ray.envs_per_actor = 0: each actor owns at least one env"),
            (Some(a), Some(e)) if a != per(e) => bail!(
                "env.ray.actors = {a} and env.ray.envs_per_actor = {e} disagree: {num_envs} envs (rl.rollout.num_envs) at {e} per actor are {} actors; give one of the two",
                per(e)
            ),
            (Some(a), _) => a,
            (None, Some(e)) => per(e),
            (None, None) => num_workers,
        };
        if actors == 0 || actors > num_envs {
            bail!("env.ray.actors = {actors} must be in 1..=rl.rollout.num_envs ({num_envs})");
        }
        Ok(actors)
    }

    pub fn validate(&self, num_envs: usize, num_workers: usize) -> Result<()> {
        self.check_for_ray()?;
        self.actors_for(num_envs, num_workers)?;
        if self.max_restarts > 1000 {
            bail!("env.ray.max_restarts = {} is out of range (0 to 1000)", self.max_restarts);
        }
        if !matches!(self.host.as_str(), "node" | "loopback") && self.host.parse::<std::net::IpAddr>().is_err() {
            bail!("env.ray.host = {:?} must be \"node\", \"loopback\" or an IP address", self.host);
        }
        Ok(())
    }

    /// The address and resources as Ray will read them: what it cannot parse, represent or honour is an error
    /// here, naming the key, and never a void request or a retry loop inside ray.init.
    fn check_for_ray(&self) -> Result<()> {
        let address = self.address.trim();
        if address.is_empty() {
            bail!("env.ray.address is empty: give the head's \"host:port\" (what `ray start --head` printed) or \"auto\"");
        }
        // `auto`, a `ray://` (Ray Client) address, or host:port with a real port: anything else would only fail
        // inside ray.init, after its retries.
        if address != "auto" && !address.contains("://") {
            let (host, port) = address.rsplit_once(':').unwrap_or((address, ""));
            if host.trim_matches(['[', ']']).is_empty() || !port.parse::<u16>().is_ok_and(|p| p > 0) {
                bail!(
                    "env.ray.address = {:?} must be \"auto\" or the head's \"host:port\" (what `ray start --head` printed, e.g. \"10.0.0.1:6379\")",
                    self.address
                );
            }
        }
        for (k, v) in &self.resources {
            check_resource(k, *v)?;
        }
        Ok(())
    }

    /// The resolved settings for a run of `num_envs` envs; `namespace` keeps the run's actors apart.
    pub fn config(&self, num_envs: usize, num_workers: usize, namespace: String) -> Result<RayConfig> {
        // Checked here too: a caller that skipped `validate` must still never hand Ray a void request.
        self.check_for_ray()?;
        Ok(RayConfig {
            address: self.address.clone(),
            actors: self.actors_for(num_envs, num_workers)?,
            resources: self.resources.clone(),
            max_restarts: self.max_restarts,
            host: self.host.clone(),
            namespace,
        })
    }
}

fn one() -> usize {
    1
}
fn default_limit() -> toml::Value {
    toml::Value::String("train".into())
}
fn default_wait() -> usize {
    10
}

/// What the rest of a run config says that the `[env]` checks need.
#[derive(Debug, Clone)]
pub struct RunFacts<'a> {
    /// `rl.rollout.num_envs`.
    pub num_envs: usize,
    /// `eval.tasks`, `eval.episodes`.
    pub eval_tasks: &'a [usize],
    pub eval_episodes: usize,
    /// A `[pretrain]` section is present.
    pub pretrain: bool,
    /// `rl.rollout.replan_steps`: actions executed per policy call.
    pub replan_steps: usize,
}

impl EnvSection {
    /// `env.task`, checked: the Robomimic task.
    pub fn robomimic_task(&self) -> Result<RobomimicTask> {
        RobomimicTask::parse(self.task.as_deref().context("env.task is required for env.kind = \"robomimic\" (lift, can, square or transport)")?)
    }

    pub fn suite(&self) -> Result<Suite> {
        Suite::parse(self.suite.as_deref().context("env.suite is required for env.kind = \"libero\"")?)
    }

    pub fn step_limit(&self) -> Result<StepLimit> {
        match &self.step_limit {
            toml::Value::String(s) if s == "train" => Ok(StepLimit::Train),
            toml::Value::String(s) if s == "eval" => Ok(StepLimit::Eval),
            toml::Value::Integer(n) if *n > 0 => Ok(StepLimit::Custom(*n as usize)),
            v => bail!("env.step_limit must be \"train\", \"eval\" or a positive number of steps, not {v}"),
        }
    }

    /// `env.observation`, checked: the arena's variant.
    pub fn observation(&self) -> Result<ArenaObservation> {
        match self.observation.as_deref() {
            None | Some("image") => Ok(ArenaObservation::Image),
            Some("state") => Ok(ArenaObservation::State),
            Some(v) => bail!("env.observation = \"{v}\" is not an arena observation (valid: \"image\", \"state\")"),
        }
    }

    /// The section's checks against the rest of the run config, before any work.
    pub fn validate(&self, run: &RunFacts) -> Result<()> {
        if self.observation.is_some() && self.kind != EnvKind::Arena {
            bail!("env.observation applies to env.kind = \"arena\" only");
        }
        self.observation()?;
        match (self.backend, &self.ray) {
            (Backend::Local, Some(_)) => bail!("[env.ray] is read only with env.backend = \"ray\" (env.backend is \"local\")"),
            (Backend::Ray, None) => {
                bail!("env.backend = \"ray\" needs env.ray.address: the head's \"host:port\" (what `ray start --head` printed) or \"auto\"")
            }
            (Backend::Ray, Some(r)) => {
                if self.kind == EnvKind::Arena {
                    bail!("env.backend = \"ray\" runs a simulator's workers (LIBERO's, Robomimic's) as Ray actors; env.kind = \"arena\" runs inside robofft");
                }
                r.validate(run.num_envs, self.num_workers)?;
            }
            (Backend::Local, None) => {}
        }
        if self.task.is_some() && self.kind != EnvKind::Robomimic {
            bail!("env.task applies to env.kind = \"robomimic\" only (LIBERO's tasks are env.tasks)");
        }
        match self.kind {
            EnvKind::Robomimic => {
                let task = self.robomimic_task()?;
                if self.suite.is_some() || !self.tasks.is_empty() || !run.eval_tasks.is_empty() {
                    bail!("env.suite, env.tasks and eval.tasks are LIBERO's; a Robomimic run has one task, env.task = \"{}\"", task.name());
                }
                if self.num_workers == 0 || self.num_workers > run.num_envs {
                    bail!("env.num_workers = {} must be in 1..=rl.rollout.num_envs ({})", self.num_workers, run.num_envs);
                }
                if run.replan_steps != task.act_steps() {
                    bail!(
                        "rl.rollout.replan_steps = {} does not fit Robomimic {}: its chunks are {} actions (DPPO's act_steps, which the success criterion counts); set rl.rollout.replan_steps = {}",
                        run.replan_steps,
                        task.name(),
                        task.act_steps(),
                        task.act_steps()
                    );
                }
                if run.pretrain {
                    bail!("[pretrain] (behaviour cloning on the built-in task) needs env.kind = \"arena\"; a Robomimic policy is behaviour-cloned by `robofft pretrain --robomimic …`");
                }
            }
            EnvKind::Libero => {
                let suite = self.suite()?;
                self.step_limit()?;
                for &t in self.tasks.iter().chain(run.eval_tasks) {
                    if t >= suite.num_tasks() {
                        bail!("task {t} is not in {} (tasks 0..{})", suite.name(), suite.num_tasks() - 1);
                    }
                }
                if self.num_workers == 0 || self.num_workers > run.num_envs {
                    bail!("env.num_workers = {} must be in 1..=rl.rollout.num_envs ({})", self.num_workers, run.num_envs);
                }
                if run.pretrain {
                    bail!("[pretrain] (behaviour cloning on the built-in task) needs env.kind = \"arena\"");
                }
                if run.eval_episodes > LIBERO_TRIALS {
                    bail!(
                        "eval.episodes = {} is out of range (1 to {LIBERO_TRIALS}: LIBERO has {LIBERO_TRIALS} fixed init states per task)",
                        run.eval_episodes
                    );
                }
            }
            EnvKind::Arena => {
                if self.suite.is_some() {
                    bail!("env.suite applies to env.kind = \"libero\" only");
                }
                // An arena evaluation lists its episode ids and keeps each episode's record (about 128 B each, a floor).
                if let Some(avail) = robofft_model::config::available_memory_gib() {
                    let (per, avail) = (EVAL_BYTES_PER_EPISODE, avail * f64::from(1u32 << 30));
                    if run.eval_episodes as f64 * per > avail {
                        bail!(
                            "eval.episodes = {} needs about {} for its episode records, {} is available: the largest eval.episodes that fits is {}",
                            run.eval_episodes,
                            robofft_model::config::gib(run.eval_episodes as f64 * per),
                            robofft_model::config::gib(avail),
                            (avail / per).floor() as usize
                        );
                    }
                }
            }
        }
        Ok(())
    }
}

/// A run's environments for `section`: `num_envs` of them, rendered for `model`'s cameras; LIBERO keeps the
/// frames of evaluation episodes when `record_frames` (videos). One pool of workers serves the run's
/// rollouts and its evaluations.
pub fn make_env(section: &EnvSection, num_envs: usize, model: &Pi0Config, record_frames: bool) -> Result<Box<dyn RunEnv>> {
    make_env_for(section, num_envs, (model.num_cameras, model.vision.image_size), record_frames)
}

/// [`make_env`] for a policy that reads `cameras` = (camera slots, image side); a state-input policy reads
/// (0, 0) and takes the arena's state-only variant, which must then be the section's `env.observation`.
pub fn make_env_for(section: &EnvSection, num_envs: usize, cameras: (usize, usize), record_frames: bool) -> Result<Box<dyn RunEnv>> {
    let (num_cameras, image_size) = cameras;
    Ok(match section.kind {
        EnvKind::Arena => {
            let cfg = arena_for_model(image_size, num_cameras);
            let asked = section.observation()?;
            if asked != cfg.observation {
                bail!(
                    "env.observation = \"{}\" does not fit the policy, which reads {num_cameras} camera images (set env.observation = \"{}\")",
                    section.observation.as_deref().unwrap_or("image"),
                    if num_cameras == 0 { "state" } else { "image" }
                );
            }
            Box::new(ArenaRun::new(cfg, num_envs))
        }
        EnvKind::Robomimic => {
            if cameras.0 != 0 {
                bail!("Robomimic runs state-only: the policy reads {} camera images, and robofft renders none of Robomimic's cameras", cameras.0);
            }
            Box::new(RobomimicRun {
                env: RobomimicEnv::new(RobomimicConfig {
                    task: section.robomimic_task()?,
                    num_envs,
                    num_workers: section.num_workers,
                    ray: match &section.ray {
                        Some(r) if section.backend == Backend::Ray => Some(r.config(num_envs, section.num_workers, crate::ray::run_namespace())?),
                        _ => None,
                    },
                    ..Default::default()
                })?,
            })
        }
        EnvKind::Libero => Box::new(LiberoRun {
            train_tasks: section.tasks.clone(),
            env: LiberoEnv::new(LiberoConfig {
                suite: section.suite()?,
                tasks: section.tasks.clone(),
                num_envs,
                num_workers: section.num_workers,
                step_limit: section.step_limit()?,
                num_steps_wait: section.num_steps_wait,
                fast_render: section.fast_render,
                num_cameras,
                record_frames,
                ray: match &section.ray {
                    Some(r) if section.backend == Backend::Ray => Some(r.config(num_envs, section.num_workers, crate::ray::run_namespace())?),
                    _ => None,
                },
                ..Default::default()
            })?,
        }),
    })
}

/// Robomimic as a run's environment: training episodes to the cap; evaluations on held-out placements.
pub struct RobomimicRun {
    pub env: RobomimicEnv,
}

impl RunEnv for RobomimicRun {
    fn vec_env(&mut self) -> &mut dyn VecEnv {
        &mut self.env
    }

    fn eval_protocol(&self, r: &EvalRequest) -> EvalProtocol {
        EvalProtocol {
            tasks: vec![],
            episodes: r.episodes,
            // Each method evaluates with its own inference steps (RoboFFT-F 10, ReinFlow 4), as the paper and
            // ReinFlow do: a ReinFlow policy is finetuned as a 4-step chain.
            denoise_steps: r.rollout_denoise_steps,
            replan_steps: r.replan_steps,
            seed: ROBOMIMIC_EVAL_SEED,
            max_steps: r.max_steps,
            videos_per_task: 0,
        }
    }

    fn evaluate(&mut self, actor: &mut dyn Actor, p: &EvalProtocol, on_end: &mut dyn FnMut(&EpisodeRecord)) -> Result<EvalReport> {
        evaluate_robomimic(&mut self.env, actor, p, on_end)
    }
}

/// LIBERO as a run's environment: training episodes cycle through the training tasks; evaluations follow
/// openpi's protocol on the same workers.
pub struct LiberoRun {
    pub env: LiberoEnv,
    train_tasks: Vec<usize>,
}

impl RunEnv for LiberoRun {
    fn vec_env(&mut self) -> &mut dyn VecEnv {
        &mut self.env
    }

    fn eval_protocol(&self, r: &EvalRequest) -> EvalProtocol {
        let tasks = if !r.tasks.is_empty() {
            r.tasks.clone()
        } else if !self.train_tasks.is_empty() {
            self.train_tasks.clone()
        } else {
            (0..self.env.tasks.len()).collect()
        };
        EvalProtocol {
            tasks,
            episodes: r.episodes,
            denoise_steps: EVAL_DENOISE_STEPS,
            replan_steps: r.replan_steps,
            seed: LIBERO_EVAL_SEED,
            max_steps: r.max_steps,
            videos_per_task: r.videos_per_task,
        }
    }

    fn evaluate(&mut self, actor: &mut dyn Actor, p: &EvalProtocol, on_end: &mut dyn FnMut(&EpisodeRecord)) -> Result<EvalReport> {
        evaluate_libero(&mut self.env, actor, p, on_end)
    }
}
