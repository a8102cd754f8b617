//! The one factory of a run's environments, keyed by `env.kind`, and the `[env]` section it reads. This is
//! the only place that names the kinds: a run gets a `Box<dyn RunEnv>` and never matches on one. It lives
//! beside LIBERO because it is the crate that sees every environment (the arena comes from `robofft-env`).
//! A new simulator adds a kind here, its `[env]` keys, and a `RunEnv` (a `VecEnv` over the generic worker
//! pool plus its evaluation).

use crate::libero_env::{LiberoConfig, LiberoEnv};
use crate::libero_eval::evaluate_libero;
use crate::suite::{StepLimit, Suite};
use anyhow::{bail, Context, Result};
use robofft_env::arena::ArenaObservation;
use robofft_env::arena_run::{arena_for_model, ArenaRun};
use robofft_env::evaluation::{Actor, EvalProtocol, EvalRequest, EVAL_DENOISE_STEPS, LIBERO_EVAL_SEED, LIBERO_TRIALS};
use robofft_env::report::EvalReport;
use robofft_env::{EpisodeRecord, RunEnv, VecEnv};
use robofft_model::Pi0Config;
use serde::{Deserialize, Serialize};

/// What an arena evaluation holds per episode, at least: its id and its record.
const EVAL_BYTES_PER_EPISODE: f64 = 128.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvKind {
    /// The built-in 2-D arena (coloured targets, instruction).
    Arena,
    /// Real LIBERO through the bridge.
    Libero,
}

/// A run config's `[env]` section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    pub kind: EnvKind,
    /// LIBERO suite: libero_spatial | libero_object | libero_goal | libero_10 | libero_90.
    #[serde(default)]
    pub suite: Option<String>,
    /// Task ids the training episodes cycle through (empty = all of the suite).
    #[serde(default)]
    pub tasks: Vec<usize>,
    /// LIBERO worker processes (the envs, `rl.rollout.num_envs`, are spread over them).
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
}

impl EnvSection {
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
        match self.kind {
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
                ..Default::default()
            })?,
        }),
    })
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
