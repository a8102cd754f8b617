//! Normalisation statistics: openpi `norm_stats.json` (`{"norm_stats": {"state": {mean,std,q01,q99}, "actions": …}}`)
//! and lerobot's normaliser safetensors (`observation.state.mean`, `action.std`, …).
//!
//! Applied exactly as openpi's `transforms.Normalize` / `Unnormalize` do:
//! - z-score (π0): `(x − mean)/(std + 1e-6)` in, `x·(std + 1e-6) + mean` out;
//! - quantile (π0.5): `(x − q01)/(q99 − q01 + 1e-6)·2 − 1` in, the inverse out;
//! - min-max (DPPO's Robomimic wrapper, `robomimic_lowdim.py`): `2·((x − min)/(max − min + 1e-6) − 0.5)` in,
//!   `(y + 1)/2·(max − min) + min` out (DPPO's inverse has no 1e-6); a zero-range dimension maps to −1.
//!
//! Stats *longer* than the value are cut to its width when normalising (old openpi stats were computed on the
//! state padded to 32 dims); when unnormalising a value wider than the stats, the extra dims are treated as
//! mean 0 / std 1 (z-score) or passed through unchanged (quantile).

use crate::error::{Error, Result};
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
    /// DPPO's min-max range (`normalization.npz`: obs_min / obs_max, action_min / action_max).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<Vec<f32>>,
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

/// How values are normalised for the model: π0 uses z-scores, π0.5 quantiles (openpi `use_quantile_norm`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    #[default]
    Zscore,
    Quantile,
    /// DPPO's min-max scaling to [−1, 1] (the Robomimic state policies).
    MinMax,
}

impl NormMode {
    /// openpi's `use_quantile_norm = model_type != PI0`.
    pub fn default_for(cfg: &crate::config::Pi0Config) -> Self {
        if cfg.pi05 {
            NormMode::Quantile
        } else {
            NormMode::Zscore
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            NormMode::Zscore => "zscore",
            NormMode::Quantile => "quantile",
            NormMode::MinMax => "min_max",
        }
    }
}

impl Stats {
    pub fn neutral(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], std: vec![1.0; dim], q01: Some(vec![-1.0; dim]), q99: Some(vec![1.0; dim]), min: None, max: None }
    }

    /// DPPO's statistics of a data set's rows: min and max per dimension, started from 0 as its processing script
    /// does (so every range holds 0), with the mean and std beside them.
    pub fn min_max_of(rows: &[&[f32]], dim: usize) -> Self {
        let mut lo = vec![0f32; dim];
        let mut hi = vec![0f32; dim];
        let mut sum = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for r in rows {
            for (i, &x) in r.iter().take(dim).enumerate() {
                lo[i] = lo[i].min(x);
                hi[i] = hi[i].max(x);
                sum[i] += x as f64;
                sq[i] += (x as f64) * (x as f64);
            }
        }
        let n = rows.len().max(1) as f64;
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std = sq.iter().zip(&sum).map(|(q, s)| ((q / n - (s / n).powi(2)).max(0.0)).sqrt() as f32).collect();
        Self { mean, std, q01: None, q99: None, min: Some(lo), max: Some(hi) }
    }

    fn min_max(&self) -> Result<(&[f32], &[f32])> {
        match (&self.min, &self.max) {
            (Some(lo), Some(hi)) if lo.len() == self.dim() && hi.len() == self.dim() => Ok((lo, hi)),
            (Some(_), Some(_)) => Err(Error::Input(format!("norm stats: min/max do not have the {} dims of mean/std", self.dim()))),
            _ => Err(Error::Input(
                "norm stats have no min/max, which min-max normalisation (DPPO's, the Robomimic state policies) needs: take them from DPPO's normalization.npz or the demonstrations".into(),
            )),
        }
    }
    pub fn dim(&self) -> usize {
        self.mean.len()
    }
    fn quantiles(&self) -> Result<(&[f32], &[f32])> {
        match (&self.q01, &self.q99) {
            (Some(lo), Some(hi)) if lo.len() == self.dim() && hi.len() == self.dim() => Ok((lo, hi)),
            (Some(_), Some(_)) => Err(Error::Input(format!("norm stats: q01/q99 do not have the {} dims of mean/std", self.dim()))),
            _ => Err(Error::Input(
                "norm stats have no q01/q99, which quantile normalisation (π0.5) needs: recompute them (openpi's compute_norm_stats writes both), or normalise with z-scores".into(),
            )),
        }
    }

    /// `x` in model space, the stats cut to `x`'s width. Stats narrower than `x` are an error: the model would
    /// see raw values in the extra dims.
    pub fn normalize(&self, x: &[f32], mode: NormMode) -> Result<Vec<f32>> {
        if x.len() > self.dim() {
            return Err(Error::Input(format!(
                "a value of {} dims does not fit norm stats of {} dims: the stats were computed for another robot; recompute them on the finetuning data",
                x.len(),
                self.dim()
            )));
        }
        Ok(match mode {
            NormMode::Zscore => x.iter().enumerate().map(|(i, &v)| (v - self.mean[i]) / (self.std[i] + EPS)).collect(),
            NormMode::Quantile => {
                let (lo, hi) = self.quantiles()?;
                x.iter().enumerate().map(|(i, &v)| (v - lo[i]) / (hi[i] - lo[i] + EPS) * 2.0 - 1.0).collect()
            }
            NormMode::MinMax => {
                let (lo, hi) = self.min_max()?;
                x.iter().enumerate().map(|(i, &v)| 2.0 * ((v - lo[i]) / (hi[i] - lo[i] + EPS) - 0.5)).collect()
            }
        })
    }

    /// [`Stats::normalize`], then zero-padded to the model's `width`.
    pub fn normalize_padded(&self, x: &[f32], width: usize, mode: NormMode) -> Result<Vec<f32>> {
        if x.len() > width {
            return Err(Error::Input(format!("a value of {} dims does not fit the model's {width}", x.len())));
        }
        let mut out = self.normalize(x, mode)?;
        out.resize(width, 0.0);
        Ok(out)
    }

    /// Back from model space: the stats' dims inverted, the dims beyond them as openpi pads (z-score: mean 0,
    /// std 1; quantile and min-max: unchanged).
    pub fn unnormalize(&self, x: &[f32], mode: NormMode) -> Result<Vec<f32>> {
        let d = self.dim();
        Ok(match mode {
            NormMode::Zscore => x.iter().enumerate().map(|(i, &v)| if i < d { v * (self.std[i] + EPS) + self.mean[i] } else { v * (1.0 + EPS) }).collect(),
            NormMode::Quantile => {
                let (lo, hi) = self.quantiles()?;
                x.iter().enumerate().map(|(i, &v)| if i < d { (v + 1.0) / 2.0 * (hi[i] - lo[i] + EPS) + lo[i] } else { v }).collect()
            }
            NormMode::MinMax => {
                let (lo, hi) = self.min_max()?;
                x.iter().enumerate().map(|(i, &v)| if i < d { (v + 1.0) / 2.0 * (hi[i] - lo[i]) + lo[i] } else { v }).collect()
            }
        })
    }
}

