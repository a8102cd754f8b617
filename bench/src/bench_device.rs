//! `robofft bench device --device cuda`: is the device numerically the CPU? The tiny π0 and π0.5 with the same
//! random weights, observations and noise on the CPU and on `--device`, in f32 and with bf16-stored frozen
//! weights: the velocity at one (x_t, t) per row and the 10-step ODE chunk, max |device − CPU| against a
//! stated tolerance. f32 and bf16 storage: 1e-4, the bound the parity tests hold robofft to against lerobot and
//! the float64 reference (the device and the CPU widen the same bf16 weights; only reduction orders differ).
//! bf16 compute: 0.05, about 4× what bf16 compute itself moves the tiny models' actions against f32 (`bench
//! precision`: 1.2e-2): two devices' bf16 products may round differently, but should not differ by more than
//! bf16 costs.
//! Then the gradient of the flow-matching loss (2 (t, ε) per chunk) for EVERY trainable tensor, in the expert,
//! full and LoRA scopes (LoRA's B drawn small instead of zero, so its A gets a gradient too): candle's fused
//! CUDA kernels for RMSNorm, LayerNorm, softmax-last-dim and RoPE have no backward and cut a gradient without
//! an error, so a tensor whose gradient is missing or zero on the device where the CPU has one fails, and so
//! does ‖g_dev − g_cpu‖ / ‖g_cpu‖ above 1e-3 (f32, bf16 storage) or 0.05 (bf16 compute: about 8× the 6.5e-3
//! that bf16 compute itself moves the tiny π0's whole gradient against f32, `bench precision`; per tensor,
//! so a small tensor's rounding counts in full). Exits non-zero on a failure, so `scripts/bench_gpu.sh`
//! stops before timing a device that computes something else.

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use robofft_model::flow::{flow_matching_loss, gaussian};
use robofft_model::weights::Precision;
use robofft_model::{sample_actions, Observation, Params, Pi0, Pi0Config, Sampler};
use robofft_rl::config::{LoraConfig, TrainScope};
use std::collections::HashMap;

/// The bounds on max |device − CPU| for actions and velocity (see the module doc).
pub const TOLERANCE: f32 = 1e-4;
pub const TOLERANCE_BF16_COMPUTE: f32 = 0.05;
/// The bounds on ‖g_dev − g_cpu‖ / ‖g_cpu‖ per trainable tensor (see the module doc).
pub const GRAD_TOLERANCE: f64 = 1e-3;
pub const GRAD_TOLERANCE_BF16_COMPUTE: f64 = 0.05;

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
    let mut failed = forward(device)?;
    failed.extend(gradients(device)?);
    if !failed.is_empty() {
        bail!("the device differs from the CPU beyond the bound: {}", failed.join(", "));
    }
    Ok(())
}

/// The forward table: actions and velocity per preset and precision; the failed rows.
fn forward(device: &Device) -> Result<Vec<String>> {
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
            robofft_policy::resolve::apply_precision(&mut params, precision, &|_| false)?;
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
    Ok(failed)
}

/// The model of one scope and precision on `device`, built from the same CPU tensors: its trainable variables.
fn trainable_model(
    cfg: &Pi0Config,
    base: &Params,
    lora: &HashMap<String, Tensor>,
    scope: TrainScope,
    precision: Precision,
    device: &Device,
) -> Result<(Pi0, Vec<(String, Var)>)> {
    let moved = |m: &HashMap<String, Tensor>| m.iter().map(|(k, v)| Ok((k.clone(), v.to_device(device)?))).collect::<Result<HashMap<_, _>>>();
    let mut params = Params::new(moved(base.tensors())?);
    if scope == TrainScope::Lora {
        params.add_lora(moved(lora)?, LoraConfig::default().alpha);
    }
    // Frozen matrices in bf16 as the trainer keeps them; the trained tensors stay f32 masters.
    robofft_policy::resolve::apply_precision(&mut params, precision, &|n| scope.trains(n))?;
    let vars = params.make_trainable(|n| scope.trains(n))?;
    Ok((Pi0::new(cfg, &params, device)?, vars))
}

