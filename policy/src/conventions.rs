//! A policy's I/O conventions — what the weights alone do not say about its inputs and outputs: openpi's
//! `use_quantile_norm` and `extra_delta_transform` (`DeltaActions` / `AbsoluteActions` with a mask). They are
//! kept beside the weights as `robofft_io.json` (what openpi keeps in its training config); a checkpoint
//! without one gets its source's convention (openpi's and RLinf's LIBERO checkpoints are told apart by their
//! norm stats' asset).

use anyhow::Result;
use robofft_model::checkpoint::{is_openpi_libero_asset, Checkpoint, ConventionsOut};
use robofft_model::norm_stats::NormMode;
use robofft_model::weights::Layout;
use robofft_model::Pi0Config;
use std::path::Path;

/// The file robofft keeps the policy's I/O conventions in.
pub const IO_FILE: &str = "robofft_io.json";

/// `robofft_io.json`: each setting optional (a missing one takes the source's convention).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IoSettings {
    /// `zscore` (π0) or `quantile` (π0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normalization: Option<NormMode>,
    /// Action dims trained relative to the state (openpi `make_bool_mask(6, -1)` for `pi0_libero`): the
    /// model's action is the delta, the state is added back before the env step. Empty = absolute actions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta_action_mask: Option<Vec<bool>>,
}

impl IoSettings {
    /// The file's bytes, as written beside the weights.
    pub fn to_bytes(&self) -> Vec<u8> {
        serde_json::to_string_pretty(self).expect("serialisable").into_bytes()
    }
}

/// The settings in force for a checkpoint and where each came from.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedIo {
    pub normalization: NormMode,
    pub delta_action_mask: Vec<bool>,
    /// Why each setting (and, for openpi's converted π0.5, the architecture read from the weights), for logs.
    pub why: String,
}

/// The mask of a `delta_actions = true|false` setting: openpi's LIBERO mask, or none.
pub fn delta_mask(on: bool) -> Vec<bool> {
    if on {
        libero_delta_mask()
    } else {
        vec![]
    }
}

/// openpi's `make_bool_mask(6, -1)`: the 6 EEF dims relative, the gripper absolute.
pub fn libero_delta_mask() -> Vec<bool> {
    let mut m = vec![true; 6];
    m.push(false);
    m
}

/// `dims 0–5 relative to the state` or `none`.
pub fn mask_name(mask: &[bool]) -> String {
    let dims: Vec<String> = mask.iter().enumerate().filter(|(_, &m)| m).map(|(i, _)| i.to_string()).collect();
    if dims.is_empty() {
        "none".into()
    } else {
        format!("dims {} relative to the state", dims.join(","))
    }
}

impl ResolvedIo {
    /// The conventions of an opened checkpoint: [`ResolvedIo::resolve`] of its directory and norm stats, with
    /// how its architecture was read (openpi's converter writes no `pi05`) in front of the reasons.
    pub fn of(ck: &Checkpoint) -> Result<Self> {
        let mut io = Self::resolve(&ck.dir, ck.norm_stats.as_ref().map(|(p, _)| p.as_path()), &ck.config)?;
        if let Some(d) = &ck.detected {
            io.why = format!("{d}; {}", io.why);
        }
        Ok(io)
    }

    /// `robofft_io.json` when present; otherwise the source's convention: openpi's and RLinf's π0 LIBERO
    /// checkpoints (norm stats under `physical-intelligence/libero`, openpi's `pi0_libero` asset) were trained
    /// with `extra_delta_transform`, their π0.5 ones (`pi05_libero`) and every other source (lerobot, robofft)
    /// with absolute actions; z-scores for π0, quantiles for π0.5 (openpi's `use_quantile_norm`).
    pub fn resolve(dir: &Path, norm_stats: Option<&Path>, cfg: &Pi0Config) -> Result<Self> {
        let file = dir.join(IO_FILE);
        let set: Option<IoSettings> = if file.is_file() {
            let text = robofft_model::fsio::read_text(&file, robofft_model::fsio::MAX_TEXT_BYTES)?;
            Some(serde_json::from_str(&text).map_err(|e| robofft_model::error::Error::Config { path: file.clone(), msg: e.to_string() })?)
        } else {
            None
        };
        let openpi_libero = norm_stats.is_some_and(is_openpi_libero_asset);
        let (delta, why_delta) = match set.as_ref().and_then(|s| s.delta_action_mask.clone()) {
            Some(m) => (m, format!("from {IO_FILE}")),
            None if openpi_libero && !cfg.pi05 => {
                (libero_delta_mask(), "openpi's pi0_libero convention (its norm stats are physical-intelligence/libero's)".into())
            }
            None if openpi_libero => (vec![], "openpi's pi05_libero convention (extra_delta_transform off)".into()),
            None => (vec![], "absolute actions (no robofft_io.json, not an openpi LIBERO asset)".into()),
        };
        let (norm, why_norm) = match set.as_ref().and_then(|s| s.normalization) {
            Some(n) => (n, format!("from {IO_FILE}")),
            None => (NormMode::default_for(cfg), format!("{}'s default", cfg.variant_name())),
        };
        let why = format!("normalisation {} ({why_norm}); delta actions: {} ({why_delta})", norm.name(), mask_name(&delta));
        Ok(Self { normalization: norm, delta_action_mask: delta, why })
    }

    pub fn settings(&self) -> IoSettings {
        IoSettings { normalization: Some(self.normalization), delta_action_mask: Some(self.delta_action_mask.clone()) }
    }
}

/// What a checkpoint writer puts beside the weights for `settings` (whose `bytes` are `settings.to_bytes()`):
/// `robofft_io.json`, and the values lerobot's processor files state (a missing one: the variant's
/// normalisation, absolute actions).
pub fn conventions_out<'a>(settings: &'a IoSettings, bytes: &'a [u8], cfg: &Pi0Config) -> ConventionsOut<'a> {
    ConventionsOut {
        file: (IO_FILE, bytes),
        normalization: settings.normalization.unwrap_or_else(|| NormMode::default_for(cfg)),
        delta_action_mask: settings.delta_action_mask.as_deref().unwrap_or(&[]),
    }
}

/// `robofft init`: a random-weight checkpoint (the model crate's) with its conventions — the variant's
/// normalisation, absolute actions — in `robofft_io.json`.
pub fn init_checkpoint(dir: &Path, cfg: &Pi0Config, seed: u64, layout: Layout, replace: bool) -> Result<()> {
    let settings = IoSettings { normalization: Some(NormMode::default_for(cfg)), delta_action_mask: Some(vec![]) };
    let bytes = settings.to_bytes();
    Ok(robofft_model::init::init_checkpoint_with(dir, cfg, seed, layout, replace, Some(conventions_out(&settings, &bytes, cfg)))?)
}
