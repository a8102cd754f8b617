//! SigLIP vision tower as π0 uses it (So400m/14, `pool_type="none"`) and the linear multimodal projector.
//! Patch embedding (a stride-p conv, done as one product over flattened patches) + learned position
//! embedding, pre-LN encoder blocks with full attention (all projections biased), final LayerNorm.
//! Input: NCHW in [−1, 1]. Output: [B, patches, paligemma width]; image tokens are *not* rescaled.

use crate::config::VisionConfig;
use crate::layers::{gelu_tanh, softmax_last, LayerNorm, Linear};
use crate::params::Params;
use crate::weights::{PROJECTOR, VT};
use candle_core::{Module, Result, Tensor};

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: LayerNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    num_heads: usize,
}

impl EncoderLayer {
    fn new(cfg: &VisionConfig, p: &Params, prefix: &str) -> Result<Self> {
        let eps = cfg.layer_norm_eps;
        Ok(Self {
            layer_norm1: p.layer_norm(&format!("{prefix}.layer_norm1"), eps)?,
            q_proj: p.linear(&format!("{prefix}.self_attn.q_proj"), true)?,
            k_proj: p.linear(&format!("{prefix}.self_attn.k_proj"), true)?,
            v_proj: p.linear(&format!("{prefix}.self_attn.v_proj"), true)?,
            out_proj: p.linear(&format!("{prefix}.self_attn.out_proj"), true)?,
            layer_norm2: p.layer_norm(&format!("{prefix}.layer_norm2"), eps)?,
            fc1: p.linear(&format!("{prefix}.mlp.fc1"), true)?,
            fc2: p.linear(&format!("{prefix}.mlp.fc2"), true)?,
            num_heads: cfg.num_heads,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let hd = d / self.num_heads;
        let h = self.layer_norm1.forward(x)?;
        let heads = |y: Tensor| y.reshape((b, t, self.num_heads, hd))?.transpose(1, 2)?.contiguous();
        let q = (heads(self.q_proj.forward(&h)?)? * (hd as f64).powf(-0.5))?;
        let k = heads(self.k_proj.forward(&h)?)?;
        let v = heads(self.v_proj.forward(&h)?)?;
        let p = softmax_last(&q.matmul(&k.t()?)?)?;
        let o = p.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d))?;
        let x = (x + self.out_proj.forward(&o)?)?;
        let h = self.layer_norm2.forward(&x)?;
        x + self.fc2.forward(&gelu_tanh(&self.fc1.forward(&h)?)?)?
    }
}

#[derive(Debug, Clone)]
pub struct VisionTower {
    patch_weight: Tensor,
    patch_bias: Tensor,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
    projector: Linear,
    patch_size: usize,
}

impl VisionTower {
    pub fn new(cfg: &VisionConfig, p: &Params) -> Result<Self> {
        let w = p.get(&format!("{VT}.embeddings.patch_embedding.weight"))?;
        let layers = (0..cfg.depth).map(|i| EncoderLayer::new(cfg, p, &format!("{VT}.encoder.layers.{i}"))).collect::<Result<_>>()?;
        Ok(Self {
            patch_weight: w,
            patch_bias: p.get(&format!("{VT}.embeddings.patch_embedding.bias"))?,
            position_embedding: p.get(&format!("{VT}.embeddings.position_embedding.weight"))?,
            layers,
            post_layernorm: p.layer_norm(&format!("{VT}.post_layernorm"), cfg.layer_norm_eps)?,
            projector: p.linear(PROJECTOR, true)?,
            patch_size: cfg.patch_size,
        })
    }

    /// images [B, 3, H, W] in [−1, 1] → image tokens [B, (H/p)·(W/p), paligemma width].
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let p = self.patch_size;
        let (gh, gw) = (h / p, w / p);
        // A VALID stride-p conv is a product over flattened (c, ky, kx) patches, row-major over the grid.
        let patches = images.reshape((b, c, gh, p, gw, p))?.permute((0, 2, 4, 1, 3, 5))?.contiguous()?.reshape((b, gh * gw, c * p * p))?;
        let d = self.patch_weight.dim(0)?;
        let kernel = Linear::new(self.patch_weight.reshape((d, c * p * p))?, Some(self.patch_bias.clone()));
        let mut x = kernel.forward(&patches)?.broadcast_add(&self.position_embedding)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        self.projector.forward(&self.post_layernorm.forward(&x)?)
    }
}
