//! `robofft bench device --device cuda`: is the device numerically the CPU? The tiny π0 and π0.5 with the same
//! random weights, observations and noise on the CPU and on `--device`, in f32 and with bf16-stored frozen
//! weights: the velocity at one (x_t, t) per row and the 10-step ODE chunk, max |device − CPU| against a
//! stated tolerance. f32 and bf16 storage: 1e-4, the bound the parity tests hold robofft to against lerobot and
//! the float64 reference (the device and the CPU widen the same bf16 weights; only reduction orders differ).
//! bf16 compute: 0.05, about 4× what bf16 compute itself moves the tiny models' actions against f32 (`bench
//! precision`: 1.2e-2): two devices' bf16 products may round differently, but should not differ by more than
//! bf16 costs. Exits non-zero on a failure, so
//! `scripts/bench_gpu.sh` stops before timing a device that computes something else.

use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use robofft_model::weights::Precision;
use robofft_model::{sample_actions, Observation, Params, Pi0, Pi0Config, Sampler};

/// The bounds on max |device − CPU| for actions and velocity (see the module doc).
pub const TOLERANCE: f32 = 1e-4;
pub const TOLERANCE_BF16_COMPUTE: f32 = 0.05;

fn to(obs: &Observation, device: &Device) -> Result<Observation> {
    Ok(Observation {
        images: obs.images.to_device(device)?,
        image_masks: obs.image_masks.clone(),
        tokens: obs.tokens.to_device(device)?,
        token_masks: obs.token_masks.clone(),
        state: obs.state.to_device(device)?,
    })
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    Ok((a.to_device(&Device::Cpu)? - b.to_device(&Device::Cpu)?)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

/// (actions, velocity) of `params` on `device` for the same inputs.
fn run_on(cfg: &Pi0Config, params: &Params, obs: &Observation, noise: &Tensor, x_t: &Tensor, t: &[f32], device: &Device) -> Result<(Tensor, Tensor)> {
    let moved: std::collections::HashMap<String, Tensor> =
        params.tensors().iter().map(|(k, v)| Ok((k.clone(), v.to_device(device)?))).collect::<Result<_>>()?;
    let model = Pi0::new(cfg, &Params::new(moved), device)?;
    let obs = to(obs, device)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let actions = sample_actions(&model, &obs, &noise.to_device(device)?, Sampler::Ode { steps: 10 }, &mut rng)?.actions;
    let cache = model.prefix_cache(&obs)?;
    let velocity = model.velocity(&cache, &obs.state, &x_t.to_device(device)?, t)?.velocity;
    Ok((actions, velocity))
}

pub fn run(device: &Device) -> Result<()> {
    println!(
        "robofft bench device — {} against the CPU: tiny π0 and π0.5, random weights (seed 0), 2 observations (one camera masked), 10-step ODE; bound on max |Δ| {TOLERANCE:.0e} (bf16-compute {TOLERANCE_BF16_COMPUTE:.0e})",
        crate::bench::device_name(device)
    );
    println!("  {:<10} {:<12} {:>14} {:>14}  verdict", "model", "weights", "actions max|Δ|", "velocity max|Δ|");
    let mut failed = Vec::new();
    for preset in ["tiny", "tiny-pi05"] {
        let cfg = Pi0Config::preset(preset).expect("built-in preset");
        let weights = robofft_model::init::random_weights(&cfg, 0, &Device::Cpu)?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let obs = crate::bench::random_observation(&cfg, 2, &mut rng, &Device::Cpu)?;
        let shape = [2, cfg.action_horizon, cfg.action_dim];
        let noise = robofft_model::flow::gaussian(&mut rng, &shape, &Device::Cpu)?;
        let x_t = robofft_model::flow::gaussian(&mut rng, &shape, &Device::Cpu)?;
        let t = [0.7f32, 0.2];
        for precision in [Precision::F32, Precision::Bf16, Precision::Bf16Compute] {
            let mut params = Params::new(weights.clone());
            // Every matrix of the model counts as frozen here: the most bf16 storage there can be.
            params.store_as(&|name, shape| precision.storage(name, shape, &|_| false))?;
            params.set_bf16_compute(precision.computes_in_bf16());
            let (a_cpu, v_cpu) = run_on(&cfg, &params, &obs, &noise, &x_t, &t, &Device::Cpu)?;
            let (a_dev, v_dev) = run_on(&cfg, &params, &obs, &noise, &x_t, &t, device)?;
            let (da, dv) = (max_diff(&a_cpu, &a_dev)?, max_diff(&v_cpu, &v_dev)?);
            let bound = if precision.computes_in_bf16() { TOLERANCE_BF16_COMPUTE } else { TOLERANCE };
            let ok = da <= bound && dv <= bound;
            println!("  {preset:<10} {:<12} {da:>14.2e} {dv:>14.2e}  {}", precision.name(), if ok { "ok" } else { "FAIL" });
            if !ok {
                failed.push(format!("{preset} {}", precision.name()));
            }
        }
    }
    if !failed.is_empty() {
        bail!("the device differs from the CPU beyond the bound: {}", failed.join(", "));
    }
    Ok(())
}
