//! `robofft bench model`: chunk sampling with vs without the prefix cache, and one flow-matching-loss
//! forward+backward for N_mc noised copies per observation (cached prefix, expert-only train scope) against
//! the naive way (the observation repeated N_mc times, prefix recomputed). All figures come from one run;
//! the ratios are what to read, absolute times depend on the machine.

use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use robofft_model::flow::{flow_matching_loss, gaussian, sample_actions, time_grid, Sampler};
use robofft_model::init::random_weights;
use robofft_model::weights::{is_action_expert_param, Precision};
use robofft_model::{Observation, Params, Pi0, Pi0Config};
use robofft_run::choices::PrecisionArg;
use robofft_run::device::DeviceSpec;
use std::time::Instant;

#[derive(clap::Args)]
pub struct BenchArgs {
    /// What to measure: `model` (sampling, FM loss), `rl` (policy-update cost per chunk sample), `memory`
    /// (peak RSS of an update per scope and size, projection for π0), `precision` (bf16-stored frozen weights
    /// against f32: actions, loss, gradients, bytes), `device` (the tiny π0/π0.5 on `--device` against the CPU:
    /// forward, sample and every trainable tensor's gradient in three scopes), `sample` (chunk latency and
    /// throughput per precision and batch), `update` (RoboFFT vs Flow-SDE per chunk sample, bf16 frozen weights,
    /// per micro-batch) or `libero` (env steps/s for 1 and 2 workers, bridge overhead).
    #[arg(default_value = "model")]
    what: String,
    /// Comma-separated presets.
    #[arg(long, default_value = "tiny,mid")]
    presets: String,
    /// robomimic-update: comma-separated Robomimic tasks (default: lift,can,square,transport).
    #[arg(long, default_value = "lift,can,square,transport")]
    tasks: String,
    /// Observations per batch.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Timed repetitions per figure (the median is reported).
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// libero: suite to step.
    #[arg(long, default_value = "libero_spatial")]
    suite: String,
    /// libero: timed steps per env.
    #[arg(long, default_value_t = 30)]
    steps: usize,
    /// libero: comma-separated worker counts (one env per worker; with `--backend ray`, actors).
    #[arg(long, visible_alias = "actors", default_value = "1,2")]
    workers: String,
    /// libero: `local` (worker processes) or `ray` (each count also as Ray actors, beside the local row).
    #[arg(long, default_value = "local")]
    backend: String,
    /// libero with `--backend ray`: the cluster (the head's `host:port`, or `auto`).
    #[arg(long)]
    ray_address: Option<String>,
    /// libero with `--backend ray`: where actors listen (`node`, `loopback` or an IP address).
    #[arg(long, default_value = "node")]
    ray_host: String,
    /// libero: no shadows/reflections/MSAA.
    #[arg(long)]
    fast_render: bool,
    /// model, rl, checkpoint: `cpu`, `cuda` or `cuda:N` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: DeviceSpec,
    /// checkpoint: the checkpoint directory to time (the robofft side of `scripts/bench_lerobot.sh`).
    #[arg(long)]
    checkpoint: Option<std::path::PathBuf>,
    /// rl: train scope, `expert` (VLM frozen), `lora` (the default adapters, rank 16 on both stacks) or `full`
    /// (also memory-case, internally).
    #[arg(long, default_value = "expert")]
    scope: String,
    /// rl: only the fused-kernel column (the composed one doubles the time; real size).
    #[arg(long)]
    fused_only: bool,
    /// rl: comma-separated N_mc values of the RoboFFT rows (default 1,2,8).
    #[arg(long, value_delimiter = ',')]
    n_mc: Vec<usize>,
    /// sample, update: comma-separated batch sizes (sample default 1,8,32,64; update default 8).
    #[arg(long, value_delimiter = ',')]
    batches: Vec<usize>,
    /// sample: comma-separated precisions (`f32`, `bf16`, `bf16-compute`; default f32,bf16-compute); update:
    /// the frozen weights' (default bf16).
    #[arg(long, value_delimiter = ',')]
    precision: Vec<PrecisionArg>,
    /// memory-case (internal): the update to run.
    #[arg(long, default_value = "robofft8", hide = true)]
    case: String,
}

