//! π0 / π0.5 as a trainable family: the train scopes name π0's tensors, and LoRA adapts its Gemma linears.
//! Its model interface (the prefix KV cache as the conditioning, the action expert's velocity and features) is
//! `robofft_policy::pi0_flow`.

use crate::config::{RlConfig, TrainScope};
use crate::flow_policy::{FlowPolicy, PolicyArchitecture};
use anyhow::Result;
use candle_core::Device;
use robofft_model::{Params, Pi0, Pi0Config};

impl PolicyArchitecture for Pi0Config {
    fn action_horizon(&self) -> usize {
        self.action_horizon
    }
    fn build(&self, params: &Params, device: &Device) -> Result<Box<dyn FlowPolicy>> {
        Ok(Box::new(Pi0::new(self, params, device)?))
    }
    fn trains(&self, scope: TrainScope, name: &str) -> bool {
        scope.trains(name)
    }
    fn add_lora(&self, params: &mut Params, cfg: &RlConfig, seed: u64, device: &Device) -> Result<()> {
        let adapters = robofft_model::lora::init(&cfg.lora.target_weights(self)?, cfg.lora.rank, seed, device)?;
        params.add_lora(adapters, cfg.lora.alpha);
        Ok(())
    }
    fn check_memory(&self, cfg: &RlConfig) -> Result<(), String> {
        // The weights are resident already (0 bytes each here); what the run adds must fit what is left.
        crate::memory::check(cfg, self, 0.0, 1)
    }
}
