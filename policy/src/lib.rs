//! A policy's one home. `resolve` turns a spec (a checkpoint directory, a Hugging Face hub id, `builtin:*`)
//! into a `LoadedPolicy` through one call, [`load`] (device, precision: [`LoadOptions`]); `loaded_policy` is the bundle (weights, architecture, tokenizer, norm stats) and how
//! it is written back; `bundle` is the same read without its weights (`info`, `tokenize`), and `convert` rewrites it whole,
//! streamed (`convert`, `export`); `conventions` is
//! which I/O conventions a checkpoint follows (`robofft_io.json`, openpi's LIBERO ones); `policy_io` applies
//! them (environment observation → model inputs, model chunk → environment actions); `flow_policy` is the model interface
//! every sampler and trainer calls (π0 / π0.5 in `pi0_flow`); `actor` drives a
//! policy through the environment layer's evaluation loop (ODE sampling). Every command that loads a policy
//! goes through here; training is elsewhere (`robofft_rl`).

pub mod actor;
pub mod bundle;
pub mod conventions;
pub mod convert;
pub mod flow_policy;
pub mod loaded_policy;
pub mod pi0_flow;
pub mod policy_io;
pub mod resolve;
pub mod scratch;

pub use bundle::Bundle;
pub use loaded_policy::LoadedPolicy;
pub use policy_io::PolicyIo;
pub use resolve::{load, LoadOptions};