pub fn device_name(d: &Device) -> &'static str {
    if d.is_cpu() {
        "CPU"
    } else {
        "CUDA"
    }
}

/// On a GPU the clock must wait for the queued kernels.
fn sync(d: &Device) -> Result<()> {
    d.synchronize()?;
    Ok(())
}

fn median_secs(reps: usize, device: &Device, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?; // warm-up
    sync(device)?;
    let mut v = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let t0 = Instant::now();
        f()?;
        sync(device)?;
        v.push(t0.elapsed().as_secs_f64());
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Ok(v[v.len() / 2])
}

pub fn random_observation(cfg: &Pi0Config, b: usize, rng: &mut impl rand::Rng, device: &Device) -> Result<Observation> {
    let s = cfg.vision.image_size;
    let images = (gaussian(rng, &[b, cfg.num_cameras, 3, s, s], device)?.tanh())?;
    let ids: Vec<u32> = (0..b * cfg.max_token_len).map(|_| rng.random_range(0..cfg.vocab_size as u32)).collect();
    let real = (cfg.max_token_len * 2 / 3).max(1);
    Ok(Observation {
        images,
        // LIBERO's layout: the third camera is absent.
        image_masks: vec![(0..cfg.num_cameras).map(|c| c + 1 < cfg.num_cameras || cfg.num_cameras == 1).collect(); b],
        tokens: Tensor::from_vec(ids, (b, cfg.max_token_len), device)?,
        token_masks: vec![(0..cfg.max_token_len).map(|i| i < real).collect(); b],
        state: gaussian(rng, &[b, cfg.state_dim], device)?,
    })
}

pub fn run(args: BenchArgs) -> Result<()> {
    if args.batch == 0 || args.reps == 0 || args.steps == 0 {
        bail!("--batch, --reps and --steps must be ≥ 1 (got {}, {}, {})", args.batch, args.reps, args.steps);
    }
    let device = args.device.open()?;
    if args.what == "rl" {
        return bench_rl(&args, &device);
    }
    if args.what == "checkpoint" {
        let dir = args.checkpoint.as_deref().ok_or_else(|| anyhow::anyhow!("bench checkpoint needs --checkpoint DIR"))?;
        return bench_checkpoint(dir, &args, &device);
    }
    if args.what == "device" {
        return crate::bench_device::run(&device);
    }
    if args.what == "sample" || args.what == "update" {
        let precisions: Vec<Precision> = args.precision.iter().map(|&p| p.into()).collect();
        if args.batches.contains(&0) {
            bail!("--batches: every batch must be ≥ 1 (got {:?})", args.batches);
        }
        if args.what == "sample" {
            let precisions = if precisions.is_empty() { vec![Precision::F32, Precision::Bf16Compute] } else { precisions };
            let batches = if args.batches.is_empty() { vec![1, 8, 32, 64] } else { args.batches.clone() };
            return crate::bench_device::sample(&args.presets, &precisions, &batches, args.reps, &device);
        }
        let scope = robofft_rl::config::TrainScope::from_name(&args.scope)
            .ok_or_else(|| anyhow::anyhow!("--scope: `{}` is not a train scope; choose expert, lora or full", args.scope))?;
        let precision = match precisions[..] {
            [] => Precision::Bf16,
            [p] => p,
            _ => bail!("bench update: one --precision (the frozen weights'), got {}", precisions.len()),
        };
        let n_mc = match args.n_mc[..] {
            [] => 8,
            [n] if n >= 1 => n,
            _ => bail!("bench update: one --n-mc ≥ 1, got {:?}", args.n_mc),
        };
        let batches = if args.batches.is_empty() { vec![8] } else { args.batches.clone() };
        return crate::bench_device::update(&args.presets, scope, precision, n_mc, &batches, args.reps, &device);
    }
    if args.what == "precision" {
        return crate::bench_precision::run(&args.presets, args.batch, &device);
    }
    if args.what == "memory" {
        return crate::bench_memory::run(&args.presets, args.batch);
    }
    if args.what == "memory-case" {
        return crate::bench_memory::run_case(args.presets.trim(), &args.scope, &args.case, args.batch);
    }
    if args.what == "libero" {
        let workers = args
            .workers
            .split(',')
            .map(|w| w.trim().parse::<usize>().map_err(|_| anyhow::anyhow!("--workers: `{w}` is not a count")))
            .collect::<Result<Vec<_>>>()?;
        return crate::bench_libero::run(crate::bench_libero::LiberoBenchArgs {
            suite: args.suite.clone(),
            steps: args.steps,
            workers,
            fast_render: args.fast_render,
            ray: match args.backend.as_str() {
                "local" => None,
                "ray" => Some((
                    args.ray_address.clone().ok_or_else(|| anyhow::anyhow!("--backend ray needs --ray-address (the head's host:port, or auto)"))?,
                    args.ray_host.clone(),
                )),
                b => bail!("--backend {b:?}: valid are local, ray"),
            },
        });
    }
    if args.what == "robomimic-update" {
        use robofft_libero_bridge::robomimic_env::Task;
        let tasks = args.tasks.split(',').map(|n| Task::parse(n.trim())).collect::<Result<Vec<_>>>().map_err(|e| anyhow::anyhow!("--tasks: {e}"))?;
        return crate::bench_robomimic::run(&tasks, args.reps, &device);
    }
    if args.what != "model" {
        bail!("unknown benchmark `{}`; available: model, rl, memory, precision, device, sample, update, checkpoint, libero, robomimic-update", args.what);
    }
    println!(
        "robofft bench model — batch {}, f32 {}, {} threads, median of {} reps",
        args.batch,
        device_name(&device),
        candle_core::utils::get_num_threads(),
        args.reps
    );
    for name in args.presets.split(',') {
        let cfg = Pi0Config::preset(name.trim()).ok_or_else(|| anyhow::anyhow!("unknown preset `{name}`"))?;
        bench_preset(name.trim(), &cfg, &args, &device)?;
    }
    Ok(())
}

