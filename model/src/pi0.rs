//! π0 and π0.5: images + prompt (prefix, PaliGemma) and the noisy action chunk (suffix, action expert), one
//! shared attention per layer under big_vision's block mask, flow-matching velocity out.
//!
//! Conventions (openpi `models/pi0.py`): t = 1 is noise and t = 0 is data; `x_t = t·ε + (1−t)·a`, target
//! `u = ε − a`. Image tokens are unscaled, text embeddings are multiplied by √width. Positions are
//! `cumsum(pad) − 1`. The two variants differ only in how state and flow time enter the suffix:
//! - π0: suffix = [state token (ar=1), action tokens (ar=1 for the first, then 0)], each action token mixing
//!   `action_in_proj(x_t)` with the time embedding through a swish MLP;
//! - π0.5: suffix = action tokens alone, `action_in_proj(x_t)`; the time embedding goes through its own swish
//!   MLP to `cond`, which drives adaRMSNorm (scale, shift, residual gate) in every action-expert norm. The
//!   state, when the model sees it at all, is in the prompt as text (`discrete_state_input`).
//!
//! Two ways to get a velocity, which agree to float precision because the prefix never attends to the suffix:
//! - [`Pi0::velocity_joint`]: one forward over prefix + suffix (openpi's `compute_loss`);
//! - [`Pi0::prefix_cache`] once, then [`Pi0::velocity`] per denoising step or per Monte-Carlo copy, with
//!   any number N of suffix rows per cached prefix row (the RL surrogate's main cost saver).

use crate::attention::{additive_mask, make_attn_mask, positions_from_pad, LayerCache, Rope};
use crate::config::Pi0Config;
use crate::error::{Error, Result};
use crate::gemma::{prefix_layer, shared_layer, suffix_layer, GemmaStack};
use crate::kernels::SuffixMask;
use crate::layers::Linear;
use crate::params::Params;
use crate::siglip::VisionTower;
use crate::weights::{EMBED, EXPERT, LM, PROJECTOR, VT};
use candle_core::{DType, Device, Module, Tensor, D};

/// A batch of pre-processed observations.
#[derive(Debug, Clone)]
pub struct Observation {
    /// [B, cameras, 3, H, W], f32 in [−1, 1].
    pub images: Tensor,
    /// [B][cameras]: whether the camera image is real (π0 on LIBERO masks the right wrist).
    pub image_masks: Vec<Vec<bool>>,
    /// [B, L] u32 token ids, right-padded.
    pub tokens: Tensor,
    /// [B][L]: real tokens.
    pub token_masks: Vec<Vec<bool>>,
    /// [B, state_dim], normalised and zero-padded.
    pub state: Tensor,
}

impl Observation {
    pub fn batch(&self) -> usize {
        self.image_masks.len()
    }

    /// Checks every shape against the architecture; the message names the field and both shapes.
    pub fn validate(&self, cfg: &Pi0Config) -> Result<()> {
        let b = self.image_masks.len();
        let s = cfg.vision.image_size;
        let want = |name: &str, t: &Tensor, dims: &[usize]| -> Result<()> {
            if t.dims() != dims {
                return Err(Error::Input(format!("`{name}` has shape {:?}, expected {dims:?}", t.dims())));
            }
            Ok(())
        };
        want("images", &self.images, &[b, cfg.num_cameras, 3, s, s])?;
        want("tokens", &self.tokens, &[b, cfg.max_token_len])?;
        want("state", &self.state, &[b, cfg.state_dim])?;
        if b == 0 {
            return Err(Error::Input("empty batch".into()));
        }
        if self.image_masks.iter().any(|m| m.len() != cfg.num_cameras) {
            return Err(Error::Input(format!("`image_masks` rows must have {} entries", cfg.num_cameras)));
        }
        if self.token_masks.len() != b || self.token_masks.iter().any(|m| m.len() != cfg.max_token_len) {
            return Err(Error::Input(format!("`token_masks` must be [{b}, {}]", cfg.max_token_len)));
        }
        Ok(())
    }

