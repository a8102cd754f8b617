//! `robofft bench robomimic-update`: the paper's efficiency claims on Robomimic (its appendix: per-iteration training
//! time, policy + value updates, rollouts excluded; RoboFFT-F 1.53× faster than ReinFlow on average, RoboFFT-D
//! 38.0× faster than DPPO on the four state tasks). Every method runs its own objective (`robofft_rl::algorithm`,
//! the trainer's code) on its family's Robomimic network at each task's widths, with each method's preset:
//! - flow (ReinFlow's flow MLP, batch 10 000 chunk samples per optimiser step): RoboFFT-F N_mc 1 (Square 2),
//!   10 epochs, the surrogate's L_old once per iteration; ReinFlow K = 4 chain steps per sample, 5 epochs, its
//!   noise net, the old log-prob from the rollout;
//! - diffusion (DPPO's diffusion MLP, the last 10 of 20 DDPM steps finetuned): RoboFFT-D N_mc 16, batch 2 500,
//!   10 epochs, L_old once per iteration; DPPO the 10 transitions of each chain, batch 7 500 transitions (Square,
//!   Transport 10 000), 10 epochs (Transport 5), θ_old's log-likelihoods once per iteration.
//!
//! One optimiser step of each is timed side by side (median of `reps`), then projected onto an iteration of the
//! paper's data (50 envs × n_steps chunk decisions: 300 / 300 / 400 / 400, each `rl.ppo.repeat_samples` times per
//! epoch — 10 for both flow methods, ReinFlow's trainer; early stopping by target KL not counted) and compared with
//! the ratio of multiply-adds.

use crate::bench::device_name;
use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use robofft_libero_bridge::robomimic_env::Task;
use robofft_model::flow::gaussian;
use robofft_model::flow_mlp::{BundleConfig, FlowMlpConfig};
use robofft_model::Observation;
use robofft_rl::algorithm::{objective, MicroBatch, Models};
use robofft_rl::algorithms::dppo::DppoSample;
use robofft_rl::algorithms::flow_noise::FlowNoiseSample;
use robofft_rl::config::{Algorithm, RlConfig};
use robofft_rl::critic::{value_loss, ValueHead};
use robofft_rl::flow_policy::PolicyArchitecture;
use robofft_rl::optim::{AdamW, AdamWConfig, GradAccumulator};
use robofft_rl::pi_rl::{reinflow_rollout, ChainStd};
use robofft_rl::policies::diffusion_mlp::DiffusionMlpConfig;
use robofft_rl::rollout::{executed_mask, plain_sample, SampleRecord};

/// The four methods the paper times, two per policy family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Method {
    RobofftF,
    Reinflow,
    RobofftD,
    Dppo,
}

impl Method {
    fn diffusion(self) -> bool {
        matches!(self, Method::RobofftD | Method::Dppo)
    }
}

/// The paper's chunk decisions per env per iteration (DPPO's n_steps) and envs.
fn decisions_per_iteration(task: Task) -> usize {
    50 * match task {
        Task::Lift | Task::Can => 300,
        Task::Square | Task::Transport => 400,
    }
}

/// The method's preset at `task`'s settings (the paper's and DPPO's per-task exceptions).
fn preset(method: Method, task: Task) -> RlConfig {
    let wide = matches!(task, Task::Square | Task::Transport);
    let mut c = match method {
        Method::RobofftF => RlConfig::robomimic_robofft(),
        Method::Reinflow => RlConfig::robomimic_reinflow(),
        Method::RobofftD => RlConfig::robomimic_robofft_d(),
        Method::Dppo => RlConfig::robomimic_dppo(),
    };
    c.rollout.replan_steps = task.act_steps();
    match method {
        Method::RobofftF if task == Task::Square => c.surrogate.n_mc = 2,
        Method::RobofftF if task == Task::Transport => c.surrogate.alpha_ratio = 1.0,
        Method::RobofftD if wide => c.surrogate.alpha_ratio = 0.5,
        Method::Dppo if wide => {
            // 10 000 transitions per minibatch = 1 000 chains of 10; Transport 5 epochs.
            (c.ppo.minibatch_size, c.ppo.micro_batch_size) = (1_000, 1_000);
            if task == Task::Transport {
                c.ppo.update_epochs = 5;
            }
        }
        _ => {}
    }
    c
}

