//! Random weights for any architecture, and `robofft init`'s checkpoint: config, lerobot-layout weights,
//! a tokenizer the project builds itself, and neutral norm stats.

use crate::checkpoint::{write_checkpoint_dir, CheckpointFiles, ConventionsOut, WeightsOut};
use crate::config::Pi0Config;
use crate::error::Result;
use crate::norm_stats::NormStats;
use crate::tokenizer::PromptTokenizer;
use crate::weights::{expected_tensors, Layout};
use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::collections::HashMap;
use std::path::Path;

/// The (mean, std) of tensor `name`'s Gaussian init: scaled so that activations stay O(1) through the stack;
/// norms and biases get small random values (not zeros/ones) so that tests exercise every parameter's effect.
/// One rule for the CPU init below and for weights drawn on a device (`bench`).
pub fn init_distribution(cfg: &Pi0Config, name: &str, shape: &[usize]) -> (f64, f64) {
    let gemma = name.contains("language_model") || name.contains("gemma_expert");
    if gemma && name.ends_with("norm.weight") {
        (0.0, 0.1) // Gemma RMSNorm: zero-centred scale, used as (1 + w)
    } else if name.contains("layer_norm") || name.contains("post_layernorm") {
        (if name.ends_with(".weight") { 1.0 } else { 0.0 }, 0.1)
    } else if name.ends_with(".bias") {
        (0.0, 0.1)
    } else if name.ends_with("embed_tokens.weight") {
        (0.0, 1.0 / (cfg.paligemma.width as f64).sqrt())
    } else if name.ends_with("position_embedding.weight") {
        (0.0, 0.5)
    } else {
        let fan_in: usize = shape[1..].iter().product();
        (0.0, 1.0 / (fan_in as f64).sqrt())
    }
}

/// Random weights for `cfg` from `seed`, each tensor drawn from its [`init_distribution`].
pub fn random_weights(cfg: &Pi0Config, seed: u64, device: &Device) -> Result<HashMap<String, Tensor>> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut out = HashMap::new();
    for (name, shape) in expected_tensors(cfg)? {
        let n: usize = shape.iter().product();
        let (mean, std) = init_distribution(cfg, &name, &shape);
        let dist = Normal::new(mean, std).expect("valid normal");
        let v: Vec<f32> = (0..n).map(|_| dist.sample(&mut rng) as f32).collect();
        out.insert(name, Tensor::from_vec(v, shape, device)?);
    }
    Ok(out)
}

/// What `init_checkpoint` holds at its peak: every tensor in f32 (the random weights are all built before the
/// file is written; the write converts 4 M elements at a time), plus 64 MiB for the rest of the process.
/// Exact up to that constant (the real π0: 12.1 GiB estimated, 11.8 GiB peak RSS measured).
pub fn init_bytes(cfg: &Pi0Config) -> f64 {
    4.0 * cfg.approx_parameter_count() + 64.0 * f64::from(1u32 << 20)
}

/// Refuses, before any allocation, an architecture whose weights do not fit the memory available, naming
/// the size field furthest above what fits and its largest fitting value (the others held fixed).
pub fn check_init_memory(cfg: &Pi0Config) -> Result<()> {
    cfg.validate().map_err(|msg| crate::error::Error::Input(format!("architecture: {msg}")))?;
    let Some(avail) = crate::config::available_memory_gib() else { return Ok(()) };
    let (need, avail_bytes) = (init_bytes(cfg), avail * f64::from(1u32 << 30));
    if need <= avail_bytes {
        return Ok(());
    }
    let blame = match cfg.oversized_field(avail_bytes, init_bytes) {
        Some((key, value, fit)) => format!("{key} = {value} is the size to lower: the largest {key} that fits (the others as they are) is {fit}"),
        None => "no single size field brings it within reach".to_string(),
    };
    Err(crate::error::Error::Input(format!(
        "the architecture's {:.3e} parameters need about {} in f32 to initialise, {} is available: {blame}",
        cfg.approx_parameter_count(),
        crate::config::gib(need),
        crate::config::gib(avail_bytes)
    )))
}

/// Writes a complete random-weight checkpoint directory for `cfg`.
/// `replace` (`--force`) allows replacing a checkpoint robofft wrote at `dir`, and nothing else.
pub fn init_checkpoint(dir: &Path, cfg: &Pi0Config, seed: u64, layout: Layout, replace: bool) -> Result<()> {
    init_checkpoint_with(dir, cfg, seed, layout, replace, None)
}

/// [`init_checkpoint`] with the policy's I/O conventions written beside the weights (`robofft init` writes
/// `robofft_policy`'s; the model crate gives them no meaning).
pub fn init_checkpoint_with(dir: &Path, cfg: &Pi0Config, seed: u64, layout: Layout, replace: bool, conventions: Option<ConventionsOut>) -> Result<()> {
    check_init_memory(cfg)?;
    // Refused before the weights are drawn (13 GB for π0), not after; write_checkpoint_dir checks again.
    crate::owned::check_writable(dir, crate::owned::Kind::Checkpoint, replace, "--force", &crate::owned::checkpoint_foreign)?;
    let tensors = random_weights(cfg, seed, &Device::Cpu)?;
    let tok = PromptTokenizer::tiny(cfg.vocab_size)?;
    let stats = NormStats::neutral(cfg.state_dim, cfg.action_dim);
    write_checkpoint_dir(
        dir,
        &CheckpointFiles {
            config: cfg,
            weights: WeightsOut::Tensors(&tensors),
            layout,
            dtype: DType::F32,
            tokenizer: Some((tok.file_name(), tok.file_bytes())),
            conventions,
            norm_stats: Some(&stats),
            asset_id: "robofft/random",
            n_action_steps: cfg.action_horizon.min(5),
        },
        replace,
    )
}
