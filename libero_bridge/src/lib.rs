//! Real LIBERO (robosuite 1.4 + MuJoCo, Python) behind robofft's `VecEnv`.
//!
//! - `suite`: suite names and episode limits;
//! - `venv`: finding the LIBERO venv that `scripts/setup_libero.sh` installs;
//! - `protocol`: the pipe protocol between robofft and its workers;
//! - `worker`: the worker process (embedded interpreter, `python/libero_worker.py`);
//! - `pool`: starting, calling, timing out and restarting workers;
//! - `observation`: openpi's observation conventions (180° rotation, 8-D state);
//! - `libero_env`: the batched environment the rollouts and the evaluation use.

pub mod libero_env;
pub mod observation;
pub mod pool;
pub mod protocol;
pub mod suite;
pub mod venv;
pub mod worker;

pub use libero_env::{EvalSession, EvalSettings, LiberoConfig, LiberoEnv, LiberoEpisode, TaskInfo};
pub use suite::{StepLimit, Suite};