/// Network passes per chunk sample of one iteration: (θ's, with backward; frozen forwards). A DPPO chain's K
/// transitions are K passes; a surrogate's N_mc draws N_mc.
fn passes(rl: &RlConfig, ft_steps: usize) -> (f64, f64) {
    let e = rl.ppo.update_epochs as f64;
    match rl.algorithm {
        Algorithm::Reinflow => (e * rl.rollout.denoise_steps as f64, 0.0),
        Algorithm::Dppo => (e * ft_steps as f64, ft_steps as f64),
        _ => (e * rl.surrogate.n_mc as f64, rl.surrogate.n_mc as f64),
    }
}

struct Timed {
    step_s: f64,
    iteration_s: f64,
    macs: f64,
}

fn time_method(task: Task, method: Method, reps: usize, device: &Device) -> Result<Timed> {
    let rl = preset(method, task);
    let algorithm = rl.algorithm;
    let (h, a, d) = (task.act_steps(), task.action_dim(), task.obs_dim());
    let (network, diffusion) = if method.diffusion() {
        let c = DiffusionMlpConfig::dppo(task.name(), d, h, a);
        (c.network, Some(c.diffusion))
    } else {
        (FlowMlpConfig::reinflow(d, h, a), None)
    };
    let ft_steps = diffusion.as_ref().map_or(0, |d| d.ft_denoising_steps);
    let mut arch = BundleConfig {
        kind: String::new(),
        architecture: network.clone(),
        n_action_steps: h,
        normalization: robofft_model::norm_stats::NormMode::MinMax,
        env: None,
        diffusion,
    };
    arch.kind = arch.bundle_type().into();
    let mut params = network.random_params(0, device)?;
    arch.prepare_finetuning(&mut params)?;
    let vars = params.make_trainable(|n| arch.trains(rl.train_scope, n))?;
    let theta = arch.build(&params, device)?;
    let old = arch.build(&params.snapshot()?, device)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let obj = objective(algorithm);
    let head = obj.build_noise_head(theta.feature_width(), h, a, &rl, &mut rng, device)?;
    let value = ValueHead::new(theta.critic_width(), &rl.critic.hidden, &mut rng, device)?;
    let batch = rl.ppo.minibatch_size;
    let micro = rl.ppo.micro_batch_size;
    let obs_of = |n: usize, rng: &mut rand::rngs::StdRng| -> Result<Observation> {
        Ok(Observation {
            images: Tensor::zeros((n, 0, 3, 0, 0), DType::F32, device)?,
            image_masks: vec![vec![]; n],
            tokens: Tensor::zeros((n, 0), DType::U32, device)?,
            token_masks: vec![vec![]; n],
            state: gaussian(rng, &[n, d], device)?.tanh()?,
        })
    };
    let mask = executed_mask(h, a, h, a, device)?;
    // The micro-batches of one minibatch, each with what the method's own rollout would have kept.
    let mut mbs = Vec::new();
    for start in (0..batch).step_by(micro) {
        let n = micro.min(batch - start);
        let obs = obs_of(n, &mut rng)?;
        let cache = theta.detach(&theta.condition(&obs)?)?;
        let noise = gaussian(&mut rng, &[n, h, a], device)?;
        let (actions, records) = match (&head, method) {
            (Some(hd), _) => {
                let s = reinflow_rollout(&*theta, ChainStd::Learned(hd), &cache, &obs.state, &noise, rl.rollout.denoise_steps, &mask, &mut rng)?;
                (s.actions.clone(), FlowNoiseSample::records(&s)?)
            }
            (None, Method::Dppo) => {
                let chain_of = theta.denoising_chain().expect("a diffusion policy");
                let (actions, chain) = chain_of.sample_chain(&cache, &noise, 0.1, &mut rng)?;
                (actions.detach(), DppoSample::records(&chain)?)
            }
            // Detached: a rollout's chunks reach the update as data, never with the sampling chain's graph.
            (None, _) => {
                let actions = plain_sample(&rl.rollout, &*theta, &cache, &obs.state, &noise, &mask, &mut rng)?;
                (actions.detach(), vec![SampleRecord::default(); n])
            }
        };
        let advantages = gaussian(&mut rng, &[n], device)?;
        let returns = gaussian(&mut rng, &[n], device)?;
        mbs.push((MicroBatch { obs, actions, advantages, records, env_dims: a, samples: (start..start + n).collect() }, returns));
    }
    let mut actor_vars = vars.clone();
    if let Some(hd) = &head {
        actor_vars.extend(hd.mlp.vars.iter().cloned());
    }
    let cfg = AdamWConfig { lr: 1e-9, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.0 };
    let mut actor_opt = AdamW::new(actor_vars.clone(), cfg)?;
    let mut critic_opt = AdamW::new(value.mlp.vars.clone(), cfg)?;
    let models = Models { theta: &*theta, old: &*old, reference: &*old, noise_head: head.as_ref(), anchor: None, theta_is_old: false, prefix_trains: true };
    // The objective's per-update state (RoboFFT-F's L_old of the iteration's draws) kept across the timed steps:
    // the later epochs' steps, which are all but one of an iteration's.
    let mut state = obj.begin_update(&rl, batch, &mut rng)?;
    let mut step = || -> Result<()> {
        let mut acc = GradAccumulator::new(actor_vars.len());
        let mut vacc = GradAccumulator::new(value.mlp.vars.len());
        for (mb, returns) in &mbs {
            let cache = models.theta_cache(&mb.obs)?;
            let pl = obj.policy_loss(&rl, &models, &cache, mb, &mut state, &mut rng)?;
            acc.add(&actor_vars, &pl.loss.backward()?)?;
            let v = value.forward(&theta.critic_features(&cache, &mb.obs.state)?)?;
            let (vl, _) = value_loss(&v, &v.detach(), returns, rl.critic.value_clip, rl.critic.huber_delta)?;
            vacc.add(&value.mlp.vars, &vl.backward()?)?;
        }
        actor_opt.apply(&acc.grads)?;
        critic_opt.apply(&vacc.grads)?;
        device.synchronize()?;
        Ok(())
    };
    step()?; // warm-up (and RoboFFT-F's first epoch: L_old)
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = std::time::Instant::now();
        step()?;
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(|x, y| x.total_cmp(y));
    let step_s = times[times.len() / 2];
    let decisions = decisions_per_iteration(task);
    let samples = decisions as f64;
    // The epoch's rows: every decision `rl.ppo.repeat_samples` times (ReinFlow's trainer, both flow methods).
    let rows = robofft_rl::trainer::epoch_rows(decisions, rl.ppo.repeat_samples, batch).len() as f64;
    let steps_per_epoch = (rows / batch as f64).ceil();
    let iteration_s = step_s * steps_per_epoch * rl.ppo.update_epochs as f64;
    // Multiply-adds per iteration: velocity passes (backward ≈ 2 forwards), the noise net's per chain step, and the
    // critic's forward and backward per epoch.
    let (train, frozen) = passes(&rl, ft_steps);
    let v = network.macs_per_velocity() as f64;
    let noise =
        head.as_ref().map_or(0.0, |hd| hd.mlp.vars.iter().filter(|(n, _)| n.ends_with("weight")).map(|(_, w)| w.as_tensor().elem_count() as f64).sum::<f64>());
    let critic: f64 = value.mlp.vars.iter().filter(|(n, _)| n.ends_with("weight")).map(|(_, w)| w.as_tensor().elem_count() as f64).sum();
    let noise_passes = if method == Method::Reinflow { train } else { 0.0 };
    let macs = rows * (3.0 * train * v + 3.0 * noise_passes * noise + 3.0 * rl.ppo.update_epochs as f64 * critic) + samples * frozen * v;
    Ok(Timed { step_s, iteration_s, macs })
}

