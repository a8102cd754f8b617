//! What a finetuning run will hold at its peak, estimated from its config before any work starts, and the
//! refusal of a run that cannot fit, naming the setting to lower and the largest value of it that fits.
//!
//! The estimate is a floor, not a ceiling: it counts what must be resident — the weights, each trainable
//! tensor's master, θ_old copy, gradient and two AdamW moments (20 B per trainable parameter, the value and
//! noise heads likewise), the rollout buffer (each chunk sample's model-input images, f32 at the model's resolution, its actions, chain
//! states and Monte-Carlo draws, and its prefix KV cache under `rl.update.prefix_cache = "reuse"`, at least one
//! chunk per episode), and the larger of the rollout's batched
//! inference (`Pi0Config::inference_bytes_per_observation` per environment) and one micro-batch of the update
//! (its prefixes, and its `micro_batch × n_mc` suffix rows at the activation count of each layer × 2.0, what
//! candle keeps per saved float: 1.58 measured at `mid`, about 2.2 at `tiny`; see BENCHMARKS.md "Memory").
//! Allocator slack, the environments' own memory and Python are not in it, so a run it admits may need about
//! 1.1–1.3× more (the real π0 expert-scope smoke run of `scripts/bench_real_size.sh`: 19.1 GiB estimated, 19.4 GiB peak RSS
//! measured, 19.7 on resume), while
//! a run it refuses cannot fit. Refusing only what surely does not fit is the point: it must never stop a
//! run that works today.

use crate::config::{Algorithm, PrefixCacheMode, RlConfig, TrainScope};
use robofft_model::config::{available_memory_gib, gib, largest_fitting, GemmaConfig};
use robofft_model::Pi0Config;

/// Bytes per trainable parameter: f32 master, θ_old snapshot, gradient, AdamW m and v.
const TRAINABLE_BYTES: f64 = 20.0;
/// Bytes candle keeps per float a layer saves for backward (measured/count, rounded up from mid's 1.58).
const SAVED_FACTOR: f64 = 2.0;

/// One run's estimated peak, by part (bytes).
#[derive(Debug, Clone, Default)]
pub struct Estimate {
    /// The model's weights (0 when they are already resident, as in `Trainer::new`).
    pub weights: f64,
    pub trainable: f64,
    pub heads: f64,
    pub buffer: f64,
    pub rollout: f64,
    pub update: f64,
}

impl Estimate {
    pub fn total(&self) -> f64 {
        self.weights + self.trainable + self.heads + self.buffer + self.rollout.max(self.update)
    }
}

/// Floats one Gemma layer saves per token for backward, with `keys` tokens attended (the count of
/// `robofft bench memory`'s projection).
fn saved_floats_per_token_layer(g: &GemmaConfig, keys: f64) -> f64 {
    let (w, m, h, kv, hd) = (g.width as f64, g.mlp_dim as f64, g.num_heads as f64, g.num_kv_heads as f64, g.head_dim as f64);
    6.0 * w + 4.0 * (h + 2.0 * kv) * hd + 2.0 * h * keys + 3.0 * h * hd + 4.0 * w + 4.0 * m
}

fn mlp_params(input: usize, hidden: &[usize]) -> f64 {
    let mut sizes = vec![input as f64];
    sizes.extend(hidden.iter().map(|&h| h as f64));
    sizes.push(1.0);
    sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
}