fn bench_preset(name: &str, cfg: &Pi0Config, args: &BenchArgs, device: &Device) -> Result<()> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut params = Params::new(random_weights(cfg, 0, device)?);
    let vars = params.make_trainable(is_action_expert_param)?;
    let model = Pi0::new(cfg, &params, device)?;
    let b = args.batch;
    let obs = random_observation(cfg, b, &mut rng, device)?;
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let noise = gaussian(&mut rng, &[b, h, a], device)?;
    let steps = 10;
    println!("\n[{name}] prefix {} tokens (the masked camera dropped: {}), suffix {} tokens", cfg.prefix_len(), cfg.tokens_per_image(), cfg.suffix_len());

    let cached = median_secs(args.reps, device, || {
        sample_actions(&model, &obs, &noise, Sampler::Ode { steps }, &mut rng)?;
        Ok(())
    })?;
    let uncached = median_secs(args.reps, device, || {
        let mut x = noise.clone();
        for t in time_grid(steps) {
            let v = model.velocity_joint(&obs, &x, &vec![t; b])?.velocity;
            x = (x - (v * (1.0 / steps as f64))?)?;
        }
        Ok(())
    })?;
    println!(
        "  sample {steps}-step chunk      cached {:>9.2} ms   uncached {:>9.2} ms   cached/uncached = {:.3}",
        cached * 1e3,
        uncached * 1e3,
        cached / uncached
    );

    let actions = gaussian(&mut rng, &[b, h, a], device)?;
    let mut base = None;
    for n in [1usize, 2, 8] {
        let t: Vec<f32> = (0..b * n).map(|_| rng.random::<f32>()).collect();
        let eps = gaussian(&mut rng, &[b * n, h, a], device)?;
        let fast = median_secs(args.reps, device, || {
            let cache = model.prefix_cache(&obs)?.detach();
            let loss = flow_matching_loss(&model, &cache, &obs.state, &actions, &t, &eps, None)?;
            let grads = loss.per_sample.mean_all()?.backward()?;
            debug_assert!(grads.get(vars[0].1.as_tensor()).is_some());
            Ok(())
        })?;
        let naive = median_secs(args.reps, device, || {
            let rep = obs.repeat_rows(n)?;
            let cache = model.prefix_cache(&rep)?.detach();
            let loss = flow_matching_loss(&model, &cache, &rep.state, &robofft_model::pi0::repeat_rows(&actions, n)?, &t, &eps, None)?;
            loss.per_sample.mean_all()?.backward()?;
            Ok(())
        })?;
        let base_t = *base.get_or_insert(fast);
        println!(
            "  FM loss fwd+bwd N_mc={n}     {:>9.2} ms  (×{:.2} of N_mc=1)   naive (prefix per copy) {:>9.2} ms   cached/naive = {:.3}",
            fast * 1e3,
            fast / base_t,
            naive * 1e3,
            fast / naive
        );
    }
    Ok(())
}

