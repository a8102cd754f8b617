//! LoRA adapters (Hu et al. 2021, as openpi's `gemma_2b_lora` / `gemma_300m_lora` variants and peft use them):
//! a frozen linear `W` gains a trainable low-rank update, `y = W x + (α / r) · B (A x)`, with `A` [r, in]
//! drawn like peft's default (uniform ±1/√in) and `B` [out, r] zero, so an adapted model starts exactly at
//! its base. The adapters of the linear `<path>.q_proj` are the tensors `<path>.q_proj.lora_A` and
//! `<path>.q_proj.lora_B` beside its `weight`; `ParamView::linear` attaches them when the store holds them.
//! Merging (`W + (α / r) · B A`) gives a plain checkpoint that loads anywhere without LoRA code.

use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use std::path::Path;

/// What a run checkpoint with adapters records beside them (`lora.json`): α; the rank is in the shapes.
pub const LORA_FILE: &str = "lora.json";

/// The Gemma linears an adapter can target (openpi's LoRA variants adapt all seven).
pub const TARGETS: [&str; 7] = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"];

/// Which Gemma stack a linear belongs to: the PaliGemma LLM (the prefix expert) or the action expert.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stack {
    Prefix,
    Action,
}

/// The stack and module (`q_proj`, …) of a Gemma layer's linear weight, from its canonical name.
pub fn gemma_linear(weight_name: &str) -> Option<(Stack, &str)> {
    let path = weight_name.strip_suffix(".weight")?;
    let stack = if path.contains(".language_model.layers.") {
        Stack::Prefix
    } else if path.contains(".gemma_expert.model.layers.") {
        Stack::Action
    } else {
        return None;
    };
    let module = path.rsplit('.').next()?;
    TARGETS.contains(&module).then_some((stack, module))
}

/// The adapters' names of the linear whose weight is `weight_name`: (`….lora_A`, `….lora_B`).
pub fn adapter_names(weight_name: &str) -> Option<(String, String)> {
    let path = weight_name.strip_suffix(".weight")?;
    Some((format!("{path}.lora_A"), format!("{path}.lora_B")))
}

/// Whether `name` is an adapter tensor, and of which weight.
pub fn adapted_weight(name: &str) -> Option<String> {
    let path = name.strip_suffix(".lora_A").or_else(|| name.strip_suffix(".lora_B"))?;
    Some(format!("{path}.weight"))
}

/// The scale of the low-rank update, α / r.
pub fn scale(alpha: f64, rank: usize) -> f64 {
    alpha / rank as f64
}

/// Fresh adapters of rank `rank` for every weight in `targets` (name → [out, in]): `A` uniform in ±1/√in
/// (peft's kaiming-uniform with a = √5), `B` zero.
pub fn init(targets: &[(String, Vec<usize>)], rank: usize, seed: u64, device: &Device) -> Result<HashMap<String, Tensor>> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut out = HashMap::with_capacity(2 * targets.len());
    for (name, shape) in targets {
        let (a_name, b_name) = adapter_names(name).ok_or_else(|| Error::Input(format!("`{name}` is not a weight")))?;
        let (o, i) = (shape[0], shape[1]);
        let bound = 1.0 / (i as f32).sqrt();
        let a: Vec<f32> = (0..rank * i).map(|_| rng.random_range(-bound..bound)).collect();
        out.insert(a_name, Tensor::from_vec(a, (rank, i), device)?);
        out.insert(b_name, Tensor::zeros((o, rank), DType::F32, device)?);
    }
    Ok(out)
}

/// `W + scale · B A` in `W`'s dtype (computed in f32).
pub fn merged(w: &Tensor, a: &Tensor, b: &Tensor, scale: f64) -> Result<Tensor> {
    let delta = (b.to_dtype(DType::F32)?.matmul(&a.to_dtype(DType::F32)?)? * scale)?;
    Ok((w.to_dtype(DType::F32)? + delta)?.to_dtype(w.dtype())?)
}

/// Adapter pairs by the weight they adapt: name → (A, B).
pub type Adapters = HashMap<String, (Tensor, Tensor)>;

/// Splits `tensors` into plain tensors and adapter pairs; an adapter without its partner is an error naming it.
pub fn split(tensors: HashMap<String, Tensor>) -> Result<(HashMap<String, Tensor>, Adapters)> {
    let mut plain = HashMap::new();
    let mut halves: HashMap<String, (Option<Tensor>, Option<Tensor>)> = HashMap::new();
    for (name, t) in tensors {
        match adapted_weight(&name) {
            Some(w) => {
                let e = halves.entry(w).or_default();
                if name.ends_with(".lora_A") {
                    e.0 = Some(t)
                } else {
                    e.1 = Some(t)
                }
            }
            None => {
                plain.insert(name, t);
            }
        }
    }
    let mut pairs = HashMap::with_capacity(halves.len());
    for (w, (a, b)) in halves {
        match (a, b) {
            (Some(a), Some(b)) => {
                pairs.insert(w, (a, b));
            }
            _ => return Err(Error::Input(format!("the adapter of `{w}` lacks its lora_A or lora_B half"))),
        }
    }
    Ok((plain, pairs))
}

/// Checks an adapter pair against its weight's shape [out, in]: `A` [r, in], `B` [out, r], the same r.
pub fn check_pair(weight: &str, shape: &[usize], a: &[usize], b: &[usize]) -> Result<usize> {
    let ok = a.len() == 2 && b.len() == 2 && shape.len() == 2 && a[1] == shape[1] && b[0] == shape[0] && a[0] == b[1] && a[0] >= 1;
    if !ok {
        return Err(Error::Input(format!(
            "the adapter of `{weight}` has lora_A {a:?} and lora_B {b:?}; a rank-r adapter of this [{}, {}] weight has [r, {}] and [{}, r]",
            shape[0], shape[1], shape[1], shape[0]
        )));
    }
    Ok(a[0])
}

