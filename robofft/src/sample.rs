//! `robofft sample`: batch inference on pre-processed tensors, for comparing robofft with other π0 ports.
//! Input keys: `images` [B,N,3,H,W] in [−1,1], `image_masks` [B,N], `tokens` [B,L], `token_masks` [B,L],
//! `state` [B,S], optional `noise` [B,H,A]; optional `x_t` [B,H,A] + `time` [B] to evaluate one velocity.

use anyhow::{bail, Context, Result};
use candle_core::{DType, Tensor};
use rand::SeedableRng;
use robofft_model::flow::{gaussian, sample_with_cache, Sampler};
use robofft_model::Observation;
use robofft_policy::LoadOptions;
use robofft_run::choices::PrecisionArg;
use robofft_run::device::DeviceSpec;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct SampleArgs {
    /// Where the model runs: cpu, cuda or cuda:N (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: DeviceSpec,
    /// Checkpoint directory (any of the three layouts, or a run checkpoint).
    #[arg(long)]
    checkpoint: PathBuf,
    /// `f32`; `bf16`: the weights' matrices kept in bf16 (half the memory; products in f32); `bf16-compute`:
    /// kept and multiplied in bf16, as openpi runs its frozen weights.
    #[arg(long, default_value = "f32")]
    precision: PrecisionArg,
    /// safetensors file of pre-processed inputs (images, image_masks, tokens, token_masks, state; optional noise, x_t, time).
    #[arg(long)]
    inputs: PathBuf,
    /// safetensors file to write: `actions` (and `velocity` at x_t, time when given).
    #[arg(long)]
    out: PathBuf,
    /// Denoising steps.
    #[arg(long, default_value_t = 10)]
    steps: usize,
    /// `ode` (deterministic Euler) or `sde` (Euler–Maruyama with --eta).
    #[arg(long, value_enum, default_value_t = SamplerArg::Ode)]
    sampler: SamplerArg,
    /// SDE noise scale η ≥ 0.
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    eta: f64,
    /// Seed for the initial noise (when `noise` is not given) and SDE noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Replace an existing --out file.
    #[arg(long)]
    force: bool,
}

/// `--sampler`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum SamplerArg {
    Ode,
    Sde,
}

/// The largest number of denoising steps `sample` takes (openpi uses 10; RLinf's rollouts 3–4).
const MAX_STEPS: usize = 1000;

fn take<'a>(inputs: &'a HashMap<String, Tensor>, key: &str, path: &Path) -> Result<&'a Tensor> {
    inputs.get(key).with_context(|| format!("{}: missing input tensor `{key}`", path.display()))
}

fn bool_rows(t: &Tensor, key: &str) -> Result<Vec<Vec<bool>>> {
    if t.rank() != 2 {
        bail!("`{key}` must be 2-D, found shape {:?}", t.dims());
    }
    Ok(t.to_dtype(DType::F32)?.to_vec2::<f32>()?.into_iter().map(|r| r.into_iter().map(|v| v > 0.5).collect()).collect())
}