    /// Rows `start .. start + len` of the batch.
    pub fn rows(&self, start: usize, len: usize) -> Result<Self> {
        Ok(Self {
            images: self.images.narrow(0, start, len)?,
            image_masks: self.image_masks[start..start + len].to_vec(),
            tokens: self.tokens.narrow(0, start, len)?,
            token_masks: self.token_masks[start..start + len].to_vec(),
            state: self.state.narrow(0, start, len)?,
        })
    }

    /// Every row repeated `n` times (row r of the result is row r / n of self).
    pub fn repeat_rows(&self, n: usize) -> Result<Self> {
        let rep_t = |t: &Tensor| -> Result<Tensor> { Ok(repeat_rows(t, n)?) };
        let rep_v = |v: &Vec<Vec<bool>>| v.iter().flat_map(|r| std::iter::repeat_n(r.clone(), n)).collect();
        Ok(Self {
            images: rep_t(&self.images)?,
            image_masks: rep_v(&self.image_masks),
            tokens: rep_t(&self.tokens)?,
            token_masks: rep_v(&self.token_masks),
            state: rep_t(&self.state)?,
        })
    }
}

/// Row r of the result is row r / n of `t` (first axis).
pub fn repeat_rows(t: &Tensor, n: usize) -> candle_core::Result<Tensor> {
    if n == 1 {
        return Ok(t.clone());
    }
    let dims = t.dims();
    let mut expanded = vec![dims[0], n];
    expanded.extend_from_slice(&dims[1..]);
    let mut out = dims.to_vec();
    out[0] *= n;
    t.unsqueeze(1)?.broadcast_as(expanded)?.contiguous()?.reshape(out)
}

/// Embedded prefix or suffix tokens with their padding and autoregressive-block flags.
pub struct Embedded {
    pub embs: Tensor,
    pub pad: Vec<Vec<bool>>,
    pub ar: Vec<bool>,
    /// π0.5's suffix: the adaRMSNorm condition [B, expert width] (one row per suffix row).
    pub cond: Option<Tensor>,
}

/// How state and flow time enter the action expert: the one place π0 and π0.5 differ.
enum SuffixConditioning {
    /// π0: a state token, and time mixed into every action token.
    StateTokenAndTimeMix { state_proj: Linear, action_time_mlp_in: Linear, action_time_mlp_out: Linear },
    /// π0.5: time through adaRMSNorm (`cond`), no state token.
    AdaRms { time_mlp_in: Linear, time_mlp_out: Linear },
}

/// Post-RoPE K/V of every prefix layer, plus the prefix padding they were computed under.
#[derive(Debug, Clone)]
pub struct PrefixCache {
    pub layers: Vec<LayerCache>,
    pub pad: Vec<Vec<bool>>,
}

impl PrefixCache {
    pub fn batch(&self) -> usize {
        self.pad.len()
    }
    pub fn len(&self) -> usize {
        self.pad.first().map_or(0, |p| p.len())
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The same cache with its tensors cut from the graph (frozen prefix).
    pub fn detach(&self) -> Self {
        Self { layers: self.layers.iter().map(|c| LayerCache { k: c.k.detach(), v: c.v.detach() }).collect(), pad: self.pad.clone() }
    }
}

/// What the action expert produced for a batch of suffixes.
pub struct SuffixOutput {
    /// [B_s, horizon, action_dim] flow velocity.
    pub velocity: Tensor,
    /// [B_s, horizon, expert width]: final-normed action-token states (input of a value head).
    pub action_hidden: Tensor,
}

pub struct Pi0 {
    pub cfg: Pi0Config,
    vision: VisionTower,
    embed_tokens: Tensor,
    paligemma: GemmaStack,
    expert: GemmaStack,
    conditioning: SuffixConditioning,
    action_in_proj: Linear,
    action_out_proj: Linear,
    device: Device,
}

/// Sinusoidal embedding of flow time: `[sin(2π t / p), cos(2π t / p)]`, periods geometric from
/// `min_period` to `max_period` (openpi `posemb_sincos`, computed in f64 as openpi's PyTorch port does).
pub fn posemb_sincos(t: &[f32], dim: usize, min_period: f64, max_period: f64, device: &Device) -> candle_core::Result<Tensor> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(t.len() * dim);
    for &ti in t {
        let mut cos = Vec::with_capacity(half);
        for i in 0..half {
            let frac = if half > 1 { i as f64 / (half - 1) as f64 } else { 0.0 };
            let period = min_period * (max_period / min_period).powf(frac);
            let arg = ti as f64 * 2.0 * std::f64::consts::PI / period;
            out.push(arg.sin() as f32);
            cos.push(arg.cos() as f32);
        }
        out.extend(cos);
    }
    Tensor::from_vec(out, (t.len(), dim), device)
}

