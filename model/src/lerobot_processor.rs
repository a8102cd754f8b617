//! lerobot 0.6.1's processor pipelines beside the weights (`policy_preprocessor.json`,
//! `policy_postprocessor.json` and their normaliser state files): what `PI0Policy` / `PI05Policy` users load
//! with `PolicyProcessorPipeline.from_pretrained`. The step lists are lerobot's `make_pi0_pre_post_processors`
//! and `make_pi05_pre_post_processors` as `save_pretrained` writes them; the statistics and conventions are
//! the checkpoint's: its norm stats, z-scores or quantiles, and its delta-action mask as lerobot's
//! relative/absolute action steps.

use crate::config::{Pi0Config, CAMERA_NAMES};
use crate::error::{io_err, Result};
use crate::fsio::write_atomic;
use crate::norm_stats::{NormMode, NormStats, Stats};
use serde_json::{json, Value};
use std::path::Path;

pub const PREPROCESSOR: &str = "policy_preprocessor.json";
pub const POSTPROCESSOR: &str = "policy_postprocessor.json";

/// lerobot's relative-action step builds its mask from action names and the joints it keeps absolute; robofft's
/// mask (absolute beyond its length) is spelled the same way over every action dim.
fn relative_actions_config(delta_mask: &[bool], action_dim: usize) -> Value {
    if !delta_mask.iter().any(|&m| m) {
        return json!({"enabled": false, "exclude_joints": ["gripper"], "action_names": null});
    }
    let names: Vec<String> = (0..action_dim).map(|i| if delta_mask.get(i) == Some(&true) { format!("joint_{i}") } else { format!("absolute_{i}") }).collect();
    json!({"enabled": true, "exclude_joints": ["absolute"], "action_names": names})
}

fn stats_tensors(prefix: &str, s: &Stats, out: &mut Vec<(String, Vec<f32>)>) {
    out.push((format!("{prefix}.mean"), s.mean.clone()));
    out.push((format!("{prefix}.std"), s.std.clone()));
    if let (Some(lo), Some(hi)) = (&s.q01, &s.q99) {
        out.push((format!("{prefix}.q01"), lo.clone()));
        out.push((format!("{prefix}.q99"), hi.clone()));
    }
    if let (Some(lo), Some(hi)) = (&s.min, &s.max) {
        out.push((format!("{prefix}.min"), lo.clone()));
        out.push((format!("{prefix}.max"), hi.clone()));
    }
}

/// The normaliser's state file: `observation.state.{mean,std,q01,q99,min,max}` (those it has) and `action.…`, f32.
fn write_stats(path: &Path, stats: &NormStats) -> Result<()> {
    let mut named = Vec::new();
    stats_tensors("observation.state", &stats.state, &mut named);
    stats_tensors("action", &stats.actions, &mut named);
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let mut header = serde_json::Map::new();
    let mut offset = 0;
    for (name, v) in &named {
        header.insert(name.clone(), json!({"dtype": "F32", "shape": [v.len()], "data_offsets": [offset, offset + 4 * v.len()]}));
        offset += 4 * v.len();
    }
    let mut h = serde_json::to_vec(&Value::Object(header)).expect("serialisable");
    while !(8 + h.len()).is_multiple_of(8) {
        h.push(b' ');
    }
    let mut bytes = (h.len() as u64).to_le_bytes().to_vec();
    bytes.extend(h);
    for (_, v) in &named {
        bytes.extend(v.iter().flat_map(|x| x.to_le_bytes()));
    }
    write_atomic(path, &bytes)
}

/// Writes lerobot's pre- and post-processor files into `dir`.
pub fn write(dir: &Path, cfg: &Pi0Config, stats: &NormStats, mode: NormMode, delta_mask: &[bool]) -> Result<()> {
    let s = cfg.vision.image_size;
    let mut features = serde_json::Map::new();
    for cam in CAMERA_NAMES.iter().take(cfg.num_cameras) {
        features.insert(format!("observation.images.{cam}"), json!({"type": "VISUAL", "shape": [3, s, s]}));
    }
    features.insert("observation.state".into(), json!({"type": "STATE", "shape": [cfg.state_dim]}));
    features.insert("action".into(), json!({"type": "ACTION", "shape": [cfg.action_dim]}));
    let norm = match mode {
        NormMode::Quantile => "QUANTILES",
        NormMode::MinMax => "MIN_MAX",
        NormMode::Zscore => "MEAN_STD",
    };
    let norm_map = json!({"VISUAL": "IDENTITY", "STATE": norm, "ACTION": norm});
    let device = json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}});
    let tokenizer = json!({"registry_name": "tokenizer_processor", "config": {"max_length": cfg.max_token_len, "task_key": "task", "padding_side": "right", "padding": "max_length", "truncation": true, "tokenizer_name": "google/paligemma-3b-pt-224"}});
    let relative = json!({"registry_name": "relative_actions_processor", "config": relative_actions_config(delta_mask, cfg.action_dim)});
    let head =
        [json!({"registry_name": "rename_observations_processor", "config": {"rename_map": {}}}), json!({"registry_name": "to_batch_processor", "config": {}})];
    // π0: newline step and tokenizer before the normaliser; π0.5: the normaliser first, because its prompt
    // carries the normalised state.
    let mut steps: Vec<Value> = head.to_vec();
    let normalizer_index = if cfg.pi05 { steps.len() + 1 } else { steps.len() + 4 };
    let normalizer_file = format!("policy_preprocessor_step_{normalizer_index}_normalizer_processor.safetensors");
    let normalizer =
        json!({"registry_name": "normalizer_processor", "config": {"eps": 1e-8, "features": features, "norm_map": norm_map}, "state_file": normalizer_file});
    if cfg.pi05 {
        steps.extend([relative, normalizer, json!({"registry_name": "pi05_prepare_state_tokenizer_processor_step", "config": {}}), tokenizer, device.clone()]);
    } else {
        steps.extend([json!({"registry_name": "pi0_new_line_processor", "config": {}}), tokenizer, device.clone(), relative, normalizer]);
    }
    debug_assert_eq!(steps[normalizer_index]["registry_name"], "normalizer_processor");
    let post_file = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
    let post = json!({"name": "policy_postprocessor", "steps": [
        {"registry_name": "unnormalizer_processor", "config": {"eps": 1e-8, "features": {"action": features["action"]}, "norm_map": norm_map}, "state_file": post_file},
        {"registry_name": "absolute_actions_processor", "config": {"enabled": delta_mask.iter().any(|&m| m)}},
        device,
    ]});
    let pre = json!({"name": "policy_preprocessor", "steps": steps});
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    write_stats(&dir.join(&normalizer_file), stats)?;
    write_stats(&dir.join(post_file), stats)?;
    write_atomic(&dir.join(PREPROCESSOR), serde_json::to_string_pretty(&pre).expect("serialisable").as_bytes())?;
    write_atomic(&dir.join(POSTPROCESSOR), serde_json::to_string_pretty(&post).expect("serialisable").as_bytes())
}
