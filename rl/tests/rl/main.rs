//! RL core tests: the surrogate's identities and gradient, PPO clipping, GAE, the π_RL kernels against
//! closed forms, the optimiser, the critic loss, GRPO's group-relative advantages, the MLP flow and diffusion policies, the update's reuse of
//! the rollout's prefix, and the built-in task.
// Tests plant and read files freely (links, FIFOs, a user's files): the std calls robofft itself avoids.
#![allow(clippy::disallowed_methods)]

mod algorithms;
mod arena;
mod common;
mod diffusion_mlp;
mod flow_mlp;
mod grpo;
mod inputs;
mod loaded_policy;
mod mlp;
mod pi_rl;
mod ppo;
mod prefix_reuse;
mod reward_scale;
mod surrogate;
