//! One Gemma decoder layer, written once and instantiated per expert; `shared_layer` runs a layer of both
//! experts with **one** attention over their concatenated tokens (π0's "mixture of experts" transformer).
//!
//! Per expert: pre-attention RMSNorm → Q/K/V (no biases) → RoPE → shared attention → o_proj residual →
//! pre-FFW RMSNorm → GeGLU MLP (tanh-GELU gate) residual.
//!
//! π0.5's action expert makes every norm adaptive (scale/shift/gate from the flow-time condition `cond`) and
//! each residual gated, `x + gate·y`; its prefix expert is plain Gemma.

use crate::attention::{cached_attention, joint_attention, LayerCache, Rope};
use crate::config::GemmaConfig;
use crate::kernels::SuffixMask;
use crate::layers::{gelu_tanh, AdaRmsNorm, GemmaRmsNorm, Linear};
use crate::params::ParamView;
use candle_core::{Module, Result, Tensor};

/// A decoder norm: Gemma's RMSNorm, or π0.5's adaRMSNorm (which also returns its residual gate).
#[derive(Debug, Clone)]
pub enum DecoderNorm {
    Plain(GemmaRmsNorm),
    Adaptive(AdaRmsNorm),
}

impl DecoderNorm {
    /// `cond_dim`: Some for π0.5's action expert (weights `<name>.dense.{weight,bias}`), None for `<name>.weight`.
    fn new(p: &ParamView, name: &str, width: usize, eps: f64, cond_dim: Option<usize>) -> Result<Self> {
        Ok(match cond_dim {
            None => Self::Plain(p.rms_norm(name, width, eps)?),
            Some(c) => Self::Adaptive(AdaRmsNorm { dense: p.pp(name).linear("dense", c, 3 * width, true)?, eps }),
        })
    }

    /// (normed, residual gate); an adaptive norm needs `cond` [B, cond_dim].
    pub fn forward(&self, x: &Tensor, cond: Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)> {
        match (self, cond) {
            (Self::Plain(n), _) => Ok((n.forward(x)?, None)),
            (Self::Adaptive(n), Some(c)) => n.forward(x, c).map(|(y, g)| (y, Some(g))),
            (Self::Adaptive(_), None) => candle_core::bail!("an adaptive RMSNorm needs the time condition"),
        }
    }
}

/// `x + y`, or π0.5's `x + gate·y` (gate [B, 1, D]).
fn residual(x: &Tensor, y: &Tensor, gate: Option<&Tensor>) -> Result<Tensor> {
    match gate {
        None => x + y,
        Some(g) => x + y.broadcast_mul(g)?,
    }
}

#[derive(Debug, Clone)]
pub struct GemmaLayer {
    input_layernorm: DecoderNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    post_attention_layernorm: DecoderNorm,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

/// Q (scaled by head_dim^-½), K and V of one expert's tokens, heads first: [B, heads, T, head_dim], and
/// the attention residual's gate (π0.5's action expert).
pub struct Qkv {
    pub q: Tensor,
    pub k: Tensor,
    pub v: Tensor,
    pub gate: Option<Tensor>,
}

impl GemmaLayer {
    /// `cond_dim`: the adaRMSNorm condition's width for π0.5's action expert, None for plain Gemma.
    pub fn new(cfg: &GemmaConfig, p: &ParamView, cond_dim: Option<usize>) -> Result<Self> {
        let eps = cfg.rms_norm_eps;
        let (d, q, kv) = (cfg.width, cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim);
        let attn = p.pp("self_attn");
        let mlp = p.pp("mlp");
        Ok(Self {
            input_layernorm: DecoderNorm::new(p, "input_layernorm", d, eps, cond_dim)?,
            q_proj: attn.linear("q_proj", d, q, false)?,
            k_proj: attn.linear("k_proj", d, kv, false)?,
            v_proj: attn.linear("v_proj", d, kv, false)?,
            o_proj: attn.linear("o_proj", q, d, false)?,
            post_attention_layernorm: DecoderNorm::new(p, "post_attention_layernorm", d, eps, cond_dim)?,
            gate_proj: mlp.linear("gate_proj", d, cfg.mlp_dim, false)?,
            up_proj: mlp.linear("up_proj", d, cfg.mlp_dim, false)?,
            down_proj: mlp.linear("down_proj", cfg.mlp_dim, d, false)?,
            num_heads: cfg.num_heads,
            num_kv_heads: cfg.num_kv_heads,
            head_dim: cfg.head_dim,
        })
    }

    pub fn qkv(&self, x: &Tensor, rope: &Rope, cond: Option<&Tensor>) -> Result<Qkv> {
        let (b, t, _) = x.dims3()?;
        let (h, gate) = self.input_layernorm.forward(x, cond)?;
        let split = |y: Tensor, heads: usize| y.reshape((b, t, heads, self.head_dim))?.transpose(1, 2);
        let q = split(self.q_proj.forward(&h)?, self.num_heads)?;
        let k = split(self.k_proj.forward(&h)?, self.num_kv_heads)?;
        let v = split(self.v_proj.forward(&h)?, self.num_kv_heads)?;
        let q = (rope.apply(&q)? * (self.head_dim as f64).powf(-0.5))?;
        let k = rope.apply(&k)?;
        Ok(Qkv { q, k, v, gate })
    }