/// The estimate for `cfg` on `model`. `frozen_bytes_per_param`: what each weight takes resident (4 for f32,
/// about 2 for bf16-stored matrices, 0 when they are loaded already). `chunks_per_episode`: a lower bound on
/// the chunk samples one episode yields (1 when the environment's episode length is not known).
pub fn estimate(cfg: &RlConfig, model: &Pi0Config, frozen_bytes_per_param: f64, chunks_per_episode: usize) -> Estimate {
    let f = |x: usize| x as f64;
    let params = model.approx_parameter_count();
    let shapes = robofft_model::weights::expected_tensors(model).unwrap_or_default();
    let count =
        |pred: &dyn Fn(&str) -> bool| -> f64 { shapes.iter().filter(|(k, _)| pred(k)).map(|(_, s)| s.iter().map(|&d| d as f64).product::<f64>()).sum() };
    let trainable = match cfg.train_scope {
        TrainScope::Full => params,
        TrainScope::Expert => count(&|k| cfg.train_scope.trains(k)),
        TrainScope::Lora => {
            let adapters: f64 =
                cfg.lora.target_weights(model).unwrap_or_default().iter().map(|(_, s)| f(cfg.lora.rank) * s.iter().map(|&d| d as f64).sum::<f64>()).sum();
            adapters + count(&|k| !k.starts_with("paligemma_with_expert."))
        }
    };
    let width = model.action_expert.width;
    let noise_head = if matches!(cfg.algorithm, Algorithm::FlowNoise | Algorithm::Reinflow) {
        mlp_params(width, &[width, width]) + f(width) * f(model.action_dim)
    } else {
        0.0
    };
    let (h, a, k) = (f(model.action_horizon), f(model.action_dim), f(cfg.rollout.denoise_steps));
    // The chain states an objective keeps per sample (its `SampleRecord`): Flow-SDE x_k*, x_k*+1; Flow-Noise the
    // whole chain; the surrogate objectives none, whatever their exploration sampler.
    let chain_states = match cfg.algorithm {
        Algorithm::FlowSde => 2.0,
        Algorithm::FlowNoise | Algorithm::Reinflow | Algorithm::Dppo => k + 1.0,
        Algorithm::Robofft | Algorithm::Fpo | Algorithm::Drwr => 0.0,
    };
    let image = model.vision.image_size as f64;
    // A sample keeps its pre-processed model input (`inputs.rs`): every camera slot's image in f32.
    // `rl.update.prefix_cache = "reuse"` keeps each sample's prefix KV cache (`auto` keeps it only within its
    // budget of the free memory, so it never makes a run fit less).
    let g = &model.paligemma;
    let kept_prefix = if cfg.update.prefix_cache == PrefixCacheMode::Reuse && !cfg.prefix_trains() {
        2.0 * f(g.depth) * f(g.num_kv_heads) * f(model.prefix_len()) * f(g.head_dim) * f(cfg.update.prefix_cache_dtype.dtype().size_in_bytes())
    } else {
        0.0
    };
    let per_sample = 4.0 * f(model.num_cameras) * 3.0 * image * image
        + 4.0 * (f(model.state_dim) + h * a * (1.0 + chain_states))
        + 4.0 * f(cfg.surrogate.n_mc) * (h * a + 3.0)
        + kept_prefix
        + 256.0;
    let episodes = f(cfg.rollout.num_envs) * f(cfg.rollout.episodes_per_env);
    let samples = episodes * f(chunks_per_episode.max(1));
    let per_obs = model.inference_bytes_per_observation();
    // The update's micro-batch holds at most as many chunk samples as the iteration has.
    let micro = f(cfg.ppo.micro_batch_size).min(samples);
    let (t, s) = (f(model.prefix_len()), f(model.suffix_len()));
    let row = 4.0 * SAVED_FACTOR * f(model.action_expert.depth) * s * saved_floats_per_token_layer(&model.action_expert, t + s);
    let prefix = if cfg.prefix_trains() {
        let v = &model.vision;
        let p = f(v.num_patches());
        let vision = f(v.depth) * f(model.num_cameras) * p * (12.0 * f(v.width) + 2.0 * f(v.num_heads) * p + 4.0 * f(v.mlp_dim));
        4.0 * SAVED_FACTOR * (f(model.paligemma.depth) * t * saved_floats_per_token_layer(&model.paligemma, t) + vision)
    } else {
        per_obs
    };
    Estimate {
        weights: frozen_bytes_per_param * params,
        trainable: TRAINABLE_BYTES * trainable,
        heads: TRAINABLE_BYTES * (mlp_params(width, &cfg.critic.hidden) + noise_head),
        buffer: samples * per_sample,
        rollout: f(cfg.rollout.num_envs) * per_obs,
        update: micro * (prefix + f(cfg.surrogate.n_mc) * row),
    }
}