/// Every trainable tensor's gradient of the flow-matching loss, by name (None: the backward gave it none).
#[allow(clippy::too_many_arguments)]
fn loss_gradients(
    cfg: &Pi0Config,
    base: &Params,
    lora: &HashMap<String, Tensor>,
    scope: TrainScope,
    precision: Precision,
    inputs: &(Observation, Tensor, Vec<f32>, Tensor),
    device: &Device,
) -> Result<Vec<(String, Option<Vec<f32>>)>> {
    let (model, vars) = trainable_model(cfg, base, lora, scope, precision, device)?;
    let (obs, chunk, t, eps) = inputs;
    let obs = to(obs, device)?;
    let cache = model.prefix_cache(&obs)?;
    // The trainer's graph: a frozen prefix is computed without one (expert scope, LoRA on the expert only).
    let prefix_trains = match scope {
        TrainScope::Expert => false,
        TrainScope::Full => true,
        TrainScope::Lora => LoraConfig::default().adapts_prefix(),
    };
    let cache = if prefix_trains { cache } else { cache.detach() };
    let loss = flow_matching_loss(&model, &cache, &obs.state, &chunk.to_device(device)?, t, &eps.to_device(device)?, None)?.per_sample.mean_all()?;
    let grads = loss.backward()?;
    vars.iter()
        .map(|(name, v)| {
            let g = grads.get(v.as_tensor()).map(|g| g.to_device(&Device::Cpu)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()).transpose()?;
            Ok((name.clone(), g))
        })
        .collect()
}

fn scope_name(scope: TrainScope) -> &'static str {
    match scope {
        TrainScope::Expert => "expert",
        TrainScope::Full => "full",
        TrainScope::Lora => "lora",
    }
}

fn l2(v: &[f32]) -> f64 {
    v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()
}

/// What the device's gradients are against the CPU's, tensor by tensor.
#[derive(Debug, Default, PartialEq)]
pub struct GradParity {
    /// Trainable tensors, and those with a nonzero CPU gradient.
    pub tensors: usize,
    pub with_grad: usize,
    /// The largest ‖g_dev − g_cpu‖ / ‖g_cpu‖ over the tensors with a CPU gradient, and its tensor.
    pub worst: f64,
    pub worst_name: String,
    /// Tensors the CPU has a nonzero gradient for and the device none or zero.
    pub dropped: Vec<String>,
    /// Tensors over the bound (dropped ones included), or with a device gradient where the CPU has none.
    pub over: Vec<String>,
}

/// Compares two gradient lists of the same tensors (the CPU's first) against `bound`.
pub fn compare_gradients(cpu: &[(String, Option<Vec<f32>>)], dev: &[(String, Option<Vec<f32>>)], bound: f64) -> GradParity {
    let mut p = GradParity { tensors: cpu.len(), ..Default::default() };
    for ((name, gc), (_, gd)) in cpu.iter().zip(dev) {
        let nc = gc.as_deref().map_or(0.0, l2);
        let nd = gd.as_deref().map_or(0.0, l2);
        if nc == 0.0 {
            if nd > 0.0 {
                p.over.push(format!("{name} (a gradient the CPU does not have)"));
            }
            continue;
        }
        p.with_grad += 1;
        let rel = match (gc, gd) {
            (Some(c), Some(d)) if c.len() == d.len() && nd > 0.0 => c.iter().zip(d).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>().sqrt() / nc,
            _ => {
                p.dropped.push(name.clone());
                f64::INFINITY
            }
        };
        if rel.is_nan() || rel > bound {
            p.over.push(format!("{name} ({rel:.2e})"));
        }
        if rel > p.worst || p.worst_name.is_empty() {
            (p.worst, p.worst_name) = (rel, name.clone());
        }
    }
    p
}

