//! The RL loop, its steps in order (CleanRL style): snapshot θ_old → collect rollouts → GAE → update epochs
//! over minibatches (micro-batches accumulate gradients) → metrics. One `Trainer` serves every algorithm:
//! only the per-sample log-ratio (and its extra terms) differs between RoboFFT and the π_RL baselines.

use crate::algorithm::{objective, CheckedRlConfig, MicroBatch, Models, PolicyLoss, UpdateState};
use crate::critic::{value_loss, ValueHead};
use crate::flow_policy::{Conditioning, FlowPolicy, PolicyArchitecture};
use crate::gae::{explained_variance, normalize, RunningRewardScale};
use crate::optim::{AdamW, AdamWConfig, GradAccumulator};
use crate::pi_rl::NoiseHead;
use crate::ppo::RatioStats;
use crate::rollout::{collect, compute_advantages, scale_rewards, ChunkSample, KeepPrefix, Policy};
use anyhow::{Context, Result};
use candle_core::{Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use robofft_env::VecEnv;
use robofft_model::Params;
use robofft_policy::policy_io::PolicyIo;
use std::collections::BTreeMap;
use std::time::Instant;

use crate::metrics as key;
pub use crate::metrics::Metrics;

/// A named scalar of a micro-batch, averaged over the iteration.
type Metric = (String, f64);

/// What `Trainer::prefix_plan` decided for an iteration's prefixes.
pub struct PrefixPlan {
    /// `Some`: the rollout keeps each sample's prefix (within the budget); `None`: the update recomputes.
    pub keep: Option<KeepPrefix>,
    /// The decision in words, for the run's first lines and `info`.
    pub why: String,
    /// Bytes one chunk sample's kept prefix takes (0: the policy keeps none).
    pub row_bytes: usize,
}

/// One iteration's rollout, advantages filled in, ready for the update.
pub struct Rollout {
    pub samples: Vec<ChunkSample>,
    /// The rollout's metrics (success, lengths, env steps, explained variance, time).
    pub metrics: Metrics,
    /// Action width of the environment.
    pub env_dims: usize,
}

pub struct Trainer {
    /// The configuration, checked once before the trainer could be built (`RlConfig::checked`).
    pub cfg: CheckedRlConfig,
    pub params: Params,
    /// θ.
    pub model: Box<dyn FlowPolicy>,
    /// The frozen initial policy (KL reference).
    pub reference: Box<dyn FlowPolicy>,
    pub actor_vars: Vec<(String, Var)>,
    pub value_head: ValueHead,
    pub noise_head: Option<NoiseHead>,
    /// RoboFFT-D's best-evaluation anchor, when `rl.surrogate.anchor_weight` > 0.
    pub anchor: Option<Anchor>,
    actor_opt: AdamW,
    critic_opt: AdamW,
    pub iteration: usize,
    /// Called after every optimiser step of an update with (steps done, steps planned).
    pub on_update_step: Option<Box<dyn Fn(usize, usize)>>,
    /// Called as each rollout episode ends with (episodes ended, episodes planned) of the iteration.
    pub on_rollout_episode: Option<Box<dyn Fn(usize, usize)>>,
    episode_counter: u64,
    /// DPPO's running reward scale (`rl.critic.reward_scale_running`): its moments over every iteration so far.
    pub reward_scale: RunningRewardScale,
    /// Optimiser steps skipped in a row for a non-finite loss or gradient.
    nonfinite_streak: usize,
    rng: rand::rngs::StdRng,
    device: Device,
}

/// RoboFFT-D's best-evaluation anchor: a frozen copy of the policy (the pretrained one at first), refreshed to θ
/// whenever a held-out evaluation's success is no worse than the best recorded.
pub struct Anchor {
    pub model: Box<dyn FlowPolicy>,
    /// Its weights: θ's trainable tensors as of its last refresh (the frozen ones are shared with θ_ref).
    pub params: Params,
    /// The best held-out success so far (−∞ before the first evaluation).
    pub best: f64,
}

#[derive(Default)]
struct Running {
    sums: BTreeMap<String, f64>,
    counts: BTreeMap<String, f64>,
    mins: BTreeMap<String, f64>,
    maxs: BTreeMap<String, f64>,
}

impl Running {
    fn add(&mut self, k: &str, v: f64) {
        if v.is_finite() {
            *self.sums.entry(k.into()).or_default() += v;
            *self.counts.entry(k.into()).or_default() += 1.0;
        }
    }
    fn extreme(&mut self, k: &str, lo: f64, hi: f64) {
        let m = self.mins.entry(k.into()).or_insert(f64::INFINITY);
        *m = m.min(lo);
        let m = self.maxs.entry(k.into()).or_insert(f64::NEG_INFINITY);
        *m = m.max(hi);
    }
    fn into_metrics(self, out: &mut Metrics) {
        for (k, s) in &self.sums {
            out.insert(k.clone(), s / self.counts[k]);
        }
        for (k, v) in self.mins {
            out.insert(format!("{k}_min"), v);
        }
        for (k, v) in self.maxs {
            out.insert(format!("{k}_max"), v);
        }
    }
}

impl Trainer {
    /// `params` are the pretrained weights (constants); the train scope decides which become `Var`s.
    /// `arch` is the policy's architecture (π0: its `Pi0Config`). `cfg`'s own values are checked already; what
    /// depends on the model (the action horizon, memory) is checked here.
    pub fn new(cfg: CheckedRlConfig, arch: &dyn PolicyArchitecture, mut params: Params, device: &Device) -> Result<Self> {
        let horizon = arch.action_horizon();
        if cfg.rollout.replan_steps > horizon {
            anyhow::bail!("rl.rollout.replan_steps = {} is out of range (1 to the model's action horizon, {horizon})", cfg.rollout.replan_steps);
        }
        arch.check_memory(&cfg).map_err(|e| anyhow::anyhow!("{e}"))?;
        if cfg.uses_critic() && cfg.critic.warmup_iters >= cfg.iterations {
            // Not an error: a short first leg of a run that is resumed for more iterations is a normal thing to do.
            tracing::warn!(
                "rl.critic.warmup_iters = {} ≥ rl.iterations = {}: these iterations train the critic only, the policy stays as it starts",
                cfg.critic.warmup_iters,
                cfg.iterations
            );
        }
        arch.prepare_finetuning(&mut params)?;
        let reference_params = params.clone();
        let scope = cfg.train_scope;
        if scope == crate::config::TrainScope::Lora {
            // θ = base + adapters with B = 0: it starts exactly at θ_ref, which shares the base and has none.
            arch.add_lora(&mut params, &cfg, cfg.seed ^ 0x4c6f5241, device)?;
        }
        let actor_vars = params.make_trainable(|name| arch.trains(scope, name))?;
        let model = arch.build(&params, device)?;
        crate::algorithm::check_policy_family(&cfg, model.family(), "the policy")?;
        let reference = arch.build(&reference_params, device)?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed);
        let width = model.feature_width();
        let value_head = ValueHead::new(model.critic_width(), &cfg.critic.hidden, &mut rng, device)?;
        let noise_head = objective(cfg.algorithm).build_noise_head(width, model.action_horizon(), model.action_dim(), &cfg, &mut rng, device)?;
        let adam =
            |lr| AdamWConfig { lr, beta1: cfg.optim.adam_beta1, beta2: cfg.optim.adam_beta2, eps: cfg.optim.adam_eps, weight_decay: cfg.optim.weight_decay };
        let mut actor_all = actor_vars.clone();
        if let Some(nh) = &noise_head {
            actor_all.extend(nh.mlp.vars.iter().cloned());
        }
        let anchor = match cfg.surrogate.anchor_weight > 0.0 {
            true => Some(Anchor { model: arch.build(&reference_params, device)?, params: reference_params.clone(), best: f64::NEG_INFINITY }),
            false => None,
        };
        let actor_opt = AdamW::new(actor_all, adam(cfg.optim.actor_lr))?;
        let critic_opt = AdamW::new(value_head.mlp.vars.clone(), adam(cfg.optim.value_lr))?;
        Ok(Self {
            cfg,
            params,
            model,
            reference,
            actor_vars,
            value_head,
            noise_head,
            anchor,
            actor_opt,
            critic_opt,
            iteration: 0,
            on_update_step: None,
            on_rollout_episode: None,
            episode_counter: 0,
            reward_scale: RunningRewardScale::default(),
            nonfinite_streak: 0,
            rng,
            device: device.clone(),
        })
    }

    /// Records a held-out evaluation's success: RoboFFT-D's anchor becomes a frozen copy of θ when `success` is no
    /// worse than the best so far (the paper's `SR_eval(θ) ≥ SR_best`). Returns whether it was refreshed (`None`
    /// without an anchor).
    pub fn record_evaluation(&mut self, success: f64) -> Result<Option<bool>> {
        let Some(anchor) = self.anchor.as_mut() else { return Ok(None) };
        if success < anchor.best {
            return Ok(Some(false));
        }
        anchor.params = self.params.snapshot()?;
        anchor.model = self.model.with_params(&anchor.params)?;
        anchor.best = success;
        Ok(Some(true))
    }

    /// Restores the anchor from a training state: its trainable tensors and best success.
    pub(crate) fn restore_anchor(&mut self, tensors: &std::collections::HashMap<String, Tensor>, best: f64) -> Result<()> {
        let Some(anchor) = self.anchor.as_mut() else { return Ok(()) };
        let mut all = anchor.params.tensors().clone();
        for (name, v) in &self.actor_vars {
            let t = tensors.get(name).ok_or_else(|| anyhow::anyhow!("the training state lacks the anchor's `{name}`"))?;
            anyhow::ensure!(t.dims() == v.as_tensor().dims(), "the anchor's `{name}` has shape {:?}, the model's {:?}", t.dims(), v.as_tensor().dims());
            all.insert(name.clone(), t.clone());
        }
        anchor.params = Params::new(all);
        anchor.model = self.model.with_params(&anchor.params)?;
        anchor.best = best;
        Ok(())
    }

    /// The names of trainable tensors (policy, heads) that hold NaN or ±inf; empty when a checkpoint is safe.
    pub fn non_finite_tensors(&self) -> Result<Vec<String>> {
        let heads = self.value_head.mlp.vars.iter().chain(self.noise_head.iter().flat_map(|h| h.mlp.vars.iter()));
        let mut bad = Vec::new();
        for (name, v) in self.actor_vars.iter().chain(heads) {
            if !robofft_model::all_finite(v.as_tensor())? {
                bad.push(name.clone());
            }
        }
        Ok(bad)
    }

    pub fn actor_optimizer(&self) -> &AdamW {
        &self.actor_opt
    }
    pub fn critic_optimizer(&self) -> &AdamW {
        &self.critic_opt
    }
    pub fn actor_optimizer_mut(&mut self) -> &mut AdamW {
        &mut self.actor_opt
    }
    pub fn critic_optimizer_mut(&mut self) -> &mut AdamW {
        &mut self.critic_opt
    }
    pub fn episode_counter(&self) -> u64 {
        self.episode_counter
    }
    pub fn set_episode_counter(&mut self, c: u64) {
        self.episode_counter = c;
    }

    /// θ with its heads, as a rollout calls it.
    pub fn policy<'a>(&'a self, io: &'a PolicyIo) -> Policy<'a> {
        let value_head = self.cfg.uses_critic().then_some(&self.value_head);
        let keep_prefix = self.prefix_plan().keep;
        Policy { model: self.model.as_ref(), io, value_head, noise_head: self.noise_head.as_ref(), objective: objective(self.cfg.algorithm), keep_prefix }
    }

    /// Whether this iteration's rollout keeps each sample's prefix for the update (`rl.update.prefix_cache`),
    /// and why: only where that is exact — the prefix frozen for the whole iteration (expert scope, LoRA on the
    /// action expert only), so θ, θ_old and θ_ref all have the rollout's — and, under `auto`, within
    /// `prefix_cache_budget` of the memory free now on the policy's device (free device memory on a GPU,
    /// MemAvailable on the CPU; capped by `ROBOFFT_MEMORY_GIB`).
    pub fn prefix_plan(&self) -> PrefixPlan {
        use crate::config::PrefixCacheMode;
        let u = &self.cfg.update;
        let dtype = u.prefix_cache_dtype.dtype();
        let row = self.model.conditioning_row_bytes(dtype);
        let mb = row as f64 / 1e6;
        let plan = |keep, why: String| PrefixPlan { keep, why, row_bytes: row };
        if u.prefix_cache == PrefixCacheMode::Recompute {
            return plan(None, "recomputed for every micro-batch (rl.update.prefix_cache = \"recompute\")".into());
        }
        if self.cfg.prefix_trains() {
            return plan(
                None,
                format!(
                    "recomputed for every micro-batch: train_scope = \"{}\" trains the prefix, so each step's θ needs its own",
                    self.cfg.train_scope.name()
                ),
            );
        }
        if row == 0 {
            return plan(None, "recomputed for every micro-batch: this policy keeps no conditioning rows".into());
        }
        match u.prefix_cache {
            PrefixCacheMode::Reuse => plan(
                Some(KeepPrefix { dtype, budget_bytes: None }),
                format!("reused from the rollout ({mb:.1} MB per chunk sample, {dtype:?}; rl.update.prefix_cache = \"reuse\")"),
            ),
            _ => match robofft_model::config::free_memory_gib(self.model.device()) {
                Some(gib) => {
                    let budget = gib * f64::from(1u32 << 30) * u.prefix_cache_budget;
                    plan(
                        Some(KeepPrefix { dtype, budget_bytes: Some(budget as u64) }),
                        format!(
                            "reused from the rollout while the kept caches fit {:.1} GB ({} of the {gib:.1} GiB free on {}; {mb:.1} MB per chunk sample, {dtype:?}), else recomputed",
                            budget / 1e9,
                            u.prefix_cache_budget,
                            if self.model.device().is_cuda() { "the GPU" } else { "this machine" }
                        ),
                    )
                }
                None => plan(
                    None,
                    "recomputed for every micro-batch: the free memory is unknown (no MemAvailable, or the CUDA driver did not say), so auto keeps nothing"
                        .into(),
                ),
            },
        }
    }

    /// One RL iteration: rollout and advantages, then the update epochs. Returns the iteration's metrics.
    pub fn iterate(&mut self, io: &PolicyIo, env: &mut dyn VecEnv) -> Result<Metrics> {
        let rollout = self.collect(io, env)?;
        self.update(rollout)
    }

    /// Rollout of the current policy (θ_old of this iteration) and its advantages: chunk-level GAE, or GRPO's
    /// group-relative ones (`grpo.rs`).
    pub fn collect(&mut self, io: &PolicyIo, env: &mut dyn VecEnv) -> Result<Rollout> {
        let cfg = self.cfg.clone();
        let mut metrics = Metrics::new();
        let t0 = Instant::now();
        let base = cfg.seed.wrapping_mul(1_000_003).wrapping_add(1 << 40);
        let mut counter = self.episode_counter;
        let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed ^ (self.iteration as u64).wrapping_mul(0x5851_F42D));
        let planned = env.num_envs() * cfg.rollout.episodes_per_env;
        let mut ended = 0;
        let on_rollout_episode = &self.on_rollout_episode;
        let mut on_end = |_: &crate::rollout::EpisodeRecord| {
            ended += 1;
            if let Some(f) = on_rollout_episode {
                f(ended, planned);
            }
        };
        // G consecutive environments of a round share an episode id, i.e. an initial state (GRPO's groups; G = 1
        // for GAE, every reset its own id).
        let per_state = cfg.envs_per_initial_state() as u64;
        let mut resets = 0u64;
        let mut next = || {
            if resets.is_multiple_of(per_state) {
                counter += 1;
            }
            resets += 1;
            Some(base + counter)
        };
        // ReinFlow's σ_max schedule: the bound this iteration's rollout and update both use (θ_old's log-probs and
        // θ's are of the same noise net), a function of the iteration alone, so a resumed run sets it alike.
        if let Some(head) = &mut self.noise_head {
            let range = cfg.pi_rl.noise_std_range_at(self.iteration, cfg.iterations);
            head.set_std_range(range);
            metrics.insert(key::NOISE_STD_MAX.into(), range[1]);
        }
        let (mut samples, episodes, times) = collect(&self.policy(io), &cfg.rollout, env, &mut next, &mut rng, &mut on_end).context("rollout")?;
        metrics.insert(key::TIME_ROLLOUT_PREFIX.into(), times.prefix);
        metrics.insert(key::TIME_ROLLOUT_DENOISE.into(), times.denoise);
        metrics.insert(key::TIME_ROLLOUT_ENV.into(), times.env);
        self.episode_counter = counter;
        let counted: Vec<_> = episodes.iter().filter(|e| !e.infra_failure).collect();
        let n_ep = counted.len().max(1) as f64;
        let steps: usize = counted.iter().map(|e| e.length).sum();
        metrics.insert(key::ENV_SUCCESS.into(), counted.iter().filter(|e| e.success).count() as f64 / n_ep);
        metrics.insert(key::ENV_RETURN.into(), counted.iter().map(|e| e.ret as f64).sum::<f64>() / n_ep);
        metrics.insert(key::ENV_EPISODE_LEN.into(), counted.iter().map(|e| e.length as f64).sum::<f64>() / n_ep);
        metrics.insert(key::ENV_STEPS_ITER.into(), steps as f64);
        metrics.insert(key::ENV_EPISODES.into(), episodes.len() as f64);
        metrics.insert(key::ENV_INFRA_FAILURES.into(), (episodes.len() - counted.len()) as f64);
        metrics.insert(key::ENV_CHUNK_SAMPLES.into(), samples.len() as f64);
        metrics.insert(key::PREFIX_REUSED.into(), f64::from(!samples.is_empty() && samples.iter().all(|s| s.prefix.is_some())));

        if cfg.uses_critic() {
            if cfg.critic.reward_scale_running {
                scale_rewards(&mut samples, &mut self.reward_scale);
                metrics.insert(key::REWARD_SCALE_STD.into(), (self.reward_scale.var + RunningRewardScale::EPS).sqrt());
            }
            // GAE over chunk steps, advantages normalised over the batch.
            compute_advantages(&mut samples, cfg.critic.gamma, cfg.critic.gae_lambda);
            let values: Vec<f32> = samples.iter().map(|s| s.value).collect();
            let returns: Vec<f32> = samples.iter().map(|s| s.ret).collect();
            metrics.insert(key::EXPLAINED_VARIANCE.into(), explained_variance(&values, &returns) as f64);
            let mut adv: Vec<f32> = samples.iter().map(|s| s.advantage).collect();
            normalize(&mut adv);
            for (s, a) in samples.iter_mut().zip(adv) {
                s.advantage = a;
            }
        } else {
            // GRPO: group-relative advantages; the samples of groups outside the success band are left out.
            let grouped;
            (samples, grouped) = crate::grpo::assign(samples, &episodes, env.num_envs(), &cfg.grpo).context("GRPO advantages")?;
            metrics.extend(grouped);
        }
        metrics.insert(key::TIME_ROLLOUT.into(), t0.elapsed().as_secs_f64());
        Ok(Rollout { samples, metrics, env_dims: env.action_dim() })
    }

    /// The update epochs over a rollout: θ_old snapshot, shuffled minibatches, accumulated micro-batches,
    /// clipped gradients, AdamW. Returns the iteration's metrics (the rollout's included). Whatever the
    /// objective keeps across the epochs (RoboFFT's per-iteration draws and frozen losses) is its own
    /// `UpdateState`, made once before the first epoch.
    pub fn update(&mut self, rollout: Rollout) -> Result<Metrics> {
        let cfg = self.cfg.clone();
        let Rollout { samples, mut metrics, env_dims } = rollout;
        // Every random stream of an iteration derives from (seed, iteration): a resumed run replays it exactly.
        self.rng = rand::rngs::StdRng::seed_from_u64(cfg.seed.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_mul(self.iteration as u64 + 1));
        // DPPO's critic warmup: the first iterations fit the value function alone; θ stays θ_old.
        let critic_only = self.iteration < cfg.critic.warmup_iters;
        // θ_old: a frozen copy of the trainable tensors (frozen ones are shared, not copied). A warm-up iteration
        // has no policy term to read it, so nothing is copied there (θ's own tensors stand in, unread): a π0 run
        // would otherwise copy every trainable tensor for nothing.
        let old_params = if critic_only { None } else { Some(self.params.snapshot()?) };
        let old_model = self.model.with_params(old_params.as_ref().unwrap_or(&self.params))?;

        let t1 = Instant::now();
        let (lr, value_lr) = cfg.optim.rates(self.iteration, cfg.iterations, cfg.critic.warmup_iters);
        self.actor_opt.set_lr(lr);
        self.critic_opt.set_lr(value_lr);
        metrics.insert(key::ACTOR_LR.into(), lr);
        let mut run = Running::default();
        let mut order = epoch_rows(samples.len(), cfg.ppo.repeat_samples, cfg.ppo.minibatch_size);
        let mut stopped_early = 0.0;
        let planned = cfg.ppo.update_epochs * order.len().div_ceil(cfg.ppo.minibatch_size.max(1));
        let mut done_steps = 0;
        let mut skipped = 0usize;
        // What the objective keeps over this update (RoboFFT: its per-iteration draws and frozen losses).
        let objective = objective(cfg.algorithm);
        let mut state = objective.begin_update(&cfg, samples.len(), &mut self.rng)?;
        metrics.insert(key::CRITIC_WARMUP.into(), f64::from(critic_only));
        'epochs: for _epoch in 0..cfg.ppo.update_epochs {
            order.shuffle(&mut self.rng);
            for mb in order.chunks(cfg.ppo.minibatch_size) {
                let mut actor_acc = GradAccumulator::new(self.actor_opt.vars.len());
                let mut critic_acc = GradAccumulator::new(self.critic_opt.vars.len());
                let mut epoch_kl = 0.0;
                let mut finite = true;
                for micro in mb.chunks(cfg.ppo.micro_batch_size) {
                    // A stop request ends the update here; the caller must not save θ, now part-way through it.
                    crate::interrupt::check()?;
                    let batch: Vec<&ChunkSample> = micro.iter().map(|&k| &samples[k]).collect();
                    let weight = micro.len() as f64 / mb.len() as f64;
                    // Until the first optimizer step of the iteration θ is θ_old: L_old is θ's own loss, detached.
                    let (loss, stats, extra) = self.micro_batch_loss(old_model.as_ref(), done_steps == 0, critic_only, &batch, micro, env_dims, &mut state)?;
                    let grads = (loss * weight)?.backward()?;
                    if !critic_only {
                        actor_acc.add(&self.actor_opt.vars, &grads)?;
                    }
                    if cfg.uses_critic() {
                        critic_acc.add(&self.critic_opt.vars, &grads)?;
                    }
                    for (k, v) in extra {
                        finite &= v.is_finite();
                        run.add(&k, v);
                    }
                    if !critic_only {
                        run.add(key::RATIO, stats.ratio_mean);
                        run.extreme(key::RATIO, stats.ratio_min, stats.ratio_max);
                        run.add(key::CLIP_FRACTION, stats.clip_fraction);
                        run.add(key::APPROX_KL, stats.approx_kl);
                    }
                    epoch_kl += stats.approx_kl * weight;
                }
                let gn = actor_acc.clip_global_norm(cfg.optim.max_grad_norm)?;
                let critic_gn = if cfg.uses_critic() { critic_acc.clip_global_norm(cfg.optim.max_grad_norm)? } else { 0.0 };
                // A non-finite loss or gradient would poison θ and the moments: the step is skipped, and a
                // streak of them ends the run.
                if !(finite && gn.is_finite() && critic_gn.is_finite()) {
                    skipped += 1;
                    self.nonfinite_streak += 1;
                    tracing::warn!(
                        "iteration {}: skipped an optimiser step with a non-finite loss or gradient norm (actor {gn}, critic {critic_gn})",
                        self.iteration + 1
                    );
                    if self.nonfinite_streak >= cfg.optim.max_nonfinite_updates {
                        anyhow::bail!(
                            "{} optimiser steps in a row had a non-finite loss or gradient norm (actor grad norm {gn}, critic {critic_gn}); stopped before saving anything non-finite. Lower rl.optim.actor_lr / value_lr, or check the policy's inputs and norm stats",
                            self.nonfinite_streak
                        );
                    }
                    continue;
                }
                self.nonfinite_streak = 0;
                run.add(key::GRAD_NORM, gn);
                if cfg.uses_critic() {
                    run.add(key::CRITIC_GRAD_NORM, critic_gn);
                }
                if !critic_only {
                    self.actor_opt.apply(&actor_acc.grads)?;
                }
                if cfg.uses_critic() {
                    self.critic_opt.apply(&critic_acc.grads)?;
                }
                done_steps += 1;
                if let Some(f) = &self.on_update_step {
                    f(done_steps, planned);
                }
                if let Some(tk) = cfg.ppo.target_kl {
                    if epoch_kl > tk {
                        stopped_early = 1.0;
                        break 'epochs;
                    }
                }
            }
        }
        run.into_metrics(&mut metrics);
        if done_steps == 0 {
            let why = if samples.is_empty() {
                match (metrics.get(key::GRPO_GROUPS), metrics.get(key::GRPO_KEPT_GROUPS)) {
                    (Some(g), Some(_)) => format!(
                        "GRPO kept none of the rollout's {g} groups: every group's success rate lies outside rl.grpo.success_band = [{}, {}]",
                        cfg.grpo.success_band[0], cfg.grpo.success_band[1]
                    ),
                    _ => "the rollout gave no samples to train on".to_string(),
                }
            } else {
                format!("all {skipped} optimiser steps were skipped")
            };
            tracing::warn!("iteration {}: trained nothing ({why}); θ and the critic are unchanged", self.iteration + 1);
        }
        metrics.insert(key::OPTIMIZER_STEPS.into(), done_steps as f64);
        metrics.insert(key::SKIPPED_UPDATES.into(), skipped as f64);
        metrics.insert(key::TARGET_KL_STOP.into(), stopped_early);
        metrics.insert(key::TIME_UPDATE.into(), t1.elapsed().as_secs_f64());
        self.iteration += 1;
        metrics.insert(key::ITERATION.into(), self.iteration as f64);
        Ok(metrics)
    }

    /// Loss of one micro-batch: the configured algorithm's policy term + the critic's loss (the critic's alone
    /// when `critic_only`: the warmup iterations).
    fn micro_batch_loss(
        &mut self,
        old: &dyn FlowPolicy,
        theta_is_old: bool,
        critic_only: bool,
        batch: &[&ChunkSample],
        indices: &[usize],
        env_dims: usize,
        state: &mut UpdateState,
    ) -> Result<(Tensor, RatioStats, Vec<Metric>)> {
        let cfg = &self.cfg;
        let dev = self.device.clone();
        let m = self.model.as_ref();
        let mb = MicroBatch::from_samples(batch, indices, m.action_horizon(), m.action_dim(), env_dims, &dev)?;
        let models = Models {
            theta: m,
            old,
            reference: self.reference.as_ref(),
            noise_head: self.noise_head.as_ref(),
            anchor: self.anchor.as_ref().map(|a| a.model.as_ref()),
            theta_is_old,
            prefix_trains: cfg.prefix_trains(),
        };
        // With the VLM frozen the prefix is the same for θ, θ_old and θ_ref: the rollout's, when it kept it
        // (`prefix_plan`), else computed once per micro-batch, without a graph.
        let kept: Option<Vec<&Conditioning>> = batch.iter().map(|s| s.prefix.as_ref()).collect();
        let cache = match kept {
            Some(rows) if !models.prefix_trains => m.stack_conditioning(&rows)?,
            _ => models.theta_cache(&mb.obs)?,
        };
        let (policy_loss, stats, mut extra) = match critic_only {
            // The warmup: no policy term, so no ratio statistics (the update records none).
            true => (None, RatioStats::default(), Vec::new()),
            false => {
                let PolicyLoss { loss, stats, mut extra } = objective(cfg.algorithm).policy_loss(cfg, &models, &cache, &mb, state, &mut self.rng)?;
                extra.push((key::POLICY_LOSS.into(), robofft_model::host::scalar(&loss)?));
                (Some(loss), stats, extra)
            }
        };
        if !cfg.uses_critic() {
            // GRPO is critic-free: no value forward, no value loss (and no warmup: its config refuses one).
            return Ok((policy_loss.context("a critic-only iteration without a critic")?, stats, extra));
        }
        // Critic on detached expert features of the current θ.
        let feats = m.critic_features(&m.detach(&cache)?, &mb.obs.state)?;
        let values = self.value_head.forward(&feats)?;
        let old_v = Tensor::from_vec(batch.iter().map(|s| s.value).collect::<Vec<f32>>(), batch.len(), &dev)?;
        let rets = Tensor::from_vec(batch.iter().map(|s| s.ret).collect::<Vec<f32>>(), batch.len(), &dev)?;
        let (vloss, vclip) = value_loss(&values, &old_v, &rets, cfg.critic.value_clip, cfg.critic.huber_delta)?;
        extra.push((key::VALUE_LOSS.into(), robofft_model::host::scalar(&vloss)?));
        extra.push((key::VALUE_CLIP_RATIO.into(), vclip));
        let loss = match policy_loss {
            Some(p) => (p + vloss)?,
            None => vloss,
        };
        Ok((loss, stats, extra))
    }
}

/// The rows an epoch shuffles and cuts into minibatches: every sample `repeat` times (`rl.ppo.repeat_samples`),
/// its copies sharing the sample's stored draws and frozen losses. When all the copies fit one minibatch, that
/// minibatch's gradient is the mean over `repeat` identical copies of each sample — the unrepeated mean — so the
/// epoch keeps one copy of each: the same step at 1/`repeat` of the compute (an 8-env Robomimic iteration of 600
/// chunks against the preset's 10 copies and minibatch 10 000).
pub fn epoch_rows(samples: usize, repeat: usize, minibatch: usize) -> Vec<usize> {
    let repeat = if samples * repeat <= minibatch { 1 } else { repeat.max(1) };
    (0..samples * repeat).map(|i| i % samples.max(1)).collect()
}
