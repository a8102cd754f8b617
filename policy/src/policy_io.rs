//! The policy's side of the environment boundary: environment observations → model inputs, and model-space
//! action chunks → environment actions (unnormalised, cut to the environment's action width and executed
//! steps). π0 / π0.5 read images resized and scaled to [−1, 1], prompt tokens (with π0.5's discrete state in
//! them when the model takes it) and the normalised padded state; a state-input policy (the MLP flow policy)
//! reads the normalised padded state only. `ModelReads` is the one place that tells the two apart.

use anyhow::{ensure, Result};
use candle_core::{DType, Device, Tensor};
use robofft_env::EnvObservation;
use robofft_model::norm_stats::{delta_to_absolute, NormMode, NormStats};
use robofft_model::preprocess::to_model_input;
use robofft_model::tokenizer::PromptTokenizer;
use robofft_model::{Observation, Pi0Config};
use std::collections::HashMap;
use std::sync::Mutex;

pub struct PolicyIo {
    /// What the model reads of an observation.
    pub reads: ModelReads,
    pub norm: NormStats,
    /// z-score for π0 (openpi's default) and state-input policies, quantile for π0.5.
    pub norm_mode: NormMode,
    /// Action dims the model makes relative to the state (openpi's `extra_delta_transform`); empty = none.
    pub delta_action_mask: Vec<bool>,
}

/// What a model reads of an observation.
pub enum ModelReads {
    /// π0 / π0.5: the camera images, the tokenised prompt and the state.
    Pi0(Box<Pi0Reads>),
    /// A state-input policy: the state only, normalised and zero-padded to `state_dim`; its observation batch
    /// has no camera and no token (zero-width image and token tensors). Actions are `action_dim` wide.
    State { state_dim: usize, action_dim: usize },
}

/// π0's inputs: its architecture (image side, cameras, prompt length) and prompt tokenizer.
pub struct Pi0Reads {
    pub cfg: Pi0Config,
    pub tokenizer: PromptTokenizer,
    prompt_cache: Mutex<HashMap<String, PromptTokens>>,
}

/// A prompt's token ids and the mask of its real tokens, at the model's prompt length.
type PromptTokens = (Vec<u32>, Vec<bool>);

impl Pi0Reads {
    /// The prompt's tokens; π0.5 with `discrete_state_input` writes the normalised (unpadded) state into it,
    /// so those prompts are not cached.
    fn tokens(&self, prompt: &str, normalized_state: &[f32]) -> Result<(Vec<u32>, Vec<bool>)> {
        if self.cfg.discrete_state_input {
            let (ids, mask, _) = self.tokenizer.encode_with_state(prompt, normalized_state, self.cfg.max_token_len)?;
            self.check_ids(prompt, &ids)?;
            return Ok((ids, mask));
        }
        let mut cache = self.prompt_cache.lock().expect("prompt cache");
        if let Some(t) = cache.get(prompt) {
            return Ok(t.clone());
        }
        let (ids, mask, _) = self.tokenizer.encode(prompt, self.cfg.max_token_len)?;
        self.check_ids(prompt, &ids)?;
        cache.insert(prompt.to_string(), (ids.clone(), mask.clone()));
        Ok((ids, mask))
    }

    /// An id beyond the model's vocabulary would fail deep in the embedding lookup ("index-select invalid
    /// index"); here it names the tokenizer file and `vocab_size`: the tokenizer is another model's.
    fn check_ids(&self, prompt: &str, ids: &[u32]) -> Result<()> {
        let vocab = self.cfg.vocab_size;
        if let Some(&id) = ids.iter().find(|&&id| id as usize >= vocab) {
            anyhow::bail!(
                "tokenizer {} gives id {id} (`{}`) for the prompt `{prompt}`, beyond the model's vocabulary (vocab_size = {vocab}; the tokenizer has {} pieces): \
                 it is not this model's tokenizer (set policy.tokenizer / --tokenizer to the model's own)",
                self.tokenizer.path().display(),
                self.tokenizer.piece(id).unwrap_or_default(),
                self.tokenizer.vocab_size()
            );
        }
        Ok(())
    }

    fn observation(&self, norm: &NormStats, norm_mode: NormMode, batch: &[&EnvObservation], device: &Device) -> Result<Observation> {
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
            let mut normalized = norm.state.normalize_padded(&o.state, cfg.state_dim, norm_mode)?;
            let (ids, mask) = self.tokens(&o.prompt, &normalized[..o.state.len()])?;
            tokens.extend(ids);
            token_masks.push(mask);
            state.append(&mut normalized);
        }
        Ok(Observation {
            images: Tensor::from_vec(images, (b, cfg.num_cameras, 3, s, s), device)?,
            image_masks,
            tokens: Tensor::from_vec(tokens, (b, cfg.max_token_len), device)?,
            token_masks,
            state: Tensor::from_vec(state, (b, cfg.state_dim), device)?,
        })
    }
}

