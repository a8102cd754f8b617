//! Imports and helpers shared by the topic modules (glob-imported by each).
#![allow(dead_code)]

pub use candle_core::{DType, Device, Tensor, Var};
pub use rand::SeedableRng;
pub use robofft_env::arena::{Arena, ArenaConfig, ArenaEpisode, Demonstrator};
pub use robofft_env::VecEnv;
pub use robofft_model::flow::gaussian;
pub use robofft_model::init::random_weights;
pub use robofft_model::weights::is_action_expert_param;
pub use robofft_model::{Observation, Params, Pi0, Pi0Config};
pub use robofft_rl::config::{KlEstimator, TimeSampling};
pub use robofft_rl::critic::value_loss;
pub use robofft_rl::flow_policy::{Conditioning, FlowPolicy};
pub use robofft_rl::gae::{chunk_advantage, ChunkStep};
pub use robofft_rl::optim::{scheduled_lr, AdamW, AdamWConfig, GradAccumulator};
pub use robofft_rl::pi_rl::*;
pub use robofft_rl::ppo::{clipped_objective, is_clipped, ClipConfig};
pub use robofft_rl::rollout::executed_mask;
pub use robofft_rl::surrogate::*;

pub type R<T> = std::result::Result<T, Box<dyn std::error::Error>>;

pub fn dev() -> Device {
    Device::Cpu
}

pub fn obs(cfg: &Pi0Config, b: usize, seed: u64) -> R<Observation> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let s = cfg.vision.image_size;
    Ok(Observation {
        images: gaussian(&mut rng, &[b, cfg.num_cameras, 3, s, s], &dev())?.tanh()?,
        image_masks: vec![vec![true, false, false]; b],
        tokens: Tensor::from_vec((0..b * cfg.max_token_len).map(|i| (i * 7 % 1000) as u32).collect::<Vec<_>>(), (b, cfg.max_token_len), &dev())?,
        token_masks: vec![(0..cfg.max_token_len).map(|i| i < 6).collect(); b],
        state: gaussian(&mut rng, &[b, cfg.state_dim], &dev())?,
    })
}

pub fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}
