//! SigLIP vision tower as π0 uses it (So400m/14, `pool_type="none"`) and the linear multimodal projector.
//! Patch embedding (a stride-p conv, done as one product over flattened patches) + learned position
//! embedding, pre-LN encoder blocks with full attention (all projections biased), final LayerNorm.
//! Input: NCHW in [−1, 1]. Output: [B, patches, paligemma width]; image tokens are *not* rescaled.

use crate::config::VisionConfig;
use crate::layers::{gelu_tanh, softmax_last, LayerNorm, Linear};
use crate::params::ParamView;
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
    fn new(cfg: &VisionConfig, p: &ParamView) -> Result<Self> {
        let (eps, d) = (cfg.layer_norm_eps, cfg.width);
        let attn = p.pp("self_attn");
        let mlp = p.pp("mlp");
        Ok(Self {
            layer_norm1: p.layer_norm("layer_norm1", d, eps)?,
            q_proj: attn.linear("q_proj", d, d, true)?,
            k_proj: attn.linear("k_proj", d, d, true)?,
            v_proj: attn.linear("v_proj", d, d, true)?,
            out_proj: attn.linear("out_proj", d, d, true)?,
            layer_norm2: p.layer_norm("layer_norm2", d, eps)?,
            fc1: mlp.linear("fc1", d, cfg.mlp_dim, true)?,
            fc2: mlp.linear("fc2", cfg.mlp_dim, d, true)?,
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
    /// `p`: the vision tower's scope; `projector`: the multimodal projector's, into `out_width`.
    pub fn new(cfg: &VisionConfig, p: &ParamView, projector: &ParamView, out_width: usize) -> Result<Self> {
        let (d, ps) = (cfg.width, cfg.patch_size);
        let patch = p.pp("embeddings").pp("patch_embedding");
        let encoder = p.pp("encoder").pp("layers");
        Ok(Self {
            patch_weight: patch.get("weight", &[d, 3, ps, ps])?,
            patch_bias: patch.get("bias", &[d])?,
            position_embedding: p.pp("embeddings").pp("position_embedding").get("weight", &[cfg.num_patches(), d])?,
            layers: (0..cfg.depth).map(|i| EncoderLayer::new(cfg, &encoder.pp(i))).collect::<Result<_>>()?,
            post_layernorm: p.layer_norm("post_layernorm", d, cfg.layer_norm_eps)?,
            projector: Linear::new(projector.get("weight", &[out_width, d])?, Some(projector.get("bias", &[out_width])?)),
            patch_size: ps,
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
        let mut x = kernel.forward(&patches)?;
        x = x.broadcast_add(&self.position_embedding.to_dtype(x.dtype())?)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        self.projector.forward(&self.post_layernorm.forward(&x)?)
    }
}