    /// Residual attention output (gated by `attn_gate`), then the residual GeGLU MLP. `attn` is
    /// [B, T, heads·head_dim]; `cond` as for [`GemmaLayer::qkv`].
    pub fn finish(&self, x: &Tensor, attn: &Tensor, attn_gate: Option<&Tensor>, cond: Option<&Tensor>) -> Result<Tensor> {
        let x = residual(x, &self.o_proj.forward(attn)?, attn_gate)?;
        let (h, mlp_gate) = self.post_attention_layernorm.forward(&x, cond)?;
        let gated = (gelu_tanh(&self.gate_proj.forward(&h)?)? * self.up_proj.forward(&h)?)?;
        residual(&x, &self.down_proj.forward(&gated)?, mlp_gate.as_ref())
    }
}

/// A Gemma stack's layers plus its final norm.
#[derive(Debug, Clone)]
pub struct GemmaStack {
    pub layers: Vec<GemmaLayer>,
    pub norm: DecoderNorm,
}

impl GemmaStack {
    /// `p`: the stack's scope (`…language_model` or `…gemma_expert.model`); `cond_dim` as for [`GemmaLayer::new`].
    pub fn new(cfg: &GemmaConfig, p: &ParamView, cond_dim: Option<usize>) -> Result<Self> {
        let layers = (0..cfg.depth).map(|i| GemmaLayer::new(cfg, &p.pp("layers").pp(i), cond_dim)).collect::<Result<_>>()?;
        Ok(Self { layers, norm: DecoderNorm::new(p, "norm", cfg.width, cfg.rms_norm_eps, cond_dim)? })
    }
}

/// One layer of both experts over their concatenated tokens (prefix first), full attention under `mask`.
/// xs[e] is [B, T_e, D_e]; rope covers T_0 + T_1 positions. Either expert may be absent. `conds[e]`: the
/// adaRMSNorm condition of an adaptive expert.
pub fn shared_layer(
    layers: [Option<&GemmaLayer>; 2],
    xs: [Option<&Tensor>; 2],
    conds: [Option<&Tensor>; 2],
    rope: &Rope,
    mask: &Tensor,
) -> Result<[Option<Tensor>; 2]> {
    let lens: Vec<usize> = xs.iter().map(|x| x.map_or(Ok(0), |x| x.dim(1)).unwrap_or(0)).collect();
    let mut qs = Vec::new();
    let mut ks = Vec::new();
    let mut vs = Vec::new();
    let mut gates = [None, None];
    let mut offset = 0;
    for e in 0..2 {
        if let (Some(layer), Some(x)) = (layers[e], xs[e]) {
            let sub = Rope { cos: rope.cos.narrow(2, offset, lens[e])?, sin: rope.sin.narrow(2, offset, lens[e])? };
            let Qkv { q, k, v, gate } = layer.qkv(x, &sub, conds[e])?;
            qs.push(q);
            ks.push(k);
            vs.push(v);
            gates[e] = gate;
        }
        offset += lens[e];
    }
    let cat = |ts: &[Tensor]| if ts.len() == 1 { Ok(ts[0].clone()) } else { Tensor::cat(ts, 2) };
    let o = joint_attention(&cat(&qs)?, &cat(&ks)?, &cat(&vs)?, mask)?;
    let mut out = [None, None];
    let mut start = 0;
    for e in 0..2 {
        if let (Some(layer), Some(x)) = (layers[e], xs[e]) {
            out[e] = Some(layer.finish(x, &o.narrow(1, start, lens[e])?, gates[e].as_ref(), conds[e])?);
            start += lens[e];
        }
    }
    Ok(out)
}

/// One layer of the prefix expert alone; also returns its post-RoPE K/V for the cache.
pub fn prefix_layer(layer: &GemmaLayer, x: &Tensor, rope: &Rope, mask: &Tensor) -> Result<(Tensor, LayerCache)> {
    let Qkv { q, k, v, .. } = layer.qkv(x, rope, None)?;
    let o = joint_attention(&q, &k, &v, mask)?;
    Ok((layer.finish(x, &o, None, None)?, LayerCache { k, v }))
}

/// One layer of the action expert alone against the prefix cache (which it never appends to).
pub fn suffix_layer(layer: &GemmaLayer, x: &Tensor, cond: Option<&Tensor>, rope: &Rope, cache: &LayerCache, mask: &SuffixMask) -> Result<Tensor> {
    let Qkv { q, k, v, gate } = layer.qkv(x, rope, cond)?;
    let o = cached_attention(&q, &k, &v, cache, mask)?;
    layer.finish(x, &o, gate.as_ref(), cond)
}