/// `robofft bench checkpoint`: one JSON line with the median time of a 10-step ODE chunk (prefix cached)
/// and of one expert-only flow-matching loss forward + backward (one (t, ε) per chunk, VLM frozen, as
/// lerobot's `train_expert_only`), batch `--batch`, and the process's peak RSS — the figures
/// `scripts/bench_lerobot.py` measures for lerobot on the same checkpoint.
fn bench_checkpoint(dir: &std::path::Path, args: &BenchArgs, device: &Device) -> Result<()> {
    let ck = robofft_model::checkpoint::Checkpoint::open(dir)?;
    let cfg = ck.config.clone();
    let mut params = Params::new(ck.load_weights(device)?.tensors);
    params.make_trainable(is_action_expert_param)?;
    let model = Pi0::new(&cfg, &params, device)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let b = args.batch;
    let obs = random_observation(&cfg, b, &mut rng, device)?;
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let noise = gaussian(&mut rng, &[b, h, a], device)?;
    let sample_s = median_secs(args.reps, device, || {
        sample_actions(&model, &obs, &noise, Sampler::Ode { steps: 10 }, &mut rng)?;
        Ok(())
    })?;
    let actions = gaussian(&mut rng, &[b, h, a], device)?;
    let t: Vec<f32> = (0..b).map(|_| rng.random::<f32>()).collect();
    let loss_s = median_secs(args.reps, device, || {
        let cache = model.prefix_cache(&obs)?.detach();
        let loss = flow_matching_loss(&model, &cache, &obs.state, &actions, &t, &noise, None)?;
        loss.per_sample.mean_all()?.backward()?;
        Ok(())
    })?;
    let peak_kb = robofft_run::memory::status_kb("VmHWM:").map_or(f64::NAN, |kb| kb as f64);
    println!(
        "{}",
        serde_json::json!({"impl": "robofft", "batch": b, "threads": candle_core::utils::get_num_threads(), "sample_ms": sample_s * 1e3, "loss_fwd_bwd_ms": loss_s * 1e3, "peak_rss_mib": peak_kb / 1024.0})
    );
    Ok(())
}

