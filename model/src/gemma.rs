//! One Gemma decoder layer, written once and instantiated per expert; `shared_layer` runs a layer of both
//! experts with **one** attention over their concatenated tokens (π0's "mixture of experts" transformer).
//!
//! Per expert: pre-attention RMSNorm → Q/K/V (no biases) → RoPE → shared attention → o_proj residual →
//! pre-FFW RMSNorm → GeGLU MLP (tanh-GELU gate) residual.

use crate::attention::{cached_attention, joint_attention, LayerCache, Rope};
use crate::config::GemmaConfig;
use crate::kernels::SuffixMask;
use crate::layers::{gelu_tanh, GemmaRmsNorm, Linear};
use crate::params::ParamView;
use candle_core::{Module, Result, Tensor};

#[derive(Debug, Clone)]
pub struct GemmaLayer {
    input_layernorm: GemmaRmsNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    post_attention_layernorm: GemmaRmsNorm,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

/// Q (scaled by head_dim^-½), K and V of one expert's tokens, heads first: [B, heads, T, head_dim].
pub struct Qkv {
    pub q: Tensor,
    pub k: Tensor,
    pub v: Tensor,
}

impl GemmaLayer {
    pub fn new(cfg: &GemmaConfig, p: &ParamView) -> Result<Self> {
        let eps = cfg.rms_norm_eps;
        let (d, q, kv) = (cfg.width, cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim);
        let attn = p.pp("self_attn");
        let mlp = p.pp("mlp");
        Ok(Self {
            input_layernorm: p.rms_norm("input_layernorm", d, eps)?,
            q_proj: attn.linear("q_proj", d, q, false)?,
            k_proj: attn.linear("k_proj", d, kv, false)?,
            v_proj: attn.linear("v_proj", d, kv, false)?,
            o_proj: attn.linear("o_proj", q, d, false)?,
            post_attention_layernorm: p.rms_norm("post_attention_layernorm", d, eps)?,
            gate_proj: mlp.linear("gate_proj", d, cfg.mlp_dim, false)?,
            up_proj: mlp.linear("up_proj", d, cfg.mlp_dim, false)?,
            down_proj: mlp.linear("down_proj", cfg.mlp_dim, d, false)?,
            num_heads: cfg.num_heads,
            num_kv_heads: cfg.num_kv_heads,
            head_dim: cfg.head_dim,
        })
    }

    pub fn qkv(&self, x: &Tensor, rope: &Rope) -> Result<Qkv> {
        let (b, t, _) = x.dims3()?;
        let h = self.input_layernorm.forward(x)?;
        let split = |y: Tensor, heads: usize| y.reshape((b, t, heads, self.head_dim))?.transpose(1, 2);
        let q = split(self.q_proj.forward(&h)?, self.num_heads)?;
        let k = split(self.k_proj.forward(&h)?, self.num_kv_heads)?;
        let v = split(self.v_proj.forward(&h)?, self.num_kv_heads)?;
        let q = (rope.apply(&q)? * (self.head_dim as f64).powf(-0.5))?;
        let k = rope.apply(&k)?;
        Ok(Qkv { q, k, v })
    }

    /// Residual attention output, then the residual GeGLU MLP. `attn` is [B, T, heads·head_dim].
    pub fn finish(&self, x: &Tensor, attn: &Tensor) -> Result<Tensor> {
        let x = (x + self.o_proj.forward(attn)?)?;
        let h = self.post_attention_layernorm.forward(&x)?;
        let gated = (gelu_tanh(&self.gate_proj.forward(&h)?)? * self.up_proj.forward(&h)?)?;
        x + self.down_proj.forward(&gated)?
    }
}

/// A Gemma stack's layers plus its final norm.
#[derive(Debug, Clone)]
pub struct GemmaStack {
    pub layers: Vec<GemmaLayer>,
    pub norm: GemmaRmsNorm,
}

impl GemmaStack {
    /// `p`: the stack's scope (`…language_model` or `…gemma_expert.model`).
    pub fn new(cfg: &GemmaConfig, p: &ParamView) -> Result<Self> {
        let layers = (0..cfg.depth).map(|i| GemmaLayer::new(cfg, &p.pp("layers").pp(i))).collect::<Result<_>>()?;
        Ok(Self { layers, norm: p.rms_norm("norm", cfg.width, cfg.rms_norm_eps)? })
    }
}

/// One layer of both experts over their concatenated tokens (prefix first), full attention under `mask`.
/// xs[e] is [B, T_e, D_e]; rope covers T_0 + T_1 positions. Either expert may be absent.
pub fn shared_layer(layers: [Option<&GemmaLayer>; 2], xs: [Option<&Tensor>; 2], rope: &Rope, mask: &Tensor) -> Result<[Option<Tensor>; 2]> {
    let lens: Vec<usize> = xs.iter().map(|x| x.map_or(Ok(0), |x| x.dim(1)).unwrap_or(0)).collect();
    let mut qs = Vec::new();
    let mut ks = Vec::new();
    let mut vs = Vec::new();
    let mut offset = 0;
    for e in 0..2 {
        if let (Some(layer), Some(x)) = (layers[e], xs[e]) {
            let sub = Rope { cos: rope.cos.narrow(2, offset, lens[e])?, sin: rope.sin.narrow(2, offset, lens[e])? };
            let Qkv { q, k, v } = layer.qkv(x, &sub)?;
            qs.push(q);
            ks.push(k);
            vs.push(v);
        }
        offset += lens[e];
    }
    let cat = |ts: &[Tensor]| if ts.len() == 1 { Ok(ts[0].clone()) } else { Tensor::cat(ts, 2) };
    let o = joint_attention(&cat(&qs)?, &cat(&ks)?, &cat(&vs)?, mask)?;
    let mut out = [None, None];
    let mut start = 0;
    for e in 0..2 {
        if let (Some(layer), Some(x)) = (layers[e], xs[e]) {
            out[e] = Some(layer.finish(x, &o.narrow(1, start, lens[e])?)?);
            start += lens[e];
        }
    }
    Ok(out)
}

/// One layer of the prefix expert alone; also returns its post-RoPE K/V for the cache.
pub fn prefix_layer(layer: &GemmaLayer, x: &Tensor, rope: &Rope, mask: &Tensor) -> Result<(Tensor, LayerCache)> {
    let Qkv { q, k, v } = layer.qkv(x, rope)?;
    let o = joint_attention(&q, &k, &v, mask)?;
    Ok((layer.finish(x, &o)?, LayerCache { k, v }))
}

/// One layer of the action expert alone against the prefix cache (which it never appends to).
pub fn suffix_layer(layer: &GemmaLayer, x: &Tensor, rope: &Rope, cache: &LayerCache, mask: &SuffixMask) -> Result<Tensor> {
    let Qkv { q, k, v } = layer.qkv(x, rope)?;
    let o = cached_attention(&q, &k, &v, cache, mask)?;
    layer.finish(x, &o)
}
