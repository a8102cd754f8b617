//! Imports and helpers shared by the topic modules (glob-imported by each).
#![allow(dead_code)]

pub use candle_core::{DType, Device, Tensor, Var};
pub use rand::{Rng, SeedableRng};
pub use robofft_model::attention::{make_attn_mask, positions_from_pad};
pub use robofft_model::checkpoint::Checkpoint;
pub use robofft_model::config::Pi0Config;
pub use robofft_model::flow::{flow_matching_loss, gaussian, sample_actions, time_grid, Sampler};
pub use robofft_model::init::{init_checkpoint, random_weights};
pub use robofft_model::norm_stats::{delta_to_absolute, NormMode, NormStats, Stats};
pub use robofft_model::pi0::repeat_rows;
pub use robofft_model::preprocess::{resize_with_pad, to_model_input, RgbImage};
pub use robofft_model::tokenizer::{tiny_tokenizer_json, PromptTokenizer};
pub use robofft_model::weights::{self, expected_tensors, is_action_expert_param, Layout};
pub use robofft_model::{Error, Observation, Params, Pi0};
pub use std::collections::HashMap;

pub type R<T> = std::result::Result<T, Box<dyn std::error::Error>>;

pub fn dev() -> Device {
    Device::Cpu
}

pub fn tiny() -> Pi0Config {
    Pi0Config::tiny()
}

/// The tiny π0 and the tiny π0.5: every architecture test runs on both.
pub fn variants() -> [Pi0Config; 2] {
    [Pi0Config::tiny(), Pi0Config::tiny_pi05()]
}

/// Two observations with different prompt lengths; row 1 has its wrist camera masked too.
pub fn observation(cfg: &Pi0Config, rng: &mut impl Rng) -> R<Observation> {
    let b = 2;
    let s = cfg.vision.image_size;
    let images = gaussian(rng, &[b, cfg.num_cameras, 3, s, s], &dev())?.tanh()?;
    let ids: Vec<u32> = (0..b * cfg.max_token_len).map(|_| rng.random_range(3..cfg.vocab_size as u32)).collect();
    Ok(Observation {
        images,
        image_masks: vec![vec![true, true, false], vec![true, false, false]],
        tokens: Tensor::from_vec(ids, (b, cfg.max_token_len), &dev())?,
        token_masks: vec![(0..cfg.max_token_len).map(|i| i < 7).collect(), (0..cfg.max_token_len).map(|i| i < 11).collect()],
        state: gaussian(rng, &[b, cfg.state_dim], &dev())?,
    })
}

pub fn model(cfg: &Pi0Config, seed: u64) -> R<(Pi0, Params)> {
    let params = Params::new(random_weights(cfg, seed, &dev())?);
    Ok((Pi0::new(cfg, &params, &dev())?, params))
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> R<f32> {
    Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

// ---------------------------------------------------------------- masks and positions

/// The f32 bit patterns of a tensor (bit-exactness checks).
pub fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
}
