//! The Robomimic state MLP's architecture (ReinFlow's `FlowMLP`, which is DPPO's `DiffusionMLP` with a flow time in
//! place of a denoising index): its config as a bundle records it, its tensor names and its initialisation, and
//! the bundle directory it travels in. One bundle type carries both families of the network: the flow policy
//! (`robofft_flow_mlp`) and the DDPM policy (`robofft_diffusion_mlp`, with its `diffusion` settings and, once
//! finetuned, the frozen pretrained copy under `base.`). The networks themselves are the RL crate's
//! (`robofft_rl::policies::{flow_mlp, diffusion_mlp}`); this crate holds what loading and writing a bundle needs.

use crate::error::{Error, Result};
use crate::norm_stats::NormStats;
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_distr::{Distribution, Uniform};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn ensure(ok: bool, msg: impl FnOnce() -> String) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(Error::Input(msg()))
    }
}

/// The activation of the residual blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Relu,
    Mish,
}

/// The architecture, as the bundle's config records it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowMlpConfig {
    /// Width of the (normalised) state it reads (Robomimic: 19 / 23 / 23 / 59).
    pub obs_dim: usize,
    /// Ta: actions per chunk (Robomimic: 4; Transport 8).
    pub action_horizon: usize,
    /// Da (Robomimic: 7; Transport 14).
    pub action_dim: usize,
    /// Sinusoidal time features and the time embedding's width (ReinFlow's time_dim).
    pub time_dim: usize,
    /// Width of the residual MLP (mlp_dims' entries).
    pub width: usize,
    /// Pre-activation residual blocks (ReinFlow's [1024]×3 is 1).
    pub blocks: usize,
    pub activation: Activation,
    /// DPPO's `cond_mlp_dims`: an encoder the state passes through before it joins the chunk and the time
    /// embedding — Linear → activation → … → Linear, no activation after the last (its Square config's
    /// [512, 64]). Empty, the default (every other DPPO task, ReinFlow's networks): the state enters as it is.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cond_mlp: Vec<usize>,
}

/// Tensor names, under `flow_mlp.`.
pub const ROOT: &str = "flow_mlp";

impl FlowMlpConfig {
    /// ReinFlow's Robomimic FlowMLP for a task of these widths.
    pub fn reinflow(obs_dim: usize, action_horizon: usize, action_dim: usize) -> Self {
        Self { obs_dim, action_horizon, action_dim, time_dim: 32, width: 1024, blocks: 1, activation: Activation::Relu, cond_mlp: vec![] }
    }

    /// The width of the state as the MLP's input layer reads it (after the encoder, where there is one).
    pub fn cond_width(&self) -> usize {
        self.cond_mlp.last().copied().unwrap_or(self.obs_dim)
    }

    pub fn chunk(&self) -> usize {
        self.action_horizon * self.action_dim
    }

    /// (name, in, out) of every linear layer, in forward order.
    pub fn layers(&self) -> Vec<(String, usize, usize)> {
        let (t, w) = (self.time_dim, self.width);
        let mut l = vec![("time.0".to_string(), t, 2 * t), ("time.1".to_string(), 2 * t, t)];
        let mut from = self.obs_dim;
        for (i, &to) in self.cond_mlp.iter().enumerate() {
            l.push((format!("cond.{i}"), from, to));
            from = to;
        }
        l.push(("input".to_string(), self.chunk() + t + self.cond_width(), w));
        for b in 0..self.blocks {
            l.push((format!("block.{b}.l1"), w, w));
            l.push((format!("block.{b}.l2"), w, w));
        }
        l.push(("output".to_string(), w, self.chunk()));
        l
    }

    pub fn validate(&self) -> Result<()> {
        ensure(self.obs_dim > 0 && self.action_horizon > 0 && self.action_dim > 0 && self.width > 0 && !self.cond_mlp.contains(&0), || {
            format!("flow MLP: every size must be ≥ 1, got {self:?}")
        })?;
        ensure(self.time_dim >= 4 && self.time_dim.is_multiple_of(2), || format!("flow MLP: time_dim = {} must be even and ≥ 4", self.time_dim))?;
        Ok(())
    }

    /// Weights initialised as PyTorch's `nn.Linear` does (U(±1/√fan_in) for weight and bias), from `seed`.
    pub fn random_params(&self, seed: u64, device: &Device) -> Result<crate::Params> {
        self.validate()?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut tensors = HashMap::new();
        for (name, fan_in, fan_out) in self.layers() {
            let bound = (1.0 / fan_in as f64).sqrt() as f32;
            let u = Uniform::new(-bound, bound).expect("a finite bound");
            let w: Vec<f32> = (0..fan_in * fan_out).map(|_| u.sample(&mut rng)).collect();
            let b: Vec<f32> = (0..fan_out).map(|_| u.sample(&mut rng)).collect();
            tensors.insert(format!("{ROOT}.{name}.weight"), Tensor::from_vec(w, (fan_out, fan_in), device)?);
            tensors.insert(format!("{ROOT}.{name}.bias"), Tensor::from_vec(b, fan_out, device)?);
        }
        Ok(crate::Params::new(tensors))
    }

