//! Behaviour cloning with the flow-matching loss on the built-in task's demonstrations, so that RL starts
//! from a policy that succeeds sometimes — as a few-shot SFT checkpoint does on LIBERO.
//! Norm stats are computed from the demonstrations (mean/std of state and of the env action dims), as
//! openpi's `compute_norm_stats` does, and stored with the checkpoint.

use crate::flow_policy::PolicyArchitecture;
use crate::optim::{scheduled_lr, AdamW, AdamWConfig, GradAccumulator};
use crate::surrogate::element_weights;
use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use robofft_env::arena::{Arena, ArenaConfig, ArenaEpisode, Demonstrator};
use robofft_env::EnvObservation;
use robofft_model::norm_stats::{NormStats, Stats};
use robofft_model::Params;
use robofft_policy::policy_io::PolicyIo;

/// One demonstration sample: the observation and the next `horizon` environment actions.
#[derive(Clone)]
pub struct DemoSample {
    pub obs: EnvObservation,
    pub actions: Vec<Vec<f32>>,
}

/// Runs the demonstrator for `episodes` episodes (ids `first_episode..`). The demonstrator keeps acting past
/// the end of an episode so that every recorded step has a full chunk of future actions.
pub fn collect_demos(arena_cfg: &ArenaConfig, demo: &Demonstrator, episodes: usize, first_episode: u64, horizon: usize, seed: u64) -> Vec<DemoSample> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut arena = Arena::new(arena_cfg.clone(), 1);
    let mut out = Vec::new();
    for e in 0..episodes {
        arena.episodes[0] = ArenaEpisode::sample(first_episode + e as u64);
        let plan = demo.plan(&arena.episodes[0], arena_cfg.max_step, &mut rng);
        let mut obs = Vec::new();
        let mut acts = Vec::new();
        let mut end = None;
        for t in 0..arena_cfg.max_steps + horizon {
            if end.is_none() {
                obs.push(arena.observe(0));
            }
            let a = demo.act(arena.episodes[0].agent, &plan, t, &mut rng);
            let o = arena.apply(0, &a);
            arena.episodes[0].done = false;
            acts.push(a);
            if end.is_none() && o.done() {
                end = Some(t + 1);
            }
        }
        for (t, o) in obs.into_iter().enumerate() {
            out.push(DemoSample { obs: o, actions: acts[t..t + horizon].to_vec() });
        }
    }
    out
}

/// Mean, std and the 1 % / 99 % quantiles (what openpi's `compute_norm_stats` writes, π0.5 normalises with
/// the quantiles), exact over the rows: numpy's linear-interpolation quantile.
fn stats(rows: impl Iterator<Item = Vec<f32>>, dim: usize) -> Stats {
    let mut cols: Vec<Vec<f64>> = vec![Vec::new(); dim];
    for r in rows {
        for (d, col) in cols.iter_mut().enumerate() {
            col.push(r[d] as f64);
        }
    }
    let mut mean = Vec::with_capacity(dim);
    let mut std = Vec::with_capacity(dim);
    let (mut q01, mut q99) = (Vec::with_capacity(dim), Vec::with_capacity(dim));
    for col in &mut cols {
        let n = col.len().max(1) as f64;
        let m = col.iter().sum::<f64>() / n;
        mean.push(m as f32);
        std.push((col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt() as f32);
        col.sort_by(f64::total_cmp);
        let quantile = |q: f64| -> f32 {
            if col.is_empty() {
                return 0.0;
            }
            let pos = q * (col.len() - 1) as f64;
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            (col[lo] + (col[hi] - col[lo]) * (pos - lo as f64)) as f32
        };
        q01.push(quantile(0.01));
        q99.push(quantile(0.99));
    }
    Stats { mean, std, q01: Some(q01), q99: Some(q99), min: None, max: None }
}

pub fn norm_stats_from_demos(demos: &[DemoSample], state_dim: usize, action_dim: usize) -> NormStats {
    NormStats { state: stats(demos.iter().map(|d| d.obs.state.clone()), state_dim), actions: stats(demos.iter().flat_map(|d| d.actions.clone()), action_dim) }
}

#[derive(Debug, Clone)]
pub struct PretrainConfig {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup: usize,
    pub seed: u64,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self { steps: 3000, batch_size: 32, lr: 3e-3, warmup: 100, seed: 0 }
    }
}

/// Full-scope flow-matching BC (`FlowPolicy::behaviour_cloning_loss`; π0: openpi's `compute_loss`, t ~ Beta(1.5, 1), one (t, ε) per chunk), loss on
/// the env action dims only (lerobot's convention). Returns the trained constants and the loss curve.
/// `on_step(step, loss)` is called after every optimiser step (progress display).
#[allow(clippy::too_many_arguments)]
pub fn pretrain(
    model_cfg: &dyn PolicyArchitecture,
    params: Params,
    io: &PolicyIo,
    demos: &[DemoSample],
    env_dims: usize,
    cfg: &PretrainConfig,
    device: &Device,
    on_step: &dyn Fn(usize, f32),
) -> Result<(Params, Vec<f32>)> {
    let mut params = params;
    let vars = params.make_trainable(|_| true)?;
    let model = model_cfg.build(&params, device)?;
    let mut opt = AdamW::new(vars.clone(), AdamWConfig { lr: cfg.lr, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 1e-4 })?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed);
    let (h, a) = (model.action_horizon(), model.action_dim());
    let w = (element_weights(h, a, h, env_dims, device)? / h as f64)?; // mean over steps × env dims
    let mut order: Vec<usize> = (0..demos.len()).collect();
    let mut pos = order.len();
    let mut curve = Vec::with_capacity(cfg.steps);
    for step in 0..cfg.steps {
        crate::interrupt::check()?;
        if pos + cfg.batch_size > order.len() {
            order.shuffle(&mut rng);
            pos = 0;
        }
        let idx = &order[pos..pos + cfg.batch_size.min(order.len())];
        pos += idx.len();
        let batch: Vec<&EnvObservation> = idx.iter().map(|&i| &demos[i].obs).collect();
        let obs = io.observation(&batch, device)?;
        let mut act = Vec::with_capacity(idx.len() * h * a);
        for &i in idx {
            for s in &demos[i].actions {
                act.extend(io.model_action(s, &demos[i].obs.state)?);
            }
        }
        let actions = Tensor::from_vec(act, (idx.len(), h, a), device)?;
        let loss = model.behaviour_cloning_loss(&obs, &actions, &w, &mut rng)?;
        curve.push(loss.to_scalar::<f32>()?);
        let grads = loss.backward()?;
        let mut acc = GradAccumulator::new(vars.len());
        acc.add(&vars, &grads)?;
        acc.clip_global_norm(1.0)?;
        opt.set_lr(scheduled_lr(cfg.lr, step, cfg.warmup, cfg.steps, 0.1));
        opt.apply(&acc.grads)?;
        on_step(step + 1, *curve.last().expect("pushed above"));
    }
    drop(model);
    Ok((params.snapshot()?, curve))
}
