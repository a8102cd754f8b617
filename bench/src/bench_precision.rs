//! `robofft bench precision`: what keeping the frozen weights in bf16 (`policy.precision = "bf16"`, as openpi
//! keeps them) changes against f32, on the same random weights, observation, noise and (t, ε), expert scope:
//! the 10-step ODE chunk, the flow-matching loss, its gradient on the trainable action expert (f32 masters in
//! both cases), the weights' resident bytes and the sampling time. Each precision is built, measured and
//! dropped in turn, so the real size needs one model's memory at a time.

use anyhow::Result;
use candle_core::{DType, Device};
use rand::{Rng, SeedableRng};
use robofft_model::flow::{flow_matching_loss, gaussian, sample_actions, Sampler};
use robofft_model::init::random_weights;
use robofft_model::weights::{is_action_expert_param, Precision};
use robofft_model::{Params, Pi0, Pi0Config};
use std::time::Instant;

/// What one precision produced.
struct Outcome {
    actions: Vec<f32>,
    loss: f32,
    grads: Vec<f32>,
    weight_bytes: usize,
    sample_secs: f64,
}

fn measure(cfg: &Pi0Config, precision: Precision, batch: usize, device: &Device) -> Result<Outcome> {
    let mut params = Params::new(random_weights(cfg, 0, device)?);
    robofft_policy::resolve::apply_precision(&mut params, precision, &is_action_expert_param)?;
    let vars = params.make_trainable(is_action_expert_param)?;
    let weight_bytes = params.tensors().values().map(|t| t.elem_count() * t.dtype().size_in_bytes()).sum();
    let model = Pi0::new(cfg, &params, device)?;
    // The same draws for both precisions.
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let obs = crate::bench::random_observation(cfg, batch, &mut rng, device)?;
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let noise = gaussian(&mut rng, &[batch, h, a], device)?;
    let chunk = gaussian(&mut rng, &[batch, h, a], device)?;
    let n_mc = 4;
    let t: Vec<f32> = (0..batch * n_mc).map(|_| rng.random::<f32>()).collect();
    let eps = gaussian(&mut rng, &[batch * n_mc, h, a], device)?;
    let t0 = Instant::now();
    let actions = sample_actions(&model, &obs, &noise, Sampler::Ode { steps: 10 }, &mut rng)?.actions;
    let sample_secs = t0.elapsed().as_secs_f64();
    let cache = model.prefix_cache(&obs)?.detach();
    let loss = flow_matching_loss(&model, &cache, &obs.state, &chunk, &t, &eps, None)?.per_sample.mean_all()?;
    let grads = loss.backward()?;
    let mut g = Vec::new();
    for (_, v) in &vars {
        let gt = grads.get(v.as_tensor()).map(|x| x.flatten_all()).transpose()?;
        g.extend(match gt {
            Some(x) => x.to_dtype(DType::F32)?.to_vec1::<f32>()?,
            None => vec![0.0; v.as_tensor().elem_count()],
        });
    }
    Ok(Outcome { actions: actions.flatten_all()?.to_vec1()?, loss: loss.to_dtype(DType::F32)?.to_scalar()?, grads: g, weight_bytes, sample_secs })
}

fn norm(v: &[f32]) -> f64 {
    v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()
}

pub fn run(presets: &str, batch: usize, device: &Device) -> Result<()> {
    println!("robofft bench precision — bf16-stored frozen weights vs f32, products in f32 (bf16) or in bf16 (bf16-compute), expert scope, batch {batch}, random weights (seed 0):");
    println!("  10-step ODE chunk, FM loss over 4 (t, ε) per chunk and its gradient on the trainable expert, weights' resident bytes, sampling time");
    println!(
        "  {:<9} {:<12} {:>10} {:>12} {:>8} {:>10} {:>13} {:>13} {:>13} {:>9} {:>9}",
        "model", "precision", "max|Δa|", "max|Δa|/|a|", "|ΔL|/L", "‖Δg‖/‖g‖", "cos(g16,g32)", "weights f32", "weights bf16", "sample32", "sample16"
    );
    for name in presets.split(',').map(str::trim) {
        let cfg = Pi0Config::preset(name).ok_or_else(|| anyhow::anyhow!("unknown preset `{name}`"))?;
        let f = measure(&cfg, Precision::F32, batch, device)?;
        for precision in [Precision::Bf16, Precision::Bf16Compute] {
            let b = measure(&cfg, precision, batch, device)?;
            let da = f.actions.iter().zip(&b.actions).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            let amax = f.actions.iter().map(|x| x.abs()).fold(0f32, f32::max);
            let diff: Vec<f32> = f.grads.iter().zip(&b.grads).map(|(x, y)| x - y).collect();
            let dot: f64 = f.grads.iter().zip(&b.grads).map(|(&x, &y)| x as f64 * y as f64).sum();
            println!(
                "  {:<9} {:<12} {:>10.2e} {:>12.2e} {:>8.1e} {:>10.2e} {:>13.6} {:>9.1} MB {:>10.1} MB {:>8.2}s {:>8.2}s",
                name,
                precision.name(),
                da,
                da / amax,
                ((f.loss - b.loss) / f.loss).abs(),
                norm(&diff) / norm(&f.grads),
                dot / (norm(&f.grads) * norm(&b.grads)),
                f.weight_bytes as f64 / 1e6,
                b.weight_bytes as f64 / 1e6,
                f.sample_secs,
                b.sample_secs
            );
        }
    }
    Ok(())
}