/// The size-like settings the refusal searches, each with a setter.
const KEYS: &[&str] = &["rollout.num_envs", "rollout.episodes_per_env", "surrogate.n_mc", "ppo.micro_batch_size", "critic.hidden"];

fn value_of(cfg: &RlConfig, key: &str) -> usize {
    match key {
        "rollout.num_envs" => cfg.rollout.num_envs,
        "rollout.episodes_per_env" => cfg.rollout.episodes_per_env,
        "surrogate.n_mc" => cfg.surrogate.n_mc,
        "ppo.micro_batch_size" => cfg.ppo.micro_batch_size,
        "critic.hidden" => cfg.critic.hidden.iter().copied().max().unwrap_or(0),
        _ => 0,
    }
}

fn with_value(cfg: &RlConfig, key: &str, v: usize) -> RlConfig {
    let mut c = cfg.clone();
    match key {
        "rollout.num_envs" => c.rollout.num_envs = v,
        "rollout.episodes_per_env" => c.rollout.episodes_per_env = v,
        "surrogate.n_mc" => c.surrogate.n_mc = v,
        "ppo.micro_batch_size" => c.ppo.micro_batch_size = v,
        // A list of widths: every width clamped at `v`.
        "critic.hidden" => c.critic.hidden.iter_mut().for_each(|h| *h = (*h).min(v)),
        _ => {}
    }
    c
}

/// Refuses a run whose estimate exceeds the memory available (`available_memory_gib`: `MemAvailable`,
/// capped by `ROBOFFT_MEMORY_GIB`), naming the setting furthest above what fits, its value, the estimate,
/// the memory available and the largest value that fits with the other settings as they are.
pub fn check(cfg: &RlConfig, model: &Pi0Config, frozen_bytes_per_param: f64, chunks_per_episode: usize) -> Result<(), String> {
    let Some(avail) = available_memory_gib() else { return Ok(()) };
    check_against(cfg, model, frozen_bytes_per_param, chunks_per_episode, avail * f64::from(1u32 << 30))
}

