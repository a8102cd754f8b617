//! Named parameter store the model is built from. A tensor is either a constant (frozen) or the tensor of a
//! `Var` (trainable): which one is decided by the train scope, not by the model code.

use crate::layers::{GemmaRmsNorm, LayerNorm, Linear};
use candle_core::{Result, Tensor, Var};
use std::collections::HashMap;

#[derive(Clone, Default)]
pub struct Params {
    tensors: HashMap<String, Tensor>,
}

impl Params {
    pub fn new(tensors: HashMap<String, Tensor>) -> Self {
        Self { tensors }
    }
    pub fn get(&self, name: &str) -> Result<Tensor> {
        self.tensors.get(name).cloned().ok_or_else(|| candle_core::Error::Msg(format!("missing parameter `{name}`")))
    }
    pub fn linear(&self, prefix: &str, bias: bool) -> Result<Linear> {
        let b = if bias { Some(self.get(&format!("{prefix}.bias"))?) } else { None };
        Ok(Linear::new(self.get(&format!("{prefix}.weight"))?, b))
    }
    pub fn rms_norm(&self, prefix: &str, eps: f64) -> Result<GemmaRmsNorm> {
        Ok(GemmaRmsNorm { weight: self.get(&format!("{prefix}.weight"))?, eps })
    }
    pub fn layer_norm(&self, prefix: &str, eps: f64) -> Result<LayerNorm> {
        Ok(LayerNorm { weight: self.get(&format!("{prefix}.weight"))?, bias: self.get(&format!("{prefix}.bias"))?, eps })
    }
    pub fn tensors(&self) -> &HashMap<String, Tensor> {
        &self.tensors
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
            let var = Var::from_tensor(&self.tensors[&name])?;
            self.tensors.insert(name.clone(), var.as_tensor().clone());
            vars.push((name, var));
        }
        Ok(vars)
    }

    /// A copy whose trainable tensors are frozen snapshots (θ_old, θ_ref); frozen tensors are shared, not copied.
    pub fn snapshot(&self) -> Result<Self> {
        let mut tensors = HashMap::with_capacity(self.tensors.len());
        for (k, t) in &self.tensors {
            let t = if t.is_variable() { t.detach().copy()? } else { t.clone() };
            tensors.insert(k.clone(), t);
        }
        Ok(Self { tensors })
    }
}