/// The gradient table: per preset, precision and scope; the failed rows.
fn gradients(device: &Device) -> Result<Vec<String>> {
    println!(
        "\n  gradient of the FM loss (2 (t, ε) per chunk) for every trainable tensor: ‖g_dev − g_cpu‖/‖g_cpu‖ per tensor, bound {GRAD_TOLERANCE:.0e} (bf16-compute {GRAD_TOLERANCE_BF16_COMPUTE:.0e}); a gradient missing or zero on the device where the CPU has one fails"
    );
    println!("  {:<10} {:<12} {:<7} {:>9} {:>10} {:>10}  {:<44} verdict", "model", "weights", "scope", "tensors", "with grad", "worst rel", "worst tensor");
    let mut failed = Vec::new();
    for preset in ["tiny", "tiny-pi05"] {
        let cfg = Pi0Config::preset(preset).expect("built-in preset");
        let base = Params::new(robofft_model::init::random_weights(&cfg, 0, &Device::Cpu)?);
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let l = LoraConfig::default();
        let targets = l.target_weights(&cfg)?;
        let mut lora = robofft_model::lora::init(&targets, l.rank, 0, &Device::Cpu)?;
        // B = 0 would leave A without a gradient on both devices: nothing to compare.
        for (name, _) in &targets {
            let (_, b_name) = robofft_model::lora::adapter_names(name).expect("a LoRA target is a weight");
            let b = &lora[&b_name];
            let small = (gaussian(&mut rng, b.dims(), &Device::Cpu)? * 0.02)?;
            lora.insert(b_name, small);
        }
        let obs = crate::bench::random_observation(&cfg, 2, &mut rng, &Device::Cpu)?;
        let (h, a) = (cfg.action_horizon, cfg.action_dim);
        let chunk = gaussian(&mut rng, &[2, h, a], &Device::Cpu)?;
        let t: Vec<f32> = (0..4).map(|_| rng.random::<f32>()).collect();
        let eps = gaussian(&mut rng, &[4, h, a], &Device::Cpu)?;
        let inputs = (obs, chunk, t, eps);
        for precision in [Precision::F32, Precision::Bf16, Precision::Bf16Compute] {
            for scope in [TrainScope::Expert, TrainScope::Full, TrainScope::Lora] {
                let cpu = loss_gradients(&cfg, &base, &lora, scope, precision, &inputs, &Device::Cpu)?;
                let dev = loss_gradients(&cfg, &base, &lora, scope, precision, &inputs, device)?;
                let bound = if precision.computes_in_bf16() { GRAD_TOLERANCE_BF16_COMPUTE } else { GRAD_TOLERANCE };
                let p = compare_gradients(&cpu, &dev, bound);
                let ok = p.over.is_empty() && p.with_grad > 0;
                println!(
                    "  {preset:<10} {:<12} {:<7} {:>9} {:>10} {:>10.2e}  {:<44} {}",
                    precision.name(),
                    scope_name(scope),
                    p.tensors,
                    p.with_grad,
                    p.worst,
                    p.worst_name,
                    if ok { "ok" } else { "FAIL" }
                );
                if !p.dropped.is_empty() {
                    println!("    dropped on the device ({}): {}", p.dropped.len(), p.dropped.join(", "));
                }
                if !ok {
                    let shown: Vec<&str> = p.over.iter().take(8).map(String::as_str).collect();
                    println!("    over the bound ({}): {}{}", p.over.len(), shown.join(", "), if p.over.len() > 8 { ", …" } else { "" });
                    failed.push(format!("{preset} {} {} gradients", precision.name(), scope_name(scope)));
                }
            }
        }
    }
    Ok(failed)
}

/// Milliseconds since the Unix epoch: the step windows `scripts/bench_gpu.sh` matches against its
/// nvidia-smi memory log (the peak GPU memory of each step).
fn now_ms() -> u128 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis())
}