impl NormStats {
    pub fn neutral(state_dim: usize, action_dim: usize) -> Self {
        Self { state: Stats::neutral(state_dim), actions: Stats::neutral(action_dim) }
    }

    /// Every value finite, each series as long as `mean`, `std` ≥ 0, `q01` ≤ `q99`: stats that fail would
    /// turn every observation into NaN (a run at 0 % throughout) or be written as JSON `null`. The error names
    /// `path`, the key and the index.
    pub fn check(&self, path: &Path) -> Result<()> {
        self.check_named(path, ["state", "actions"])
    }

    /// [`NormStats::check`] with the file's own names of the two groups (lerobot: `observation.state`, `action`).
    fn check_named(&self, path: &Path, names: [&str; 2]) -> Result<()> {
        let bad = |msg: String| Error::Config { path: path.into(), msg };
        for (name, s) in [(names[0], &self.state), (names[1], &self.actions)] {
            let series = [
                ("mean", Some(&s.mean)),
                ("std", Some(&s.std)),
                ("q01", s.q01.as_ref()),
                ("q99", s.q99.as_ref()),
                ("min", s.min.as_ref()),
                ("max", s.max.as_ref()),
            ];
            for (key, v) in series.iter().filter_map(|(k, v)| Some((k, (*v)?))) {
                if v.len() != s.mean.len() {
                    return Err(bad(format!("{name}.{key} has {} values, {name}.mean {}", v.len(), s.mean.len())));
                }
                if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                    return Err(bad(format!("{name}.{key}[{i}] = {x} is not a finite number")));
                }
            }
            if let Some((i, x)) = s.std.iter().enumerate().find(|(_, x)| **x < 0.0) {
                return Err(bad(format!("{name}.std[{i}] = {x} is negative")));
            }
            for (l, h, lo, hi) in [("q01", "q99", &s.q01, &s.q99), ("min", "max", &s.min, &s.max)] {
                if let (Some(lo), Some(hi)) = (lo, hi) {
                    if let Some(i) = (0..lo.len()).find(|&i| lo[i] > hi[i]) {
                        return Err(bad(format!("{name}.{l}[{i}] = {} is above {name}.{h}[{i}] = {}", lo[i], hi[i])));
                    }
                }
            }
        }
        Ok(())
    }

    /// openpi `norm_stats.json`.
    pub fn from_openpi_json(path: &Path) -> Result<Self> {
        let text = crate::fsio::read_text(path, crate::fsio::MAX_TEXT_BYTES)?;
        let f: NormStatsFile = serde_json::from_str(&text).map_err(|e| Error::Config { path: path.into(), msg: e.to_string() })?;
        f.norm_stats.check(path)?;
        Ok(f.norm_stats)
    }

    pub fn to_openpi_json(&self, path: &Path) -> Result<()> {
        // Checked before writing: JSON has no NaN or ±inf, serde would write `null`.
        self.check(path)?;
        let text = serde_json::to_string_pretty(&NormStatsFile { norm_stats: self.clone() }).expect("serialisable");
        crate::fsio::write_atomic(path, text.as_bytes())
    }

    /// lerobot's normaliser step file: `observation.state.{mean,std}`, `action.{mean,std}` (f32 1-D).
    pub fn from_lerobot_safetensors(path: &Path) -> Result<Self> {
        let bytes = crate::fsio::read_regular(path, crate::fsio::MAX_TEXT_BYTES)?;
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
                min: opt("observation.state.min"),
                max: opt("observation.state.max"),
            },
            actions: Stats {
                mean: get("action.mean")?,
                std: get("action.std")?,
                q01: opt("action.q01"),
                q99: opt("action.q99"),
                min: opt("action.min"),
                max: opt("action.max"),
            },
        };
        s.check_named(path, ["observation.state", "action"])?;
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
