//! The policy's side of the environment boundary: environment observations → π0 inputs (images resized
//! and scaled to [−1, 1], prompt tokens, normalised padded state), and model-space action chunks →
//! environment actions (unnormalised, cut to the environment's action width and executed steps).

use anyhow::{ensure, Result};
use candle_core::{Device, Tensor};
use robofft_env::EnvObservation;
use robofft_model::norm_stats::NormStats;
use robofft_model::preprocess::to_model_input;
use robofft_model::tokenizer::PromptTokenizer;
use robofft_model::{Observation, Pi0Config};
use std::collections::HashMap;
use std::sync::Mutex;

pub struct PolicyIo {
    pub cfg: Pi0Config,
    pub tokenizer: PromptTokenizer,
    pub norm: NormStats,
    prompt_cache: Mutex<HashMap<String, PromptTokens>>,
}

/// A prompt's token ids and the mask of its real tokens, at the model's prompt length.
type PromptTokens = (Vec<u32>, Vec<bool>);

impl PolicyIo {
    pub fn new(cfg: Pi0Config, tokenizer: PromptTokenizer, norm: NormStats) -> Self {
        Self { cfg, tokenizer, norm, prompt_cache: Mutex::new(HashMap::new()) }
    }

    fn tokens(&self, prompt: &str) -> Result<(Vec<u32>, Vec<bool>)> {
        let mut cache = self.prompt_cache.lock().expect("prompt cache");
        if let Some(t) = cache.get(prompt) {
            return Ok(t.clone());
        }
        let (ids, mask, _) = self.tokenizer.encode(prompt, self.cfg.max_token_len)?;
        cache.insert(prompt.to_string(), (ids.clone(), mask.clone()));
        Ok((ids, mask))
    }

    pub fn observation(&self, batch: &[&EnvObservation], device: &Device) -> Result<Observation> {
        let cfg = &self.cfg;
        let s = cfg.vision.image_size;
        let b = batch.len();
        let mut images = Vec::with_capacity(b * cfg.num_cameras * 3 * s * s);
        let mut image_masks = Vec::with_capacity(b);
        let mut tokens = Vec::with_capacity(b * cfg.max_token_len);
        let mut token_masks = Vec::with_capacity(b);
        let mut state = Vec::with_capacity(b * cfg.state_dim);
        for o in batch {
            ensure!(o.images.len() == cfg.num_cameras, "environment gives {} cameras, the model takes {}", o.images.len(), cfg.num_cameras);
            for img in &o.images {
                images.extend(to_model_input(img, s));
            }
            image_masks.push(o.image_masks.clone());
            let (ids, mask) = self.tokens(&o.prompt)?;
            tokens.extend(ids);
            token_masks.push(mask);
            state.extend(self.norm.state.normalize_padded(&o.state, cfg.state_dim)?);
        }
        Ok(Observation {
            images: Tensor::from_vec(images, (b, cfg.num_cameras, 3, s, s), device)?,
            image_masks,
            tokens: Tensor::from_vec(tokens, (b, cfg.max_token_len), device)?,
            token_masks,
            state: Tensor::from_vec(state, (b, cfg.state_dim), device)?,
        })
    }

    /// Model-space chunks [B, H, A] → per env, `steps` actions of width `env_dim`, unnormalised.
    pub fn env_actions(&self, chunks: &Tensor, steps: usize, env_dim: usize) -> Result<Vec<Vec<Vec<f32>>>> {
        let rows: Vec<Vec<Vec<f32>>> = chunks.to_vec3()?;
        Ok(rows.into_iter().map(|chunk| chunk.into_iter().take(steps).map(|a| self.norm.actions.unnormalize(&a)[..env_dim].to_vec()).collect()).collect())
    }

    /// Environment actions → model space (normalised, zero-padded), for behaviour cloning targets.
    pub fn model_action(&self, action: &[f32]) -> Result<Vec<f32>> {
        Ok(self.norm.actions.normalize_padded(action, self.cfg.action_dim)?)
    }
}
