//! How a policy family is built and trained, beside the model interface it implements
//! (`robofft_policy::flow_policy`: `FlowPolicy`, `Conditioning`, `Velocity`, re-exported here).
//! `PolicyArchitecture` builds θ, θ_old and θ_ref from `Params` and says which tensors each train scope trains.
//! π0 / π0.5 implement it in `policies/pi0.rs`, the MLP flow policy in `policies/mlp.rs`, the Robomimic state
//! bundles (flow and diffusion MLP) in `policies/diffusion_mlp.rs`.

use crate::config::{RlConfig, TrainScope};
use anyhow::Result;
use candle_core::Device;
use robofft_model::Params;
pub use robofft_policy::flow_policy::{euler_sample, flow_matching_error_via_velocity, Conditioning, DenoisingChain, FlowPolicy, PolicyFamily, Velocity};

/// A policy family's architecture: what the trainer and behaviour cloning need before a model exists.
pub trait PolicyArchitecture {
    /// H: steps per action chunk.
    fn action_horizon(&self) -> usize;
    /// Builds the policy with `params` (θ with its `Var`s, θ_old, θ_ref).
    fn build(&self, params: &Params, device: &Device) -> Result<Box<dyn FlowPolicy>>;
    /// The trainable parameter group of `scope`: whether it trains tensor `name`.
    fn trains(&self, scope: TrainScope, name: &str) -> bool;
    /// Adds the LoRA adapters of `cfg.lora` to `params` (B = 0, so θ starts at θ_ref); draws from `seed` alone.
    fn add_lora(&self, params: &mut Params, cfg: &RlConfig, seed: u64, device: &Device) -> Result<()>;
    /// What finetuning adds to the pretrained `params` before θ, θ_old and θ_ref are built from them (the
    /// diffusion policy: the frozen copy of its network that runs the early denoising steps); nothing by default.
    fn prepare_finetuning(&self, _params: &mut Params) -> Result<()> {
        Ok(())
    }
    /// Whether what the run adds fits in memory; the message says what to lower.
    fn check_memory(&self, _cfg: &RlConfig) -> Result<(), String> {
        Ok(())
    }
}
