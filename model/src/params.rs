//! Named parameter store the model is built from. A tensor is either a constant (frozen) or the tensor of a
//! `Var` (trainable): which one is decided by the train scope, not by the model code.
//!
//! Modules take a scoped view (`ParamView`, in the spirit of candle's `vb.pp("self_attn")`) and ask it for
//! each tensor by its local name *and shape*: a weight name and its shape are written once, in the module's
//! constructor. Building the model against a recording store (`Params::recorder`) yields the table of every
//! tensor an architecture needs (`weights::expected_tensors`), which loading, init and `info` use.

use crate::layers::{GemmaRmsNorm, LayerNorm, Linear};
use candle_core::{DType, Device, Result, Tensor, Var};
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

/// Whether every element of `t` is finite: `t − t` is 0 for a finite element and NaN for NaN or ±∞, so one
/// elementwise pass and one sum answer it.
// `t − t` is the point, not a typo.
#[allow(clippy::eq_op)]
pub fn all_finite(t: &Tensor) -> Result<bool> {
    Ok((t - t)?.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>()?.is_finite())
}

/// Canonical name → shape.
pub type Shapes = BTreeMap<String, Vec<usize>>;

#[derive(Clone, Default)]
pub struct Params {
    tensors: HashMap<String, Tensor>,
    /// Set on a recording store: every requested (name, shape) lands here, and `get` returns a zero-cost
    /// broadcast placeholder instead of a stored tensor.
    recorded: Option<Arc<Mutex<Shapes>>>,
    /// α of the LoRA adapters the store holds (`lora.rs`); unused without adapters.
    lora_alpha: Option<f64>,
    /// Products with bf16-stored weights run in bf16 (`Precision::Bf16Compute`).
    bf16_compute: bool,
}

impl Params {
    pub fn new(tensors: HashMap<String, Tensor>) -> Self {
        Self { tensors, recorded: None, lora_alpha: None, bf16_compute: false }
    }

    /// A store that holds nothing and records what a model built from it asks for.
    pub fn recorder() -> Self {
        Self { tensors: HashMap::new(), recorded: Some(Arc::default()), lora_alpha: None, bf16_compute: false }
    }

    /// What a recording store was asked for: canonical name → shape.
    pub fn recorded(&self) -> Shapes {
        self.recorded.as_ref().map(|r| r.lock().unwrap_or_else(|e| e.into_inner()).clone()).unwrap_or_default()
    }