pub fn run(args: SampleArgs) -> Result<()> {
    robofft_model::owned::refuse_overlap(&args.out, "--out", &[("--checkpoint", &args.checkpoint), ("--inputs", &args.inputs)])?;
    if args.out.exists() && !args.force {
        bail!("--out {} already exists; pass --force to replace it", args.out.display());
    }
    if args.out.is_dir() {
        bail!("--out {} is a directory; give the path of the safetensors file to write", args.out.display());
    }
    if !(1..=MAX_STEPS).contains(&args.steps) {
        bail!("--steps = {} is out of range (1 to {MAX_STEPS})", args.steps);
    }
    if !(args.eta >= 0.0 && args.eta.is_finite()) {
        bail!("--eta = {} is out of range (≥ 0, finite)", args.eta);
    }
    let device = args.device.open()?;
    let (ck, params) = robofft_policy::resolve::load_weights(&args.checkpoint, &LoadOptions { precision: args.precision.into(), ..LoadOptions::new(&device) })?;
    let model = robofft_model::Pi0::new(&ck.config, &params, &device)?;
    // A FIFO or a device as --inputs would block or spin the memory map: only a regular file is read.
    robofft_model::fsio::check_regular(&args.inputs)?;
    let inputs = candle_core::safetensors::load(&args.inputs, &device).with_context(|| format!("reading {}", args.inputs.display()))?;
    let p = &args.inputs;
    for (k, t) in &inputs {
        if !t.dtype().is_int() && !robofft_model::all_finite(&t.to_dtype(DType::F32)?)? {
            bail!("{}: input `{k}` holds NaN or ±inf", p.display());
        }
    }
    let tokens = take(&inputs, "tokens", p)?;
    if tokens.rank() != 2 || tokens.dim(0)? == 0 {
        bail!("{}: `tokens` must be [B, L] with B ≥ 1, found shape {:?}", p.display(), tokens.dims());
    }
    let vocab = model.cfg.vocab_size;
    let ids = tokens.to_dtype(DType::F64)?.to_vec2::<f64>()?;
    let config_json = args.checkpoint.join("config.json");
    let flat = ids.iter().flatten();
    if flat.clone().any(|&id| !(id >= 0.0 && id.fract() == 0.0)) {
        let (min, max) = flat.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        bail!("{}: `tokens` must hold whole ids in [0, {vocab}) (found min {min}, max {max})", p.display());
    }
    for (row, r) in ids.iter().enumerate() {
        for (col, &id) in r.iter().enumerate() {
            if id >= vocab as f64 {
                bail!(
                    "{}: `tokens`[{row}][{col}] = {id} is beyond the model's vocabulary: vocab_size = {vocab} ({}), so ids are 0 to {}; were these tokens made with another model's tokenizer?",
                    p.display(),
                    config_json.display(),
                    vocab - 1
                );
            }
        }
    }
    let b = tokens.dim(0)?;
    let per_obs = model.cfg.inference_bytes_per_observation();
    if let Some(avail) = robofft_model::config::available_memory_gib() {
        let (need, avail_bytes) = (per_obs * b as f64, avail * f64::from(1u32 << 30));
        if need > avail_bytes {
            let fits = (avail_bytes / per_obs).floor() as usize;
            if fits == 0 {
                bail!(
                    "even one observation needs about {} for activations ({} prefix tokens through {} layers), {} is available: this model needs a machine with more memory \
                     (set ROBOFFT_MEMORY_GIB higher if the limit is yours; --precision bf16 halves the weights, not the activations, and --steps does not change them)",
                    robofft_model::config::gib(per_obs),
                    model.cfg.prefix_len(),
                    model.cfg.paligemma.depth,
                    robofft_model::config::gib(avail_bytes)
                );
            }
            bail!(
                "a batch of {b} observations needs about {} for activations, {} is available: split it (at most about {fits} per call)",
                robofft_model::config::gib(need),
                robofft_model::config::gib(avail_bytes)
            );
        }
    }
    let obs = Observation {
        images: take(&inputs, "images", p)?.to_dtype(DType::F32)?,
        image_masks: bool_rows(take(&inputs, "image_masks", p)?, "image_masks")?,
        tokens: tokens.to_dtype(DType::U32)?,
        token_masks: bool_rows(take(&inputs, "token_masks", p)?, "token_masks")?,
        state: take(&inputs, "state", p)?.to_dtype(DType::F32)?,
    };
    obs.validate(&model.cfg)?;
    let (h, a) = (model.cfg.action_horizon, model.cfg.action_dim);
    let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed);
    let noise = match inputs.get("noise") {
        Some(n) if n.dims() != [b, h, a] => bail!("{}: `noise` has shape {:?}, expected {:?}", p.display(), n.dims(), [b, h, a]),
        Some(n) => n.to_dtype(DType::F32)?,
        None => gaussian(&mut rng, &[b, h, a], &device)?,
    };
    let sampler = match args.sampler {
        SamplerArg::Ode => Sampler::Ode { steps: args.steps },
        SamplerArg::Sde => Sampler::Sde { steps: args.steps, eta: args.eta },
    };
    let cache = model.prefix_cache(&obs)?;
    let mut out: HashMap<String, Tensor> = HashMap::new();
    let sample = sample_with_cache(&model, &cache, &obs.state, &noise, sampler, &mut rng)?;
    out.insert("actions".into(), sample.actions);
    match (inputs.get("x_t"), inputs.get("time")) {
        (Some(x_t), Some(time)) => {
            if x_t.dims() != [b, h, a] || time.dims() != [b] {
                bail!("{}: `x_t` must be {:?} and `time` [{b}], found {:?} and {:?}", p.display(), [b, h, a], x_t.dims(), time.dims());
            }
            let t: Vec<f32> = time.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            let v = model.velocity(&cache, &obs.state, &x_t.to_dtype(DType::F32)?, &t)?.velocity;
            out.insert("velocity".into(), v);
        }
        (None, None) => {}
        _ => bail!("`x_t` and `time` must be given together"),
    }
    // A NaN or ±inf output is a broken model (a non-positive ε or θ in an older file, overflowing weights),
    // never a result: nothing is written.
    for (k, t) in &out {
        if !robofft_model::all_finite(t)? {
            let n = t.flatten_all()?.to_vec1::<f32>()?.iter().filter(|x| !x.is_finite()).count();
            bail!(
                "the model's `{k}` came out non-finite ({n} of {} values NaN or ±inf); nothing was written. Check the checkpoint's architecture floats (layer_norm_eps, rms_norm_eps, rope_theta) and its weights",
                t.elem_count()
            );
        }
    }
    // Serialised in memory (a few chunks of actions), written to a new temp file beside the target (exclusive
    // create: nothing already there is written through or removed) and renamed over it: a failed write never
    // leaves half a file.
    let bytes = safetensors::serialize(out.iter().map(|(k, t)| (k.as_str(), t)), None).map_err(|e| anyhow::anyhow!("serialising the outputs: {e}"))?;
    let (tmp, mut f) = robofft_model::fsio::create_temp_beside(&args.out)?;
    use std::io::Write;
    if let Err(e) = f.write_all(&bytes).and_then(|_| f.sync_data()) {
        drop(f);
        let _ = std::fs::remove_file(&tmp);
        bail!("writing {}: {e}", args.out.display());
    }
    drop(f);
    // Without --force, never over a file that appeared while the model ran (the check at the start is not
    // enough): the rename itself refuses to replace.
    let placed = if args.force { std::fs::rename(&tmp, &args.out) } else { robofft_model::owned::rename_noreplace(&tmp, &args.out) };
    if let Err(e) = placed {
        let _ = std::fs::remove_file(&tmp);
        if e.kind() == std::io::ErrorKind::AlreadyExists {
            bail!("--out {} appeared while sampling; nothing was replaced (pass --force to replace it)", args.out.display());
        }
        return Err(anyhow::anyhow!("writing {}: {e}", args.out.display()));
    }
    let keys: Vec<&String> = out.keys().collect();
    println!("wrote {keys:?} for {b} observations to {}", args.out.display());
    Ok(())
}