/// `lora.json`: α of the adapters beside it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoraFile {
    pub alpha: f64,
}

impl LoraFile {
    pub fn read(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(LORA_FILE);
        if !path.is_file() {
            return Ok(None);
        }
        let text = crate::fsio::read_text(&path, 1 << 20)?;
        let f: Self = serde_json::from_str(&text).map_err(|e| Error::Input(format!("{}: {e}", path.display())))?;
        if !(f.alpha > 0.0 && f.alpha.is_finite()) {
            return Err(Error::Input(format!("{}: alpha = {} is out of range (> 0)", path.display(), f.alpha)));
        }
        Ok(Some(f))
    }
}

/// An adapted linear's product `y = x·Wᵀ + scale · (x·Aᵀ)·Bᵀ` as one autograd node whose backward keeps only
/// its inputs. Written as plain tensor ops, candle's graph keeps for the backward both [rows, out] terms
/// (x·Wᵀ and the low-rank one, held by the sum) and x·Aᵀ beside x, so a LoRA update held more activations than
/// a full-scope one (BENCHMARKS.md "Memory"). This node keeps x, A and B (W is the frozen base, shared with the
/// model) and recomputes the rank-r x·Aᵀ in its backward:
///   ∂x = g·W + scale·(g·B)·A,   ∂A = scale·(g·B)ᵀ·x,   ∂B = scale·gᵀ·(x·Aᵀ).
/// The forward runs the same tensor ops in the same order as the plain composition ([`low_rank_linear`]'s
/// fallback), so its values are bit-identical to it. CPU only: on other devices, on a trainable base or on a
/// non-f32 input the plain composition runs.
struct LoraProduct {
    /// The frozen base `W` [out, in] (f32, or bf16 with `bf16_compute`).
    weight: Tensor,
    scale: f64,
    bf16_compute: bool,
}

impl LoraProduct {
    /// The forward on tensors: the base product (in bf16 under `bf16_compute`, as `Linear` runs it) plus the
    /// low-rank term, the scale on the small `B`.
    fn product(&self, x: &Tensor, a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
        let base = if self.bf16_compute {
            x.to_dtype(DType::BF16)?.matmul(&self.weight.t()?)?.to_dtype(x.dtype())?
        } else {
            x.matmul(&self.weight.to_dtype(x.dtype())?.t()?)?
        };
        base + x.matmul(&a.t()?)?.matmul(&(b * self.scale)?.t()?)?
    }
}

/// A CPU storage viewed through a contiguous f32 layout, copied into a tensor of its own.
fn cpu_tensor(s: &candle_core::CpuStorage, l: &candle_core::Layout) -> candle_core::Result<Tensor> {
    let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("lora product: a non-contiguous input") };
    let data = s.as_slice::<f32>()?;
    Tensor::from_slice(&data[start..end], l.shape(), &Device::Cpu)
}

impl candle_core::CustomOp3 for LoraProduct {
    fn name(&self) -> &'static str {
        "lora-product"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        // The copies are of x, A and B (x: rows × in floats against the product's rows × in × out operations).
        let y = self.product(&cpu_tensor(s1, l1)?, &cpu_tensor(s2, l2)?, &cpu_tensor(s3, l3)?)?;
        let shape = y.shape().clone();
        let (storage, layout) = y.storage_and_layout();
        match &*storage {
            candle_core::Storage::Cpu(cpu) if layout.is_contiguous() && layout.start_offset() == 0 => Ok((cpu.clone(), shape)),
            _ => candle_core::bail!("lora product: the result is not a contiguous CPU tensor"),
        }
    }

    fn bwd(&self, x: &Tensor, a: &Tensor, b: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g_base =
            if self.bf16_compute { g.to_dtype(DType::BF16)?.matmul(&self.weight)?.to_dtype(g.dtype())? } else { g.matmul(&self.weight.to_dtype(g.dtype())?)? };
        // g·(scale·B) [rows, r]: the gradient of the rank-r activation x·Aᵀ.
        let g_low = g.matmul(&(b * self.scale)?)?;
        let gx = (g_base + g_low.matmul(a)?)?;
        let ga = g_low.t()?.matmul(x)?;
        let gb = (g.t()?.matmul(&x.matmul(&a.t()?)?)? * self.scale)?;
        Ok((Some(gx), Some(ga), Some(gb)))
    }
}

/// `x·Wᵀ + scale · (x·Aᵀ)·Bᵀ` for a 2-D `x` [rows, in], `W` [out, in], `A` [r, in], `B` [out, r]: through
/// [`LoraProduct`]'s one node (its backward keeps only x, A and B) where that applies — CPU, f32 input and
/// adapters, a frozen base — and as the plain composition of tensor ops otherwise (the same values).
pub fn low_rank_linear(x: &Tensor, weight: &Tensor, a: &Tensor, b: &Tensor, scale: f64, bf16_compute: bool) -> candle_core::Result<Tensor> {
    let op = LoraProduct { weight: weight.clone(), scale, bf16_compute };
    let f32_in = [x, a, b].iter().all(|t| t.dtype() == DType::F32);
    if !x.device().is_cpu() || !f32_in || weight.track_op() {
        return op.product(x, a, b);
    }
    // Nothing upstream wants a gradient (sampling, a frozen prefix): no graph to keep, the plain ops are cheaper.
    if !(x.track_op() || a.track_op() || b.track_op()) {
        return op.product(x, a, b);
    }
    x.contiguous()?.apply_op3(&a.contiguous()?, &b.contiguous()?, op)
}