    /// The view at the root of the name tree.
    pub fn root(&self) -> ParamView<'_> {
        ParamView { params: self, prefix: String::new() }
    }

    /// The tensor `name`, which must have `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        if let Some(rec) = &self.recorded {
            rec.lock().unwrap_or_else(|e| e.into_inner()).insert(name.to_string(), shape.to_vec());
            return Tensor::zeros((), DType::F32, &Device::Cpu)?.broadcast_as(shape);
        }
        let t = self.tensors.get(name).ok_or_else(|| candle_core::Error::Msg(format!("missing parameter `{name}`")))?;
        if t.dims() != shape {
            return Err(candle_core::Error::Msg(format!("parameter `{name}` has shape {:?}, the architecture expects {shape:?}", t.dims())));
        }
        Ok(t.clone())
    }

    /// Adds LoRA adapters (`lora::init`'s tensors) with their α; the model built afterwards runs them.
    pub fn add_lora(&mut self, adapters: HashMap<String, Tensor>, alpha: f64) {
        self.tensors.extend(adapters);
        self.lora_alpha = Some(alpha);
    }

    /// Whether a model built from this store runs its bf16-stored weights' products in bf16.
    pub fn set_bf16_compute(&mut self, on: bool) {
        self.bf16_compute = on;
    }

    pub fn lora_alpha(&self) -> Option<f64> {
        self.lora_alpha
    }

    pub fn tensors(&self) -> &HashMap<String, Tensor> {
        &self.tensors
    }
    /// Adds tensors (a diffusion policy's frozen copy of its network).
    pub fn extend(&mut self, tensors: HashMap<String, Tensor>) {
        self.tensors.extend(tensors);
    }
    pub fn into_tensors(self) -> HashMap<String, Tensor> {
        self.tensors
    }

    /// Turns every tensor selected by `trainable` into a `Var` and returns the vars by name (sorted).
    /// The model built afterwards from these params sees optimiser updates in place.
    pub fn make_trainable(&mut self, trainable: impl Fn(&str) -> bool) -> Result<Vec<(String, Var)>> {
        let mut names: Vec<String> = self.tensors.keys().filter(|k| trainable(k)).cloned().collect();
        names.sort();
        let mut vars = Vec::with_capacity(names.len());
        for name in names {
            // Master weights in f32 whatever the stored precision.
            let var = Var::from_tensor(&self.tensors[&name].to_dtype(DType::F32)?)?;
            self.tensors.insert(name.clone(), var.as_tensor().clone());
            vars.push((name, var));
        }
        Ok(vars)
    }

    /// Keeps every tensor in `storage(name, shape)`, converting one tensor at a time (a policy made in memory
    /// gets the precision a loaded one gets from `weights::load_stored`).
    pub fn store_as(&mut self, storage: &dyn Fn(&str, &[usize]) -> DType) -> Result<()> {
        for (name, t) in self.tensors.iter_mut() {
            let want = storage(name, t.dims());
            if t.dtype() != want && !t.is_variable() {
                *t = t.to_dtype(want)?;
            }
        }
        Ok(())
    }

    /// A copy whose trainable tensors are frozen snapshots (θ_old, θ_ref); frozen tensors are shared, not copied.
    pub fn snapshot(&self) -> Result<Self> {
        let mut tensors = HashMap::with_capacity(self.tensors.len());
        for (k, t) in &self.tensors {
            let t = if t.is_variable() { t.detach().copy()? } else { t.clone() };
            tensors.insert(k.clone(), t);
        }
        Ok(Self { tensors, recorded: self.recorded.clone(), lora_alpha: self.lora_alpha, bf16_compute: self.bf16_compute })
    }
}

/// A scope of the name tree: `pp("layers").pp(3)` names `…layers.3.…`.
#[derive(Clone)]
pub struct ParamView<'a> {
    params: &'a Params,
    prefix: String,
}

impl ParamView<'_> {
    /// The sub-scope `name` (a module path like `self_attn` or a layer index).
    pub fn pp(&self, name: impl std::fmt::Display) -> Self {
        let prefix = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        Self { params: self.params, prefix }
    }

    fn full(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The tensor `name` of this scope, which must have `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.params.get(&self.full(name), shape)
    }

    /// `name.weight` [out, in] (PyTorch's layout) and, with `bias`, `name.bias` [out].
    pub fn linear(&self, name: &str, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
        let p = self.pp(name);
        let b = if bias { Some(p.get("bias", &[out_dim])?) } else { None };
        let mut lin = Linear::new(p.get("weight", &[out_dim, in_dim])?, b);
        lin.bf16_compute = self.params.bf16_compute && lin.weight.dtype() == DType::BF16;
        if let (Some(a), Some(alpha)) = (self.params.tensors.get(&p.full("lora_A")), self.params.lora_alpha) {
            let rank = a.dim(0)?;
            lin.lora = Some((p.get("lora_A", &[rank, in_dim])?, p.get("lora_B", &[out_dim, rank])?, crate::lora::scale(alpha, rank)));
        }
        Ok(lin)
    }

    pub fn rms_norm(&self, name: &str, dim: usize, eps: f64) -> Result<GemmaRmsNorm> {
        Ok(GemmaRmsNorm { weight: self.pp(name).get("weight", &[dim])?, eps })
    }

    pub fn layer_norm(&self, name: &str, dim: usize, eps: f64) -> Result<LayerNorm> {
        let p = self.pp(name);
        Ok(LayerNorm { weight: p.get("weight", &[dim])?, bias: p.get("bias", &[dim])?, eps })
    }
}