impl PolicyIo {
    /// π0 / π0.5's I/O: images, prompt tokens and state.
    pub fn new(cfg: Pi0Config, tokenizer: PromptTokenizer, norm: NormStats) -> Self {
        let norm_mode = NormMode::default_for(&cfg);
        Self {
            reads: ModelReads::Pi0(Box::new(Pi0Reads { cfg, tokenizer, prompt_cache: Mutex::new(HashMap::new()) })),
            norm,
            norm_mode,
            delta_action_mask: vec![],
        }
    }

    /// A state-input policy's I/O: the state z-scored with `norm` and padded to `state_dim`, actions
    /// `action_dim` wide (absolute).
    pub fn state_only(state_dim: usize, action_dim: usize, norm: NormStats) -> Self {
        Self { reads: ModelReads::State { state_dim, action_dim }, norm, norm_mode: NormMode::Zscore, delta_action_mask: vec![] }
    }

    /// π0's inputs; `None` for a state-input policy.
    pub fn pi0(&self) -> Option<&Pi0Reads> {
        match &self.reads {
            ModelReads::Pi0(p) => Some(p),
            ModelReads::State { .. } => None,
        }
    }

    /// The model's (padded) action width.
    pub fn action_dim(&self) -> usize {
        match &self.reads {
            ModelReads::Pi0(p) => p.cfg.action_dim,
            ModelReads::State { action_dim, .. } => *action_dim,
        }
    }

    pub fn observation(&self, batch: &[&EnvObservation], device: &Device) -> Result<Observation> {
        let state_dim = match &self.reads {
            ModelReads::Pi0(p) => return p.observation(&self.norm, self.norm_mode, batch, device),
            ModelReads::State { state_dim, .. } => *state_dim,
        };
        let b = batch.len();
        let mut state = Vec::with_capacity(b * state_dim);
        for o in batch {
            ensure!(
                o.images.is_empty(),
                "the environment gives {} camera images, but this policy reads only the state (use the arena's state-only variant, env.observation = \"state\")",
                o.images.len()
            );
            state.extend(self.norm.state.normalize_padded(&o.state, state_dim, self.norm_mode)?);
        }
        Ok(Observation {
            images: Tensor::zeros((b, 0, 3, 0, 0), DType::F32, device)?,
            image_masks: vec![vec![]; b],
            tokens: Tensor::zeros((b, 0), DType::U32, device)?,
            token_masks: vec![vec![]; b],
            state: Tensor::from_vec(state, (b, state_dim), device)?,
        })
    }

    /// Model-space chunks [B, H, A] → per env, `steps` actions of width `env_dim` as openpi's output
    /// transforms make them: unnormalised, the delta dims made absolute with the env's raw state at the policy
    /// call (`AbsoluteActions`), cut to the env's width. `states[b]` is env b's raw state.
    pub fn env_actions(&self, chunks: &Tensor, states: &[&[f32]], steps: usize, env_dim: usize) -> Result<Vec<Vec<Vec<f32>>>> {
        self.env_actions_from_rows(robofft_model::host::to_vec3(chunks)?, states, steps, env_dim)
    }

    /// [`PolicyIo::env_actions`] of chunks already on the host ([B][H][A]).
    pub fn env_actions_from_rows(&self, rows: Vec<Vec<Vec<f32>>>, states: &[&[f32]], steps: usize, env_dim: usize) -> Result<Vec<Vec<Vec<f32>>>> {
        ensure!(rows.len() == states.len(), "{} chunks for {} states", rows.len(), states.len());
        rows.into_iter()
            .zip(states)
            .map(|(chunk, state)| {
                chunk
                    .into_iter()
                    .take(steps)
                    .map(|a| {
                        let mut a = self.norm.actions.unnormalize(&a, self.norm_mode)?;
                        delta_to_absolute(&mut a, usize::MAX, state, &self.delta_action_mask);
                        ensure!(env_dim <= a.len(), "the environment takes {env_dim}-D actions, the model makes {}", a.len());
                        a.truncate(env_dim);
                        Ok(a)
                    })
                    .collect()
            })
            .collect()
    }

    /// An environment action at raw state `state` → model space (`DeltaActions` on the delta dims, then
    /// normalised and zero-padded), for behaviour-cloning targets.
    pub fn model_action(&self, action: &[f32], state: &[f32]) -> Result<Vec<f32>> {
        let mut a = action.to_vec();
        for (i, &m) in self.delta_action_mask.iter().enumerate() {
            if m && i < a.len() && i < state.len() {
                a[i] -= state[i];
            }
        }
        Ok(self.norm.actions.normalize_padded(&a, self.action_dim(), self.norm_mode)?)
    }
}