/// `robofft bench rl`: the policy-update cost per chunk sample (forward + backward of the policy term, the
/// trainer's own objective; the prefix computed once without a graph in expert scope) of RoboFFT with
/// N_mc = 1, 2, 8 (θ with graph, θ_old and θ_ref without; the paper's VLA settings: α 1, KL β 0.5), against
/// π_RL Flow-SDE (one chain step) and Flow-Noise (all K steps), on the same model and batch.
fn bench_rl(args: &BenchArgs, device: &Device) -> Result<()> {
    use crate::bench_update::UpdateBench;
    use robofft_rl::config::{Redraw, RlConfig, TrainScope};
    let epochs = RlConfig::robofft_vla().ppo.update_epochs;
    println!("robofft bench rl — ms per chunk sample (forward + backward of the policy term), batch {} chunk samples, f32 {}, {} threads, median of {} reps, {} scope, K = {}", args.batch, device_name(device), candle_core::utils::get_num_threads(), args.reps, args.scope, crate::bench_update::BENCH_DENOISE_STEPS);
    let scope =
        TrainScope::from_name(&args.scope).ok_or_else(|| anyhow::anyhow!("--scope: `{}` is not a train scope; choose expert, lora or full", args.scope))?;
    /// What a row times.
    enum Case {
        /// The trainer's objective: `theta_is_old` (first minibatch of an iteration), `frozen` (a later epoch
        /// of per-iteration draws: L_old and L_ref known).
        Objective { rl: Box<RlConfig>, theta_is_old: bool, frozen: bool, reuse: bool },
        /// Flow-Noise evaluated step by step (π_RL: one prefix; ReinFlow: the prefix per step).
        NoiseStepwise { prefix_per_step: bool },
        /// RoboFFT per iteration of `epochs` epochs with per-iteration draws: the mean of rows `first`
        /// (epoch 1, θ_old and θ_ref passes) and `later` (θ only) weighted 1 : epochs − 1.
        Amortised { first: usize, later: usize },
    }
    for name in args.presets.split(',') {
        let cfg = Pi0Config::preset(name.trim()).ok_or_else(|| anyhow::anyhow!("unknown preset `{name}`"))?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let bench = UpdateBench::new(&cfg, args.batch, scope, &mut rng, device)?;
        let b = args.batch;
        let noise_rl = bench.config(RlConfig::pi_rl_flow_noise());
        let mut cases: Vec<(String, Case)> = vec![
            (
                "π_RL Flow-SDE   (1 step)".into(),
                Case::Objective { rl: Box::new(bench.config(RlConfig::pi_rl_flow_sde())), theta_is_old: false, frozen: false, reuse: false },
            ),
            ("Flow-Noise K=4, batched (robofft)".into(), Case::Objective { rl: Box::new(noise_rl.clone()), theta_is_old: false, frozen: false, reuse: false }),
            ("Flow-Noise K=4, stepwise (π_RL)".into(), Case::NoiseStepwise { prefix_per_step: false }),
            ("Flow-Noise K=4, +prefix (ReinFlow)".into(), Case::NoiseStepwise { prefix_per_step: true }),
        ];
        let ns: &[usize] = if args.n_mc.is_empty() { &[1, 2, 8] } else { &args.n_mc };
        for &n in ns {
            let mut rl = bench.config(RlConfig::robofft_vla());
            rl.surrogate.n_mc = n;
            let mut per_epoch = rl.clone();
            per_epoch.surrogate.redraw = Redraw::PerEpoch;
            // The first minibatch of an iteration (θ is θ_old: no separate θ_old pass), any later one of the
            // first epoch (or of every epoch with per-epoch redraws), and a later epoch of per-iteration draws.
            let first = cases.len() + 1;
            cases.push((
                format!("RoboFFT N_mc={n:<2} 1st mb (θ, θ_ref)"),
                Case::Objective { rl: Box::new(per_epoch.clone()), theta_is_old: true, frozen: false, reuse: false },
            ));
            cases.push((
                format!("RoboFFT N_mc={n:<2} (θ, θ_old, θ_ref)"),
                Case::Objective { rl: Box::new(per_epoch), theta_is_old: false, frozen: false, reuse: false },
            ));
            cases.push((
                format!("RoboFFT N_mc={n:<2} epoch ≥ 2 (θ only)"),
                Case::Objective { rl: Box::new(rl), theta_is_old: false, frozen: true, reuse: false },
            ));
            cases.push((format!("RoboFFT N_mc={n:<2} per iteration, {epochs} ep"), Case::Amortised { first, later: first + 1 }));
        }
        // Every row again with the micro-batch's prefix read from the rollout's kept cache (`rl.update.prefix_cache`),
        // where the scope keeps the prefix frozen; `reused[i]` is the row of case i with reuse.
        let mut reused: Vec<(usize, usize)> = Vec::new();
        if !(RlConfig { train_scope: scope, ..RlConfig::robofft_vla() }).prefix_trains() {
            let n_before = cases.len();
            for i in 0..n_before {
                let again = match &cases[i].1 {
                    Case::Objective { rl, theta_is_old, frozen, .. } => {
                        Some(Case::Objective { rl: rl.clone(), theta_is_old: *theta_is_old, frozen: *frozen, reuse: true })
                    }
                    Case::Amortised { first, later } => {
                        let at = |r: usize| reused.iter().find(|(s, _)| *s == r).map(|(_, t)| *t);
                        match (at(*first), at(*later)) {
                            (Some(f), Some(l)) => Some(Case::Amortised { first: f, later: l }),
                            _ => None,
                        }
                    }
                    Case::NoiseStepwise { .. } => None,
                };
                if let Some(c) = again {
                    reused.push((i, cases.len()));
                    let label = format!("{} ↺", cases[i].0);
                    cases.push((label, c));
                }
            }
        }
        println!("\n[{name}]");
        // Every case twice: with the fused CPU kernels (split softmax, GELU) and with candle's composed ops.
        // The kernels are CPU-only: on a GPU both columns would run the same code.
        let mut table: Vec<(String, [f64; 2])> = cases.iter().map(|(l, _)| (l.clone(), [0.0; 2])).collect();
        let settings: &[(usize, bool)] = if device.is_cpu() && !args.fused_only { &[(0, true), (1, false)] } else { &[(0, true)] };
        for &(col, fused) in settings {
            robofft_model::kernels::set_enabled(fused);
            for (row, (_, case)) in cases.iter().enumerate() {
                table[row].1[col] = match case {
                    Case::Objective { rl, theta_is_old, frozen, reuse } => {
                        // A later epoch: the first call keeps the frozen losses in the objective's state, the timed ones reuse them.
                        let mut state = if *frozen { Some(bench.update_state(rl, &mut rng)?) } else { None };
                        if let Some(s) = state.as_mut() {
                            bench.step_with(rl, true, Some(s), *reuse, &mut rng)?;
                        }
                        median_secs(args.reps, device, || bench.step_with(rl, *theta_is_old, state.as_mut(), *reuse, &mut rng))?
                    }
                    Case::NoiseStepwise { prefix_per_step } => median_secs(args.reps, device, || bench.step_flow_noise_stepwise(&noise_rl, *prefix_per_step))?,
                    Case::Amortised { first, later } => (table[*first].1[col] + (epochs - 1) as f64 * table[*later].1[col]) / epochs as f64,
                };
            }
        }
        robofft_model::kernels::set_enabled(true);
        // Rendered at the model's resolution (the arena as the trainer runs it) and at LIBERO's 256×256 cameras
        // (the pre-processing then resizes, as it does on LIBERO).
        let inputs = [cfg.vision.image_size, 256].map(|side| micro_batch_inputs(&cfg, b, side, args.reps, device));
        if settings.len() == 1 {
            for row in &mut table {
                row.1[1] = row.1[0];
            }
        }
        let base: Vec<[f64; 2]> = (0..4).map(|r| table[r].1).collect();
        println!(
            "  {:<40} {:>11} {:>6} {:>6} {:>6} {:>6}   {:>11} {:>6} {:>6} {:>6} {:>6}",
            "", "fused ms", "/SDE", "/Nb", "/Nπ", "/NRF", "composed ms", "/SDE", "/Nb", "/Nπ", "/NRF"
        );
        for (label, t) in &table {
            let ratios = |c: usize| base.iter().map(|r| format!("{:>6.2}", t[c] / r[c])).collect::<Vec<_>>().join(" ");
            println!("  {label:<40} {:>11.2} {}   {:>11.2} {}", t[0] * 1e3 / b as f64, ratios(0), t[1] * 1e3 / b as f64, ratios(1));
        }
        if !reused.is_empty() {
            println!("  ↺: the prefix read from the rollout's kept cache (rl.update.prefix_cache), the row against the same row recomputing it:");
            for &(src, row) in &reused {
                println!(
                    "    {:<40} reused / recomputed {:.3} (fused), {:.3} (composed)",
                    cases[src].0,
                    table[row].1[0] / table[src].1[0],
                    table[row].1[1] / table[src].1[1]
                );
            }
        }
        println!("  (/Nb: robofft's batched Flow-Noise; /Nπ: stepwise as π_RL; /NRF: stepwise with the prefix per step as ReinFlow; per iteration = (epoch 1 + {} × epoch ≥ 2) / {epochs}, epoch 1 timed as its (θ, θ_old, θ_ref) minibatches)", epochs - 1);
        for (side, r) in [cfg.vision.image_size, 256].iter().zip(inputs) {
            let (again, stacked) = r?;
            println!(
                "  micro-batch inputs per chunk sample (arena at {side}×{side}): pre-processed again {:.3} ms (before: in every micro-batch of every epoch, {epochs} × per iteration), stacked from the rollout's rows {:.3} ms (after)",
                again * 1e3 / b as f64,
                stacked * 1e3 / b as f64
            );
        }
        if settings.len() == 1 {
            println!("  (composed columns repeat the fused ones: {})", if device.is_cpu() { "--fused-only" } else { "the fused kernels are CPU-only" });
        }
        if scope == TrainScope::Expert {
            // The same comparison by matrix-product FLOPs (prefix P without a graph, once per micro-batch;
            // a suffix row s forward, 3s with its backward; θ_old and θ_ref rows forward only).
            // The benchmark's observations have LIBERO's layout: the last camera absent, dropped from the prefix.
            let (p, s) = crate::bench_update::forward_flops(&cfg, if cfg.num_cameras > 1 { cfg.num_cameras - 1 } else { 1 });
            let k = crate::bench_update::BENCH_DENOISE_STEPS as f64;
            let (sde, noise, reinflow) = (p + 3.0 * s, p + 3.0 * k * s, k * p + 3.0 * k * s);
            let g = |x: f64| if x >= 1e9 { format!("{:.1} GFLOP", x / 1e9) } else { format!("{:.2} MFLOP", x / 1e6) };
            println!(
                "  FLOP count (matrix products): prefix {}, suffix row {} forward; Flow-SDE {}, Flow-Noise {} (ReinFlow {}) per chunk sample",
                g(p),
                g(s),
                g(sde),
                g(noise),
                g(reinflow)
            );
            for &n in ns {
                let n = n as f64;
                let (later, per_epoch) = (p + 3.0 * n * s, p + 5.0 * n * s);
                let per_iter = later + 2.0 * n * s / epochs as f64;
                println!(
                    "    RoboFFT N_mc={n:<2}: per iteration /SDE {:.2} /Nπ {:.2} /NRF {:.2}; epoch ≥ 2 /SDE {:.2}; redrawn every epoch /SDE {:.2}",
                    per_iter / sde,
                    per_iter / noise,
                    per_iter / reinflow,
                    later / sde,
                    per_epoch / sde
                );
                // Reused (↺): the prefix term leaves every row of the update; the suffix rows stay.
                let (later_r, per_iter_r, sde_r) = (3.0 * n * s, 3.0 * n * s + 2.0 * n * s / epochs as f64, 3.0 * s);
                println!(
                    "    RoboFFT N_mc={n:<2} ↺: per iteration {:.3}× of recomputed, epoch ≥ 2 {:.3}×; per iteration /SDE↺ {:.2}",
                    per_iter_r / per_iter,
                    later_r / later,
                    per_iter_r / sde_r
                );
            }
        }
    }
    Ok(())
}