    /// Multiply-adds of one velocity evaluation of one chunk (the benchmark's FLOP ratio counts 2 per MAC).
    pub fn macs_per_velocity(&self) -> usize {
        self.layers().iter().map(|(_, i, o)| i * o).sum()
    }
}

// ---- the bundle ------------------------------------------------------------------------------------------------

/// `config.json`'s `type` of a flow MLP bundle.
pub const BUNDLE_TYPE: &str = "robofft_flow_mlp";
/// `config.json`'s `type` of a diffusion MLP bundle (the same network, ε at denoising indices).
pub const DIFFUSION_BUNDLE_TYPE: &str = "robofft_diffusion_mlp";
/// Prefix of the frozen pretrained network of a finetuned diffusion policy (DPPO's `actor`, which runs the
/// denoising steps k ≥ K); the tensors without it are the finetuned one (`actor_ft`).
pub const BASE_PREFIX: &str = "base.";
/// Where its normalisation statistics are (openpi's `norm_stats.json` format, with DPPO's min / max).
pub const NORM_STATS: &str = "assets/robofft/norm_stats.json";
/// The most bytes a flow MLP's weights file may have (ReinFlow's largest state network is ~9 MB in f32).
const MAX_WEIGHTS_BYTES: u64 = 1 << 30;

/// A flow MLP bundle's `config.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleConfig {
    /// [`BUNDLE_TYPE`].
    #[serde(rename = "type")]
    pub kind: String,
    pub architecture: FlowMlpConfig,
    /// Actions executed per policy call (Robomimic: DPPO's act_steps).
    pub n_action_steps: usize,
    /// How observations and actions are normalised ([`crate::norm_stats::NormMode`]; DPPO's min-max).
    pub normalization: crate::norm_stats::NormMode,
    /// What the policy was made for, e.g. `{"kind": "robomimic", "task": "lift"}` (checked against a run's env).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env: Option<serde_json::Value>,
    /// The DDPM settings of a diffusion MLP bundle (present exactly when `type` is [`DIFFUSION_BUNDLE_TYPE`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diffusion: Option<crate::ddpm::DiffusionConfig>,
}

impl BundleConfig {
    /// The `type` a bundle of this family says.
    pub fn bundle_type(&self) -> &'static str {
        if self.diffusion.is_some() {
            DIFFUSION_BUNDLE_TYPE
        } else {
            BUNDLE_TYPE
        }
    }

    /// For messages: "flow MLP" or "diffusion MLP".
    pub fn family_name(&self) -> &'static str {
        if self.diffusion.is_some() {
            "diffusion MLP"
        } else {
            "flow MLP"
        }
    }
}

/// The family a bundle directory holds when it is not π0's (`config.json`'s `type`), for messages; `None` for a
/// π0 / π0.5 bundle (or a directory without a readable config, which the π0 reader then names).
pub fn non_pi0_family(dir: &Path) -> Result<Option<&'static str>> {
    let path = dir.join("config.json");
    if !path.is_file() {
        return Ok(None);
    }
    // A config that does not read or parse is the π0 reader's to name, with its own words for each problem.
    let Ok(text) = crate::fsio::read_text(&path, crate::fsio::MAX_TEXT_BYTES) else { return Ok(None) };
    let Ok(value) = serde_json::from_str::<serde_json::Value>(&text) else { return Ok(None) };
    Ok(match value.get("type").and_then(|t| t.as_str()) {
        Some(BUNDLE_TYPE) => Some("flow MLP policy (robofft_flow_mlp)"),
        Some(DIFFUSION_BUNDLE_TYPE) => Some("diffusion MLP policy (robofft_diffusion_mlp)"),
        _ => None,
    })
}

/// An opened flow MLP bundle: its config and statistics; the weights stay on disk until [`FlowMlpBundle::load`].
#[derive(Debug, Clone)]
pub struct FlowMlpBundle {
    pub dir: PathBuf,
    pub config: BundleConfig,
    pub norm: NormStats,
    pub weights_path: PathBuf,
}

