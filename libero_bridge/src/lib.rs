//! Simulators beside `robofft-env`, and the one factory of a run's environments.
//!
//! The generic Python-simulator worker (no simulator named in it):
//! - `protocol`: the framed pipe protocol (JSON header + raw blob; `Hello` names the module, `Call`s its functions);
//! - `worker`: the worker process (robofft's hidden worker subcommand embedding CPython, serving one module);
//! - `pool`: starting, calling, timing out and restarting workers ([`pool::SimSpec`] describes a simulator);
//! - `venv`: finding a simulator's venv;
//! - `ray`: the workers as Ray actors on other machines (a Python driver, TCP with an HMAC challenge).
//!
//! LIBERO (robosuite 1.4 + MuJoCo), its first client — `python/libero_worker.py` plus:
//! - `suite`: suite names and episode limits;
//! - `observation`: openpi's observation conventions (180° rotation, 8-D state);
//! - `libero_env`: the batched environment the rollouts and the evaluation use, and its `SimSpec`;
//! - `libero_eval`: openpi's evaluation protocol → the typed report.
//!
//! Robomimic (robosuite 1.5 + MuJoCo 3.3, state-only), its second — `python/robomimic_sim.py` plus `robomimic_env`
//! (the batched environment, DPPO's episode bookkeeping and held-out evaluation, its `SimSpec`).
//!
//! `factory`: the `[env]` section and `make_env`, keyed by `env.kind`.
//!
//! The generic worker lives here rather than in `robofft-env` so that the env crate (which the trainer, the
//! policy crate and every test binary link) does not link CPython.

pub mod factory;
pub mod libero_env;
pub mod libero_eval;
pub mod observation;
pub mod pool;
pub mod protocol;
pub mod ray;
pub mod robomimic_env;
pub mod suite;
pub mod venv;
pub mod worker;

pub use factory::{make_env, make_env_for, EnvKind, EnvSection};
pub use libero_env::{libero_venv, EvalSession, EvalSettings, LiberoConfig, LiberoEnv, LiberoEpisode, TaskInfo};
pub use libero_eval::evaluate_libero;
pub use suite::{StepLimit, Suite};