/// Prints, per task and family, one optimiser step of each method and the projected iteration, side by side, and
/// the ratios.
pub fn run(tasks: &[Task], reps: usize, device: &Device) -> Result<()> {
    println!(
        "robofft bench robomimic-update — policy + value update of one iteration at the paper's sizes, rollouts excluded; {} {} threads, median of {reps} optimiser steps",
        device_name(device),
        candle_core::utils::get_num_threads()
    );
    for (ours, theirs, name, theirs_name, paper) in
        [(Method::RobofftF, Method::Reinflow, "RoboFFT-F", "ReinFlow", 1.53), (Method::RobofftD, Method::Dppo, "RoboFFT-D", "DPPO", 38.0)]
    {
        println!();
        println!("| task | {name} step | {theirs_name} step | {name} iteration | {theirs_name} iteration | time ratio {theirs_name}/{name} | MAC ratio |");
        println!("|---|---:|---:|---:|---:|---:|---:|");
        let mut ratios = Vec::new();
        for &task in tasks {
            let r = time_method(task, ours, reps, device)?;
            let f = time_method(task, theirs, reps, device)?;
            let ratio = f.iteration_s / r.iteration_s;
            ratios.push(ratio);
            println!(
                "| {} | {:.2} s | {:.2} s | {:.0} s | {:.0} s | {ratio:.2}× | {:.2}× |",
                task.name(),
                r.step_s,
                f.step_s,
                r.iteration_s,
                f.iteration_s,
                f.macs / r.macs
            );
        }
        let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
        println!("mean time ratio {theirs_name}/{name} over {} task(s): {mean:.2}× (the paper: {paper}× on average over the four state tasks)", ratios.len());
    }
    Ok(())
}