impl Pi0 {
    pub fn new(cfg: &Pi0Config, p: &Params, device: &Device) -> Result<Self> {
        cfg.validate().map_err(|msg| Error::Input(format!("architecture: {msg}")))?;
        let root = p.root();
        let (d0, d1) = (cfg.paligemma.width, cfg.action_expert.width);
        let conditioning = if cfg.pi05 {
            SuffixConditioning::AdaRms { time_mlp_in: root.linear("time_mlp_in", d1, d1, true)?, time_mlp_out: root.linear("time_mlp_out", d1, d1, true)? }
        } else {
            SuffixConditioning::StateTokenAndTimeMix {
                state_proj: root.linear("state_proj", cfg.state_dim, d1, true)?,
                action_time_mlp_in: root.linear("action_time_mlp_in", 2 * d1, d1, true)?,
                action_time_mlp_out: root.linear("action_time_mlp_out", d1, d1, true)?,
            }
        };
        Ok(Self {
            cfg: cfg.clone(),
            vision: VisionTower::new(&cfg.vision, &root.pp(VT), &root.pp(PROJECTOR), d0)?,
            embed_tokens: root.get(EMBED, &[cfg.vocab_size, d0])?,
            paligemma: GemmaStack::new(&cfg.paligemma, &root.pp(LM), None)?,
            expert: GemmaStack::new(&cfg.action_expert, &root.pp(EXPERT), cfg.pi05.then_some(d1))?,
            conditioning,
            action_in_proj: root.linear("action_in_proj", cfg.action_dim, d1, true)?,
            action_out_proj: root.linear("action_out_proj", d1, cfg.action_dim, true)?,
            device: device.clone(),
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Image tokens of every camera that is real in at least one row, then the scaled prompt embedding.
    /// A camera masked in every row is dropped: nothing attends to it and positions come from cumsum, so
    /// the result is the same as keeping it.
    pub fn embed_prefix(&self, obs: &Observation) -> Result<Embedded> {
        obs.validate(&self.cfg)?;
        let b = obs.batch();
        let per_image = self.cfg.tokens_per_image();
        let kept: Vec<usize> = (0..self.cfg.num_cameras).filter(|&c| obs.image_masks.iter().any(|m| m[c])).collect();
        let mut parts = Vec::new();
        let mut pad: Vec<Vec<bool>> = vec![Vec::with_capacity(self.cfg.prefix_len()); b];
        if !kept.is_empty() {
            let imgs: Vec<Tensor> = kept.iter().map(|&c| obs.images.narrow(1, c, 1)).collect::<candle_core::Result<_>>()?;
            let imgs = Tensor::cat(&imgs, 1)?; // [B, kept, 3, H, W]
            let (_, k, c, h, w) = imgs.dims5()?;
            let tokens = self.vision.forward(&imgs.reshape((b * k, c, h, w))?)?;
            parts.push(tokens.reshape((b, k * per_image, self.cfg.paligemma.width))?);
            for (row, masks) in pad.iter_mut().zip(&obs.image_masks) {
                for &cam in &kept {
                    row.extend(std::iter::repeat_n(masks[cam], per_image));
                }
            }
        }
        let l = self.cfg.max_token_len;
        let ids = obs.tokens.flatten_all()?;
        // Rows of a (possibly bf16-stored) embedding, widened to f32.
        let text = self.embed_tokens.index_select(&ids, 0)?.to_dtype(DType::F32)?.reshape((b, l, self.cfg.paligemma.width))?;
        parts.push((text * (self.cfg.paligemma.width as f64).sqrt())?);
        for (row, masks) in pad.iter_mut().zip(&obs.token_masks) {
            row.extend_from_slice(masks);
        }
        let embs = Tensor::cat(&parts, 1)?;
        let ar = vec![false; embs.dim(1)?];
        Ok(Embedded { embs, pad, ar, cond: None })
    }

    /// The suffix for noisy chunks x_t [B, horizon, action_dim] at times t [B]; state [B, state_dim] (read by
    /// π0 only). π0: state token + action tokens mixed with the time embedding (`[action_emb, time_emb]` →
    /// swish MLP). π0.5: the action embeddings alone, and `cond = swish(MLP(time_emb))` for adaRMSNorm.
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Embedded> {
        let (b, h, _) = x_t.dims3()?;
        let d = self.cfg.action_expert.width;
        let action_emb = self.action_in_proj.forward(x_t)?;
        let time_emb = posemb_sincos(t, d, 4e-3, 4.0, &self.device)?;
        // The first action token opens a block the prefix (and π0's state token) cannot see.
        let mut ar = vec![true];
        ar.extend(std::iter::repeat_n(false, h - 1));
        match &self.conditioning {
            SuffixConditioning::StateTokenAndTimeMix { state_proj, action_time_mlp_in, action_time_mlp_out } => {
                let state_tok = state_proj.forward(state)?.unsqueeze(1)?;
                let time_emb = time_emb.unsqueeze(1)?.broadcast_as((b, h, d))?.contiguous()?;
                let mixed = Tensor::cat(&[action_emb, time_emb], D::Minus1)?;
                let action_tok = action_time_mlp_out.forward(&candle_nn::ops::silu(&action_time_mlp_in.forward(&mixed)?)?)?;
                ar.insert(0, true);
                Ok(Embedded { embs: Tensor::cat(&[state_tok, action_tok], 1)?, pad: vec![vec![true; 1 + h]; b], ar, cond: None })
            }
            SuffixConditioning::AdaRms { time_mlp_in, time_mlp_out } => {
                let cond = candle_nn::ops::silu(&time_mlp_out.forward(&candle_nn::ops::silu(&time_mlp_in.forward(&time_emb)?)?)?)?;
                Ok(Embedded { embs: action_emb, pad: vec![vec![true; h]; b], ar, cond: Some(cond) })
            }
        }
    }

    fn rope(&self, positions: &[Vec<i64>]) -> candle_core::Result<Rope> {
        Rope::new(positions, self.cfg.paligemma.head_dim, self.cfg.rope_theta, &self.device)
    }

    /// Runs the prefix expert over images + prompt once and keeps every layer's K/V.
    /// The last layer's attention output and MLP are skipped: only its K/V are ever read.
    pub fn prefix_cache(&self, obs: &Observation) -> Result<PrefixCache> {
        let prefix = self.embed_prefix(obs)?;
        let mask = additive_mask(&make_attn_mask(&prefix.pad, &prefix.ar), &self.device)?;
        let positions: Vec<Vec<i64>> = prefix.pad.iter().map(|p| positions_from_pad(p, 0)).collect();
        let rope = self.rope(&positions)?;
        let mut x = prefix.embs;
        let mut layers = Vec::with_capacity(self.paligemma.layers.len());
        let depth = self.paligemma.layers.len();
        for (i, layer) in self.paligemma.layers.iter().enumerate() {
            if i + 1 == depth {
                let qkv = layer.qkv(&x, &rope, None)?;
                layers.push(LayerCache { k: qkv.k, v: qkv.v });
            } else {
                let (next, cache) = prefix_layer(layer, &x, &rope, &mask)?;
                layers.push(cache);
                x = next;
            }
        }
        Ok(PrefixCache { layers, pad: prefix.pad })
    }

    /// The suffix mask and positions for `n` suffix rows per cached prefix row: every suffix token sees the
    /// valid prefix tokens of its own prefix row and the suffix tokens the block rule allows.
    fn suffix_geometry(&self, cache: &PrefixCache, n: usize, suffix: &Embedded) -> Result<(SuffixMask, Rope)> {
        let inner = make_attn_mask(&suffix.pad[..1], &suffix.ar).remove(0);
        let positions: Vec<Vec<i64>> = cache.pad.iter().map(|ppad| positions_from_pad(&suffix.pad[0], ppad.iter().filter(|&&v| v).count() as i64)).collect();
        let rope = self.rope(&positions)?.repeat_rows(n)?;
        Ok((SuffixMask::new(&cache.pad, &inner), rope))
    }

    /// Velocity for `B_s = B_p · n` suffixes against a prefix cache of batch B_p: suffix row r belongs to
    /// prefix row r / n. state [B_p, state_dim], x_t [B_s, horizon, action_dim], t [B_s].
    pub fn velocity(&self, cache: &PrefixCache, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<SuffixOutput> {
        let bp = cache.batch();
        let bs = x_t.dim(0)?;
        if bs % bp != 0 || t.len() != bs {
            return Err(Error::Input(format!("suffix batch {bs} (t: {}) must be a multiple of the prefix batch {bp}", t.len())));
        }
        let n = bs / bp;
        let state = if self.cfg.pi05 { state.clone() } else { repeat_rows(state, n)? };
        let suffix = self.embed_suffix(&state, x_t, t)?;
        let (mask, rope) = self.suffix_geometry(cache, n, &suffix)?;
        let mut x = suffix.embs;
        for (layer, lc) in self.expert.layers.iter().zip(&cache.layers) {
            x = suffix_layer(layer, &x, suffix.cond.as_ref(), &rope, lc, &mask)?;
        }
        self.action_head(&x, suffix.cond.as_ref())
    }

    fn action_head(&self, suffix_out: &Tensor, cond: Option<&Tensor>) -> Result<SuffixOutput> {
        let h = self.cfg.action_horizon;
        let (out, _) = self.expert.norm.forward(suffix_out, cond)?;
        let action_hidden = out.narrow(1, out.dim(1)? - h, h)?;
        let velocity = self.action_out_proj.forward(&action_hidden)?;
        Ok(SuffixOutput { velocity, action_hidden })
    }

    /// One joint forward over prefix + suffix (no cache): the reference the cached path must equal.
    pub fn velocity_joint(&self, obs: &Observation, x_t: &Tensor, t: &[f32]) -> Result<SuffixOutput> {
        let prefix = self.embed_prefix(obs)?;
        let suffix = self.embed_suffix(&obs.state, x_t, t)?;
        let pad: Vec<Vec<bool>> = prefix.pad.iter().zip(&suffix.pad).map(|(a, b)| a.iter().chain(b).copied().collect()).collect();
        let ar: Vec<bool> = prefix.ar.iter().chain(&suffix.ar).copied().collect();
        let mask = additive_mask(&make_attn_mask(&pad, &ar), &self.device)?;
        let positions: Vec<Vec<i64>> = pad.iter().map(|p| positions_from_pad(p, 0)).collect();
        let rope = self.rope(&positions)?;
        let (mut x0, mut x1) = (prefix.embs, suffix.embs);
        for (l0, l1) in self.paligemma.layers.iter().zip(&self.expert.layers) {
            let [y0, y1] = shared_layer([Some(l0), Some(l1)], [Some(&x0), Some(&x1)], [None, suffix.cond.as_ref()], &rope, &mask)?;
            x0 = y0.expect("prefix output");
            x1 = y1.expect("suffix output");
        }
        self.action_head(&x1, suffix.cond.as_ref())
    }
}
