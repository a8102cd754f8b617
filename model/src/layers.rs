//! The small building blocks shared by SigLIP and Gemma, each in a form that keeps gradients.
//!
//! candle's fused `softmax_last_dim`, `rms_norm` and `layer_norm` record no backward op, so a gradient
//! silently stops at them. Each block here uses the fused kernel only when nothing upstream can want a
//! gradient (no input tracks an op and no weight is a `Var`), and the differentiable composition otherwise.

use candle_core::{DType, Module, Result, Tensor, D};

fn needs_grad(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
}

/// `x · Wᵀ + b` over the last axis, done as one 2-D product over all leading axes.
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    /// A LoRA adapter (`lora.rs`): `A` [r, in], `B` [out, r] and α / r, added as `scale · B (A x)`.
    pub lora: Option<(Tensor, Tensor, f64)>,
    /// Run the product in bf16 (a bf16-stored frozen weight under `Precision::Bf16Compute`).
    pub bf16_compute: bool,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias, lora: None, bf16_compute: false }
    }
    pub fn out_dim(&self) -> usize {
        self.weight.dims()[0]
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim;
        // A frozen weight may be stored in bf16 (half the memory); the product runs in the input's dtype, one
        // widened weight at a time.
        let x2 = x.reshape((rows, in_dim))?;
        let y = match &self.lora {
            // The low-rank path costs r·(in + out) per row instead of a merged in·out weight per step; its
            // product is one autograd node that keeps only x, A and B for the backward (`lora::low_rank_linear`).
            Some((a, b, scale)) => crate::lora::low_rank_linear(&x2, &self.weight, a, b, *scale, self.bf16_compute)?,
            None if self.bf16_compute => {
                // openpi's frozen-weight products: bf16 operands; the result back in the activations' dtype, so
                // norms, softmax, RoPE and the loss stay f32.
                x2.to_dtype(DType::BF16)?.matmul(&self.weight.t()?)?.to_dtype(x.dtype())?
            }
            None => x2.matmul(&self.weight.to_dtype(x.dtype())?.t()?)?,
        };
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().unwrap() = self.out_dim();
        y.reshape(out_dims)
    }
}

/// Gemma's RMSNorm: `x · rsqrt(mean(x²) + eps) · (1 + w)`, statistics in f32; the stored `w` is zero-centred.
#[derive(Debug, Clone)]
pub struct GemmaRmsNorm {
    pub weight: Tensor,
    pub eps: f64,
}

impl Module for GemmaRmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let scale = (&self.weight + 1.0)?;
        if !needs_grad(&[x, &self.weight]) && x.is_contiguous() {
            return candle_nn::ops::rms_norm(x, &scale, self.eps as f32);
        }
        let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
        x.broadcast_div(&(ms + self.eps)?.sqrt()?)?.broadcast_mul(&scale)
    }
}

/// π0.5's adaptive RMSNorm (openpi `gemma.py` `RMSNorm` with a `cond`): `Dense(cond)` gives a per-row
/// `scale, shift, gate`; the output is `x̂·(1 + scale) + shift` with `x̂ = x · rsqrt(mean(x²) + eps)` (no learned
/// weight of its own), and `gate` multiplies the residual branch this norm feeds.
#[derive(Debug, Clone)]
pub struct AdaRmsNorm {
    /// `cond_dim → 3·width`, output ordered `[scale | shift | gate]`.
    pub dense: Linear,
    pub eps: f64,
}

impl AdaRmsNorm {
    /// x [B, T, D], cond [B, cond_dim] → (normed [B, T, D], gate [B, 1, D]).
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<(Tensor, Tensor)> {
        let d = x.dim(D::Minus1)?;
        let modulation = self.dense.forward(cond)?.unsqueeze(1)?; // [B, 1, 3D]
        let (scale, shift, gate) = (modulation.narrow(2, 0, d)?, modulation.narrow(2, d, d)?, modulation.narrow(2, 2 * d, d)?);
        let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = x.broadcast_div(&(ms + self.eps)?.sqrt()?)?;
        Ok((normed.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(&shift)?, gate))
    }
}

/// LayerNorm with bias (SigLIP).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f64,
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !needs_grad(&[x, &self.weight, &self.bias]) && x.is_contiguous() {
            return candle_nn::ops::layer_norm(x, &self.weight, &self.bias, self.eps as f32);
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + self.eps)?.sqrt()?)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// Softmax over the last axis, in f32.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    debug_assert_eq!(x.dtype(), DType::F32);
    if !needs_grad(&[x]) && x.is_contiguous() {
        candle_nn::ops::softmax_last_dim(x)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

/// tanh-approximated GELU (flax `nn.gelu` default, HF `gelu_pytorch_tanh`; candle's `gelu` is this one),
/// through the one-`expf` kernel on CPU.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    crate::kernels::gelu_tanh(x)
}