/// [`check`] against `avail` bytes.
fn check_against(cfg: &RlConfig, model: &Pi0Config, frozen_bytes_per_param: f64, chunks_per_episode: usize, avail: f64) -> Result<(), String> {
    let est = estimate(cfg, model, frozen_bytes_per_param, chunks_per_episode);
    if est.total() <= avail {
        return Ok(());
    }
    let bytes = |c: &RlConfig| estimate(c, model, frozen_bytes_per_param, chunks_per_episode).total();
    // Every setting that alone brings the run within reach, the one furthest above its fit first.
    let mut fixes: Vec<(f64, String)> = Vec::new();
    for &key in KEYS {
        let value = value_of(cfg, key);
        if let Some(fit) = largest_fitting(value, |x| bytes(&with_value(cfg, key, x)) <= avail) {
            let text = if key == "critic.hidden" {
                format!(
                    "rl.critic.hidden = {:?} (the largest widths that fit: {fit}, rl.critic.hidden = {:?})",
                    cfg.critic.hidden,
                    with_value(cfg, key, fit).critic.hidden
                )
            } else {
                format!("rl.{key} = {value} (the largest that fits: {fit})")
            };
            fixes.push((value as f64 / fit as f64, text));
        }
    }
    fixes.sort_by(|a, b| b.0.total_cmp(&a.0));
    let parts = format!(
        "weights {}, trainable state {}, value/noise heads {}, rollout buffer {}, rollout inference {}, update micro-batch {}",
        gib(est.weights),
        gib(est.trainable),
        gib(est.heads),
        gib(est.buffer),
        gib(est.rollout),
        gib(est.update)
    );
    let head = format!("this run needs about {} ({parts}), {} is available", gib(est.total()), gib(avail));
    // A scope that trains the prefix keeps its activations for the backward through the VLM; freezing it drops
    // them (and lets the update reuse the rollout's prefix), which no size setting does.
    let frozen_prefix = cfg.prefix_trains().then(|| {
        let mut c = cfg.clone();
        let key = match cfg.train_scope {
            TrainScope::Lora => {
                c.lora.experts = vec!["action".into()];
                "rl.lora.experts = [\"action\"]"
            }
            _ => {
                c.train_scope = TrainScope::Expert;
                "rl.train_scope = \"expert\""
            }
        };
        (bytes(&c) <= avail).then(|| format!("{key} (the prefix frozen: about {})", gib(bytes(&c))))
    });
    let frozen_prefix = frozen_prefix.flatten();
    Err(match (fixes.is_empty(), frozen_prefix) {
        (true, None) => format!(
            "{head}, and no rl setting brings it within reach: the model itself is too large for this machine (policy.precision = \"bf16\" halves the weights)"
        ),
        (true, Some(f)) => format!("{head}; no size setting brings it within reach, freezing the prefix does: {f}"),
        (false, f) => {
            let list: Vec<String> = fixes.into_iter().map(|(_, t)| t).collect();
            let or_scope = f.map(|f| format!("; or freeze the prefix: {f}")).unwrap_or_default();
            format!("{head}: lower {} (each with the other settings as they are){or_scope}", list.join(", or "))
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const GIB: f64 = 1073741824.0;

    /// `configs/libero_smoke.toml` as `scripts/bench_real_size.sh` runs it on the real π0 (1 env, micro-batch 1).
    fn real_size_smoke() -> RlConfig {
        let mut c = RlConfig::robofft_vla();
        (c.rollout.num_envs, c.rollout.episodes_per_env, c.surrogate.n_mc) = (1, 1, 2);
        (c.ppo.update_epochs, c.ppo.minibatch_size, c.ppo.micro_batch_size) = (1, 2, 1);
        c.critic.hidden = vec![32, 32];
        c
    }

    /// The real π0 with LoRA on both experts does not fit 23 GiB at any size setting (measured: refused at 28.4
    /// GiB, BENCHMARKS "Memory"); the message names the way that does fit, LoRA on the action expert only.
    #[test]
    fn a_prefix_that_trains_out_of_reach_names_freezing_it() {
        let mut c = real_size_smoke();
        c.surrogate.n_mc = 8;
        c.train_scope = TrainScope::Lora;
        let e = check_against(&c, &Pi0Config::pi0(), 2.0, 2, 23.0 * GIB).unwrap_err();
        assert!(e.contains("freezing the prefix does: rl.lora.experts = [\"action\"]"), "{e}");
        c.lora.experts = vec!["action".into()];
        assert!(check_against(&c, &Pi0Config::pi0(), 2.0, 2, 23.0 * GIB).is_ok());
    }

    #[test]
    fn the_real_size_smoke_run_stays_under_its_measured_peak() {
        // Measured (BENCHMARKS.md "Real size end to end"): 19.4 GiB peak RSS in f32 (19.7 on resume), 14.1 GiB
        // with bf16 weights (14.4 on resume). The estimate is a floor: below those, but not far.
        let f32 = estimate(&real_size_smoke(), &Pi0Config::pi0(), 4.0, 1).total() / GIB;
        let bf16 = estimate(&real_size_smoke(), &Pi0Config::pi0(), 2.0, 1).total() / GIB;
        println!("real π0 smoke: {f32:.2} GiB (f32), {bf16:.2} GiB (bf16)");
        assert!((16.0..19.4).contains(&f32), "{f32}");
        assert!((11.0..14.1).contains(&bf16), "{bf16}");
    }

    #[test]
    fn the_refusal_names_the_setting_and_the_largest_value_that_fits() {
        let mut c = RlConfig::arena_robofft();
        c.rollout.num_envs = 100_000;
        let tiny = Pi0Config::tiny();
        let est = |c: &RlConfig| estimate(c, &tiny, 4.0, 1).total();
        assert!(est(&c) > 8.0 * GIB, "{}", est(&c) / GIB);
        let fit = largest_fitting(100_000, |n| {
            let mut d = c.clone();
            d.rollout.num_envs = n;
            est(&d) <= 8.0 * GIB
        })
        .unwrap();
        let mut d = c.clone();
        d.rollout.num_envs = fit;
        assert!(est(&d) <= 8.0 * GIB && fit > 32, "{fit}");
        d.rollout.num_envs = fit + 1;
        assert!(est(&d) > 8.0 * GIB);
    }
}