/// Seconds to build one micro-batch's model inputs from `b` arena observations at `cfg`'s camera layout,
/// rendered `side` pixels square: pre-processed
/// from the environment observations (what every micro-batch did before the rollout kept its rows) against
/// stacked from the rows the rollout keeps.
fn micro_batch_inputs(cfg: &Pi0Config, b: usize, side: usize, reps: usize, device: &Device) -> Result<(f64, f64)> {
    use robofft_env::VecEnv;
    // The I/O alone (built-in tokenizer, neutral norm stats): no second set of weights beside the benchmark's
    // model (14 GB more at the real size).
    let io = robofft_policy::PolicyIo::new(
        cfg.clone(),
        robofft_model::tokenizer::PromptTokenizer::tiny(cfg.vocab_size)?,
        robofft_model::norm_stats::NormStats::neutral(cfg.state_dim, cfg.action_dim),
    );
    let mut env = robofft_env::arena::Arena::new(robofft_env::arena::ArenaConfig { image_size: side, ..robofft_rl::builtin::arena_config(cfg) }, b);
    let env_obs = env.reset_batch(&(0..b).map(|i| (i, i as u64)).collect::<Vec<_>>())?;
    let refs: Vec<&robofft_env::EnvObservation> = env_obs.iter().collect();
    let rows = robofft_rl::inputs::ModelInput::rows(&io.observation(&refs, device)?)?;
    let row_refs: Vec<&robofft_rl::inputs::ModelInput> = rows.iter().collect();
    let again = median_secs(reps.max(5), device, || io.observation(&refs, device).map(|_| ()))?;
    let stacked = median_secs(reps.max(5), device, || robofft_rl::inputs::ModelInput::stack(&row_refs, device).map(|_| ()))?;
    Ok((again, stacked))
}
