//! RoboFFT: forward-process PPO for π0 (the flow-matching loss as a surrogate log-likelihood), the π_RL
//! baselines beside it on the same buffer, critic and GAE, and a fast built-in task that proves learning.
//!
//! The environment interface (`VecEnv`, observations, episode records) and the built-in task (`arena`) are the
//! `robofft_env` crate; the policy bundle and its I/O conventions are `robofft_policy`.
//! The model is reached through the interface `robofft_policy::flow_policy` (π0 / π0.5 implement it in
//! `robofft_policy::pi0_flow`); how each family is built and trained is `flow_policy.rs` / `policies/`.
//! Where each idea of the paper lives: the surrogate ratio and KL in `surrogate.rs`, the clipped objective
//! in `ppo.rs`, GAE in `gae.rs`, GRPO's group-relative advantages in `grpo.rs`, the value head in `critic.rs`, Flow-SDE / Flow-Noise in `pi_rl.rs`, the
//! loop in `trainer.rs`, data collection in `rollout.rs`, behaviour-cloning
//! pretraining in `pretrain.rs`.

// The π_RL kernels and the rollout take the tensors of their formula explicitly (model, cache, state, chain
// states, grid, mask, rng): bundling them into structs would hide which quantity each step reads.
#![allow(clippy::too_many_arguments)]

pub mod algorithm;
pub mod algorithms;
pub mod builtin;
pub mod config;
pub mod critic;
pub mod eval_actor;
pub mod flow_policy;
pub mod gae;
pub mod grpo;
pub mod inputs;
/// The stop request lives below every crate that waits on something (`robofft_env::interrupt`: the rollout
/// and update loops here, the simulator pools and the Ray driver beside LIBERO); named here too, where the
/// training loops check it.
pub use robofft_env::interrupt;
pub mod memory;
pub mod metrics;
pub mod optim;
pub mod pi_rl;
pub mod policies;
pub mod ppo;
pub mod pretrain;
pub mod rollout;
pub mod surrogate;
pub mod trainer;
pub mod training_state;

pub use algorithm::CheckedRlConfig;
pub use config::{Algorithm, RlConfig};
pub use trainer::Trainer;
