//! `robofft sample`: batch inference on pre-processed tensors, for comparing robofft with other π0 ports.
//! Input keys: `images` [B,N,3,H,W] in [−1,1], `image_masks` [B,N], `tokens` [B,L], `token_masks` [B,L],
//! `state` [B,S], optional `noise` [B,H,A]; optional `x_t` [B,H,A] + `time` [B] to evaluate one velocity.

use anyhow::{bail, Context, Result};
use candle_core::{DType, Tensor};
use rand::SeedableRng;
use robofft_model::checkpoint::Checkpoint;
use robofft_model::flow::{gaussian, sample_with_cache, Sampler};
use robofft_model::Observation;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct SampleArgs {
    /// Where the model runs: cpu, cuda or cuda:N (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long)]
    inputs: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// Denoising steps.
    #[arg(long, default_value_t = 10)]
    steps: usize,
    /// `ode` (deterministic Euler) or `sde` (Euler–Maruyama with --eta).
    #[arg(long, default_value = "ode")]
    sampler: String,
    #[arg(long, default_value_t = 0.5)]
    eta: f64,
    /// Seed for the initial noise (when `noise` is not given) and SDE noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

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
    let device = crate::device::parse(&args.device)?;
    let ck = Checkpoint::open(&args.checkpoint)?;
    let (model, _params, _) = ck.load_model(&device)?;
    let inputs = candle_core::safetensors::load(&args.inputs, &device).with_context(|| format!("reading {}", args.inputs.display()))?;
    let p = &args.inputs;
    let tokens = take(&inputs, "tokens", p)?;
    let vocab = model.cfg.vocab_size as f64;
    let max_id = tokens.to_dtype(DType::F64)?.max_all()?.to_scalar::<f64>()?;
    if max_id >= vocab || tokens.to_dtype(DType::F64)?.min_all()?.to_scalar::<f64>()? < 0.0 {
        bail!("`tokens` hold ids outside [0, {vocab}) (max {max_id})");
    }
    let obs = Observation {
        images: take(&inputs, "images", p)?.to_dtype(DType::F32)?,
        image_masks: bool_rows(take(&inputs, "image_masks", p)?, "image_masks")?,
        tokens: tokens.to_dtype(DType::U32)?,
        token_masks: bool_rows(take(&inputs, "token_masks", p)?, "token_masks")?,
        state: take(&inputs, "state", p)?.to_dtype(DType::F32)?,
    };
    obs.validate(&model.cfg)?;
    let b = obs.batch();
    let (h, a) = (model.cfg.action_horizon, model.cfg.action_dim);
    let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed);
    let noise = match inputs.get("noise") {
        Some(n) => n.to_dtype(DType::F32)?,
        None => gaussian(&mut rng, &[b, h, a], &device)?,
    };
    let sampler = match args.sampler.as_str() {
        "ode" => Sampler::Ode { steps: args.steps },
        "sde" => Sampler::Sde { steps: args.steps, eta: args.eta },
        other => bail!("unknown sampler `{other}`; choose ode or sde"),
    };
    let cache = model.prefix_cache(&obs)?;
    let mut out: HashMap<String, Tensor> = HashMap::new();
    let sample = sample_with_cache(&model, &cache, &obs.state, &noise, sampler, &mut rng)?;
    out.insert("actions".into(), sample.actions);
    match (inputs.get("x_t"), inputs.get("time")) {
        (Some(x_t), Some(time)) => {
            let t: Vec<f32> = time.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            let v = model.velocity(&cache, &obs.state, &x_t.to_dtype(DType::F32)?, &t)?.velocity;
            out.insert("velocity".into(), v);
        }
        (None, None) => {}
        _ => bail!("`x_t` and `time` must be given together"),
    }
    candle_core::safetensors::save(&out, &args.out).with_context(|| format!("writing {}", args.out.display()))?;
    let keys: Vec<&String> = out.keys().collect();
    println!("wrote {keys:?} for {b} observations to {}", args.out.display());
    Ok(())
}