impl FlowMlpBundle {
    /// The bundle in `dir`: its config (checked), its normalisation statistics (of the policy's widths).
    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join("config.json");
        let text = crate::fsio::read_text(&path, crate::fsio::MAX_TEXT_BYTES)?;
        let config: BundleConfig = serde_json::from_str(&text).map_err(|e| Error::Config { path: path.clone(), msg: e.to_string() })?;
        let bad = |msg: String| Error::Config { path: path.clone(), msg };
        if config.kind != config.bundle_type() {
            return Err(bad(match config.kind.as_str() {
                DIFFUSION_BUNDLE_TYPE => format!("type = {DIFFUSION_BUNDLE_TYPE:?} needs the `diffusion` settings (denoising_steps, ft_denoising_steps)"),
                BUNDLE_TYPE => format!("type = {BUNDLE_TYPE:?} is a flow policy, which has no `diffusion` settings"),
                other => format!("type = {other:?}; a state MLP bundle says {BUNDLE_TYPE:?} or {DIFFUSION_BUNDLE_TYPE:?}"),
            }));
        }
        config.architecture.validate().map_err(|e| bad(e.to_string()))?;
        if let Some(d) = &config.diffusion {
            d.validate().map_err(|e| bad(e.to_string()))?;
        }
        let a = &config.architecture;
        if config.n_action_steps == 0 || config.n_action_steps > a.action_horizon {
            return Err(bad(format!("n_action_steps = {} is out of range (1 to the action horizon, {})", config.n_action_steps, a.action_horizon)));
        }
        let norm_path = dir.join(NORM_STATS);
        let norm = NormStats::from_openpi_json(&norm_path)?;
        for (what, got, want) in [("state", norm.state.dim(), a.obs_dim), ("actions", norm.actions.dim(), a.action_dim)] {
            if got != want {
                return Err(Error::Config { path: norm_path, msg: format!("{what} statistics have {got} dims, the policy's {what} {want}") });
            }
        }
        // Every value the policy will normalise with must be there now, not at its first observation.
        let mode = config.normalization;
        norm.state
            .normalize(&vec![0.0; a.obs_dim], mode)
            .and_then(|_| norm.actions.unnormalize(&vec![0.0; a.action_dim], mode))
            .map_err(|e| Error::Config { path: norm_path.clone(), msg: format!("normalisation {}: {e}", mode.name()) })?;
        let weights_path = dir.join("model.safetensors");
        Ok(Self { dir: dir.into(), config, norm, weights_path })
    }

    /// The weights, every tensor of the architecture with its shape and nothing else, finite; a diffusion bundle
    /// may hold the frozen pretrained copy beside them (all of its tensors under [`BASE_PREFIX`], or none).
    pub fn load(&self, device: &Device) -> Result<crate::Params> {
        let bytes = crate::fsio::read_regular(&self.weights_path, MAX_WEIGHTS_BYTES)?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| Error::Safetensors { path: self.weights_path.clone(), msg: e.to_string() })?;
        let bad = |msg: String| Error::Config { path: self.weights_path.clone(), msg };
        let mut want: HashMap<String, Vec<usize>> = HashMap::new();
        for (name, i, o) in self.config.architecture.layers() {
            want.insert(format!("{ROOT}.{name}.weight"), vec![o, i]);
            want.insert(format!("{ROOT}.{name}.bias"), vec![o]);
        }
        let mut base_want: HashMap<String, Vec<usize>> = match self.config.diffusion {
            Some(_) => want.iter().map(|(n, s)| (format!("{BASE_PREFIX}{n}"), s.clone())).collect(),
            None => HashMap::new(),
        };
        let family = self.config.family_name();
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            let shape = want
                .remove(&name)
                .or_else(|| base_want.remove(&name))
                .ok_or_else(|| bad(format!("`{name}` is no tensor of this {family} ({:?})", self.config.architecture)))?;
            if view.shape() != shape.as_slice() || view.dtype() != safetensors::Dtype::F32 {
                return Err(bad(format!("`{name}` is {:?} {:?}, the architecture's is F32 {shape:?}", view.dtype(), view.shape())));
            }
            let t = Tensor::from_raw_buffer(view.data(), candle_core::DType::F32, &shape, device)?;
            if !crate::params::all_finite(&t)? {
                return Err(bad(format!("`{name}` holds a non-finite value")));
            }
            tensors.insert(name, t);
        }
        if let Some(missing) = want.keys().min() {
            return Err(bad(format!("`{missing}` is missing ({} tensors of the architecture are)", want.len())));
        }
        let base_total = self.config.architecture.layers().len() * 2;
        if let Some(missing) = base_want.keys().min().filter(|_| base_want.len() < base_total) {
            return Err(bad(format!("`{missing}` is missing: the frozen pretrained copy ({BASE_PREFIX}…) is kept whole or not at all")));
        }
        Ok(crate::Params::new(tensors))
    }
}

/// Writes a flow MLP bundle whole (`write_bundle_dir`: a marked scratch directory renamed into place; `replace`
/// only a bundle robofft wrote). Refuses non-finite weights: a NaN is never saved.
pub fn write_bundle(dir: &Path, config: &BundleConfig, tensors: &HashMap<String, Tensor>, norm: &NormStats, replace: bool) -> Result<()> {
    for (name, t) in tensors {
        if !crate::params::all_finite(t)? {
            return Err(Error::Input(format!("not writing {}: tensor `{name}` holds a non-finite value", dir.display())));
        }
    }
    let json = serde_json::to_string_pretty(config).expect("serialisable");
    crate::checkpoint::write_bundle_dir(dir, replace, &[], &|tmp| {
        crate::weights::save(tensors, &tmp.join("model.safetensors"), crate::weights::Layout::OpenpiConverted, candle_core::DType::F32)?;
        let assets = tmp.join(NORM_STATS);
        let parent = assets.parent().expect("a parent");
        std::fs::create_dir_all(parent).map_err(|io| Error::Io { path: parent.into(), io })?;
        norm.to_openpi_json(&assets)?;
        crate::fsio::write_atomic(&tmp.join("config.json"), json.as_bytes())
    })
}
