//! Normalisation statistics: openpi `norm_stats.json` (`{"norm_stats": {"state": {mean,std,q01,q99}, "actions": …}}`)
//! and lerobot's normaliser safetensors (`observation.state.mean`, `action.std`, …).
//! π0 uses z-scores: `(x − mean)/(std + 1e-6)` in, `x·(std + 1e-6) + mean` out; stats are unpadded and
//! padded with (mean 0, std 1) to the model width.

use crate::error::{io_err, Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q01: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q99: Option<Vec<f32>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    pub state: Stats,
    pub actions: Stats,
}

#[derive(Serialize, Deserialize)]
struct NormStatsFile {
    norm_stats: NormStats,
}

const EPS: f32 = 1e-6;

impl Stats {
    pub fn neutral(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], std: vec![1.0; dim], q01: Some(vec![-1.0; dim]), q99: Some(vec![1.0; dim]) }
    }
    pub fn dim(&self) -> usize {
        self.mean.len()
    }
    /// Normalises the first `dim()` values and zero-pads to `width`.
    pub fn normalize_padded(&self, x: &[f32], width: usize) -> Result<Vec<f32>> {
        if x.len() < self.dim() || self.dim() > width {
            return Err(Error::Input(format!("value of length {} does not fit stats of dim {} / model width {width}", x.len(), self.dim())));
        }
        let mut out = vec![0.0; width];
        for i in 0..self.dim() {
            out[i] = (x[i] - self.mean[i]) / (self.std[i] + EPS);
        }
        Ok(out)
    }
    /// Unnormalises the first `dim()` values (the rest keep mean 0, std 1).
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter().enumerate().map(|(i, &v)| if i < self.dim() { v * (self.std[i] + EPS) + self.mean[i] } else { v * (1.0 + EPS) }).collect()
    }
}

impl NormStats {
    pub fn neutral(state_dim: usize, action_dim: usize) -> Self {
        Self { state: Stats::neutral(state_dim), actions: Stats::neutral(action_dim) }
    }

    fn check(&self, path: &Path) -> Result<()> {
        for (name, s) in [("state", &self.state), ("actions", &self.actions)] {
            if s.mean.len() != s.std.len() {
                return Err(Error::Config { path: path.into(), msg: format!("{name}: mean has {} values, std {}", s.mean.len(), s.std.len()) });
            }
            if let Some(bad) = s.std.iter().find(|v| !v.is_finite() || **v < 0.0) {
                return Err(Error::Config { path: path.into(), msg: format!("{name}: std value {bad} is not a finite non-negative number") });
            }
        }
        Ok(())
    }

    /// openpi `norm_stats.json`.
    pub fn from_openpi_json(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        let f: NormStatsFile = serde_json::from_str(&text).map_err(|e| Error::Config { path: path.into(), msg: e.to_string() })?;
        f.norm_stats.check(path)?;
        Ok(f.norm_stats)
    }

    pub fn to_openpi_json(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(&NormStatsFile { norm_stats: self.clone() }).expect("serialisable");
        crate::checkpoint::write_atomic(path, text.as_bytes())
    }

    /// lerobot's normaliser step file: `observation.state.{mean,std}`, `action.{mean,std}` (f32 1-D).
    pub fn from_lerobot_safetensors(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| Error::Safetensors { path: path.into(), msg: e.to_string() })?;
        let get = |key: &str| -> Result<Vec<f32>> {
            let v = st.tensor(key).map_err(|_| Error::Config { path: path.into(), msg: format!("missing key `{key}`") })?;
            let t = candle_core::Tensor::from_raw_buffer(v.data(), dtype_of(v.dtype(), path, key)?, v.shape(), &candle_core::Device::Cpu)?;
            Ok(t.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1()?)
        };
        let opt = |key: &str| -> Option<Vec<f32>> { get(key).ok() };
        let s = Self {
            state: Stats {
                mean: get("observation.state.mean")?,
                std: get("observation.state.std")?,
                q01: opt("observation.state.q01"),
                q99: opt("observation.state.q99"),
            },
            actions: Stats { mean: get("action.mean")?, std: get("action.std")?, q01: opt("action.q01"), q99: opt("action.q99") },
        };
        s.check(path)?;
        Ok(s)
    }
}

fn dtype_of(d: safetensors::Dtype, path: &Path, key: &str) -> Result<candle_core::DType> {
    Ok(match d {
        safetensors::Dtype::F32 => candle_core::DType::F32,
        safetensors::Dtype::F64 => candle_core::DType::F64,
        safetensors::Dtype::BF16 => candle_core::DType::BF16,
        safetensors::Dtype::F16 => candle_core::DType::F16,
        other => return Err(Error::Dtype { path: path.into(), key: key.into(), dtype: format!("{other:?}") }),
    })
}

/// `pi0_libero`'s `AbsoluteActions`: actions were trained as deltas of the first `mask.len()` state dims
/// where `mask` is true (6 EEF dims, not the gripper); add the *unnormalised* state back.
pub fn delta_to_absolute(actions: &mut [f32], action_dim: usize, state: &[f32], mask: &[bool]) {
    for chunk in actions.chunks_mut(action_dim) {
        for (i, &m) in mask.iter().enumerate() {
            if m && i < chunk.len() && i < state.len() {
                chunk[i] += state[i];
            }
        }
    }
}