/// Median seconds of `reps` runs after one warm-up, the device synchronised around each.
fn timed(reps: usize, device: &Device, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    device.synchronize()?;
    let mut v = Vec::with_capacity(reps.max(1));
    for _ in 0..reps.max(1) {
        let t0 = std::time::Instant::now();
        f()?;
        device.synchronize()?;
        v.push(t0.elapsed().as_secs_f64());
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Ok(v[v.len() / 2])
}

/// A preset's architecture and random weights drawn on `device`, with the time it took printed.
fn preset_on_device(preset: &str, device: &Device) -> Result<(Pi0Config, HashMap<String, Tensor>)> {
    let cfg = Pi0Config::preset(preset).ok_or_else(|| anyhow::anyhow!("unknown preset `{preset}`"))?;
    let start = now_ms();
    let weights = device_weights(&cfg, device)?;
    device.synchronize()?;
    println!("  {preset:<10} f32 weights made on the device in {:.1} s", (now_ms() - start) as f64 / 1e3);
    Ok((cfg, weights))
}

/// Random weights for `cfg` drawn ON `device` (candle's randn: cuRAND on a GPU, seconds for the real size
/// where `init::random_weights`' one CPU thread takes minutes), with `init::random_weights`' scales: the same
/// shapes and magnitudes, other values. For timing only.
pub fn device_weights(cfg: &Pi0Config, device: &Device) -> Result<HashMap<String, Tensor>> {
    let mut out = HashMap::new();
    for (name, shape) in robofft_model::weights::expected_tensors(cfg)? {
        let (mean, std) = robofft_model::init::init_distribution(cfg, &name, &shape);
        out.insert(name, Tensor::randn(mean as f32, std as f32, shape, device)?);
    }
    Ok(out)
}

/// `robofft bench sample`: 10-step ODE chunk sampling (prefix cached, LIBERO's two views: the third camera
/// masked) per preset, precision and batch, random weights made on `device` (`device_weights`, once per
/// preset); every matrix stored as the
/// precision says (inference: nothing trains). A batch that fails (out of memory) is reported and ends
/// that precision's row, not the benchmark.
pub fn sample(presets: &str, precisions: &[Precision], batches: &[usize], reps: usize, device: &Device) -> Result<()> {
    println!(
        "robofft bench sample — 10-step ODE chunk, prefix cached, LIBERO's two views, random weights made on {}, median of {reps} reps",
        crate::bench::device_name(device)
    );
    println!("  {:<10} {:<12} {:>6} {:>12} {:>14} {:>10}  window (ms since epoch)", "model", "weights", "batch", "ms / batch", "ms / chunk", "chunks/s");
    for preset in presets.split(',').map(str::trim) {
        let (cfg, weights) = preset_on_device(preset, device)?;
        for &precision in precisions {
            let start = now_ms();
            let mut params = Params::new(weights.clone());
            robofft_policy::resolve::apply_precision(&mut params, precision, &|_| false)?;
            let model = Pi0::new(&cfg, &params, device)?;
            drop(params);
            device.synchronize()?;
            println!("  {preset:<10} {:<12} model ready in {:.1} s", precision.name(), (now_ms() - start) as f64 / 1e3);
            let mut rng = rand::rngs::StdRng::seed_from_u64(0);
            for &b in batches {
                let t0 = now_ms();
                let run = || -> Result<f64> {
                    let obs = crate::bench::random_observation(&cfg, b, &mut rng.clone(), device)?;
                    let noise = gaussian(&mut rng.clone(), &[b, cfg.action_horizon, cfg.action_dim], device)?;
                    let mut draw = rand::rngs::StdRng::seed_from_u64(1);
                    timed(reps, device, || sample_actions(&model, &obs, &noise, Sampler::Ode { steps: 10 }, &mut draw).map(|_| ()).map_err(Into::into))
                };
                match run() {
                    Ok(s) => println!(
                        "  {preset:<10} {:<12} {b:>6} {:>12.2} {:>14.3} {:>10.1}  @ms {t0}-{}",
                        precision.name(),
                        s * 1e3,
                        s * 1e3 / b as f64,
                        b as f64 / s,
                        now_ms()
                    ),
                    Err(e) => {
                        println!("  {preset:<10} {:<12} {b:>6} failed: {}  @ms {t0}-{}", precision.name(), one_line(&e), now_ms());
                        break;
                    }
                }
                rng = rand::rngs::StdRng::seed_from_u64(b as u64 + 1);
            }
        }
    }
    Ok(())
}

fn one_line(e: &anyhow::Error) -> String {
    format!("{e:#}").lines().next().unwrap_or("").chars().take(200).collect()
}

/// `robofft bench update`: the policy update per chunk sample (forward + backward through the trainer's
/// objective, as `bench rl`), RoboFFT with N_mc `n_mc` against π_RL Flow-SDE, one scope, frozen matrices
/// stored as `precision`, for each micro-batch in `batches` (in order; the first that fails — out of memory —
/// ends the list, and the last that ran is the largest that fits of those tried).
pub fn update(presets: &str, scope: TrainScope, precision: Precision, n_mc: usize, batches: &[usize], reps: usize, device: &Device) -> Result<()> {
    use robofft_rl::config::{Redraw, RlConfig};
    println!(
        "robofft bench update — ms per chunk sample (forward + backward of the policy term), {} scope, frozen weights {}, RoboFFT N_mc={n_mc} vs π_RL Flow-SDE, {}, median of {reps} reps",
        scope_name(scope),
        precision.name(),
        crate::bench::device_name(device)
    );
    println!(
        "  {:<10} {:>6} {:>12} {:>16} {:>16} {:>8} {:>8}  window (ms since epoch)",
        "model", "batch", "Flow-SDE", "RoboFFT θ,old,ref", "RoboFFT θ only", "/SDE", "/SDE"
    );
    for preset in presets.split(',').map(str::trim) {
        let (cfg, weights) = preset_on_device(preset, device)?;
        let mut largest = None;
        for &b in batches {
            let t0 = now_ms();
            let run = || -> Result<[f64; 3]> {
                let mut rng = rand::rngs::StdRng::seed_from_u64(0);
                let bench = crate::bench_update::UpdateBench::with_weights(&cfg, weights.clone(), b, scope, precision, &mut rng, device)?;
                let sde = bench.config(RlConfig::pi_rl_flow_sde());
                let mut rl = bench.config(RlConfig::robofft_vla());
                rl.surrogate.n_mc = n_mc;
                let mut every = rl.clone();
                every.surrogate.redraw = Redraw::PerEpoch;
                let t_sde = timed(reps, device, || bench.step_with(&sde, false, None, false, &mut rng))?;
                let t_all = timed(reps, device, || bench.step_with(&every, false, None, false, &mut rng))?;
                let mut state = bench.update_state(&rl, &mut rng)?;
                bench.step_with(&rl, true, Some(&mut state), false, &mut rng)?;
                let t_theta = timed(reps, device, || bench.step_with(&rl, false, Some(&mut state), false, &mut rng))?;
                Ok([t_sde, t_all, t_theta])
            };
            match run() {
                Ok([s, a, t]) => {
                    let per = |x: f64| x * 1e3 / b as f64;
                    println!("  {preset:<10} {b:>6} {:>12.2} {:>16.2} {:>16.2} {:>8.2} {:>8.2}  @ms {t0}-{}", per(s), per(a), per(t), a / s, t / s, now_ms());
                    largest = Some(b);
                }
                Err(e) => {
                    println!("  {preset:<10} {b:>6} failed: {}  @ms {t0}-{}", one_line(&e), now_ms());
                    break;
                }
            }
        }
        println!("  {preset:<10} largest micro-batch that ran: {}", largest.map_or("none".to_string(), |b| b.to_string()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::compare_gradients;

    fn g(v: &[(&str, Option<&[f32]>)]) -> Vec<(String, Option<Vec<f32>>)> {
        v.iter().map(|(n, x)| (n.to_string(), x.map(<[f32]>::to_vec))).collect()
    }

    /// Equal gradients pass; a gradient the device drops (missing or all zero) fails even under a loose
    /// bound; a relative difference over the bound fails; tensors neither device has a gradient for are not
    /// counted, one only the device has fails.
    #[test]
    fn gradient_comparison_catches_dropped_and_differing_tensors() {
        let cpu = g(&[("a", Some(&[1.0, 2.0])), ("b", Some(&[0.5, 0.0])), ("unused", None)]);
        let same = compare_gradients(&cpu, &cpu, 1e-3);
        assert!(same.over.is_empty() && same.dropped.is_empty() && same.worst == 0.0, "{same:?}");
        assert_eq!((same.tensors, same.with_grad), (3, 2));
        for dev in [g(&[("a", Some(&[1.0, 2.0])), ("b", None), ("unused", None)]), g(&[("a", Some(&[1.0, 2.0])), ("b", Some(&[0.0, 0.0])), ("unused", None)])] {
            let p = compare_gradients(&cpu, &dev, 10.0);
            assert_eq!(p.dropped, vec!["b".to_string()], "{p:?}");
            assert_eq!(p.over.len(), 1, "{p:?}");
        }
        let off = compare_gradients(&cpu, &g(&[("a", Some(&[1.0, 2.01])), ("b", Some(&[0.5, 0.0])), ("unused", None)]), 1e-3);
        assert_eq!((off.over.len(), off.worst_name.as_str()), (1, "a"), "{off:?}");
        assert!((off.worst - 0.01 / 5f64.sqrt()).abs() < 1e-6, "{off:?}");
        let extra = compare_gradients(&cpu, &g(&[("a", Some(&[1.0, 2.0])), ("b", Some(&[0.5, 0.0])), ("unused", Some(&[1.0]))]), 1e-3);
        assert_eq!(extra.over.len(), 1, "{extra:?}");
    }
}
