//! The RL loop, its steps in order (CleanRL style): snapshot θ_old → collect rollouts → GAE → update epochs
//! over minibatches (micro-batches accumulate gradients) → metrics. One `Trainer` serves every algorithm:
//! only the per-sample log-ratio (and its extra terms) differs between RoboFFT and the π_RL baselines.

use crate::config::{Algorithm, RlConfig, RolloutSampler, TrainScope};
use crate::critic::{value_features, value_loss, ValueHead};
use crate::env::VecEnv;
use crate::gae::{explained_variance, normalize};
use crate::optim::{scheduled_lr, AdamW, AdamWConfig, GradAccumulator};
use crate::pi_rl::{flow_noise_log_prob, flow_sde_log_prob, NoiseHead};
use crate::policy_io::PolicyIo;
use crate::ppo::{clipped_objective, ClipConfig, RatioStats};
use crate::rollout::{collect, compute_advantages, executed_mask, ChunkSample, Policy};
use crate::surrogate::{element_weights, kl_to_reference, surrogate_log_ratio, surrogate_loss, McDraws};
use anyhow::{Context, Result};
use candle_core::{Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use robofft_model::weights::is_action_expert_param;
use robofft_model::{Params, Pi0};
use std::collections::BTreeMap;
use std::time::Instant;

pub type Metrics = BTreeMap<String, f64>;

pub struct Trainer {
    pub cfg: RlConfig,
    pub params: Params,
    pub model: Pi0,
    /// The frozen initial policy (KL reference).
    pub reference: Pi0,
    pub actor_vars: Vec<(String, Var)>,
    pub value_head: ValueHead,
    pub noise_head: Option<NoiseHead>,
    actor_opt: AdamW,
    critic_opt: AdamW,
    pub iteration: usize,
    /// Called after every optimiser step of an update with (steps done, steps planned).
    pub on_update_step: Option<Box<dyn Fn(usize, usize)>>,
    episode_counter: u64,
    rng: rand::rngs::StdRng,
    device: Device,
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

/// One scalar per sample → [B].
fn per_sample(batch: &[&ChunkSample], f: impl Fn(&ChunkSample) -> f32, dev: &Device) -> candle_core::Result<Tensor> {
    Tensor::from_vec(batch.iter().map(|s| f(s)).collect::<Vec<f32>>(), batch.len(), dev)
}

/// One [H·A] chunk per sample → [B, H, A].
fn per_sample_chunk(batch: &[&ChunkSample], f: impl Fn(&ChunkSample) -> &[f32], h: usize, a: usize, dev: &Device) -> candle_core::Result<Tensor> {
    Tensor::from_vec(batch.iter().flat_map(|s| f(s).to_vec()).collect::<Vec<f32>>(), (batch.len(), h, a), dev)
}

impl Trainer {
    /// `params` are the pretrained weights (constants); the train scope decides which become `Var`s.
    pub fn new(cfg: RlConfig, pcfg: &robofft_model::Pi0Config, mut params: Params, device: &Device) -> Result<Self> {
        cfg.validate().map_err(|e| anyhow::anyhow!("rl config: {e}"))?;
        let reference_params = params.clone();
        let actor_vars = match cfg.train_scope {
            TrainScope::Expert => params.make_trainable(is_action_expert_param)?,
            TrainScope::Full => params.make_trainable(|_| true)?,
        };
        let model = Pi0::new(pcfg, &params, device)?;
        let reference = Pi0::new(pcfg, &reference_params, device)?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed);
        let width = pcfg.action_expert.width;
        let value_head = ValueHead::new(width, &cfg.critic_hidden, &mut rng, device)?;
        let noise_head = match cfg.algorithm {
            Algorithm::FlowNoise => Some(NoiseHead::new(width, pcfg.action_dim, cfg.noise_std_range, &mut rng, device)?),
            _ => None,
        };
        let adam = |lr| AdamWConfig { lr, beta1: cfg.adam_beta1, beta2: cfg.adam_beta2, eps: cfg.adam_eps, weight_decay: cfg.weight_decay };
        let mut actor_all = actor_vars.clone();
        if let Some(nh) = &noise_head {
            actor_all.extend(nh.mlp.vars.iter().cloned());
        }
        let actor_opt = AdamW::new(actor_all, adam(cfg.actor_lr))?;
        let critic_opt = AdamW::new(value_head.mlp.vars.clone(), adam(cfg.value_lr))?;
        Ok(Self {
            cfg,
            params,
            model,
            reference,
            actor_vars,
            value_head,
            noise_head,
            actor_opt,
            critic_opt,
            iteration: 0,
            on_update_step: None,
            episode_counter: 0,
            rng,
            device: device.clone(),
        })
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

    fn policy<'a>(&'a self, io: &'a PolicyIo) -> Policy<'a> {
        Policy { model: &self.model, io, value_head: Some(&self.value_head), noise_head: self.noise_head.as_ref() }
    }

    /// One RL iteration: rollout, advantages, update epochs. Returns the iteration's metrics.
    pub fn iterate(&mut self, io: &PolicyIo, env: &mut dyn VecEnv) -> Result<Metrics> {
        let cfg = self.cfg.clone();
        let mut metrics = Metrics::new();
        // Every random stream of an iteration derives from (seed, iteration): a resumed run replays it exactly.
        self.rng = rand::rngs::StdRng::seed_from_u64(cfg.seed.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_mul(self.iteration as u64 + 1));
        // 1. θ_old: a frozen copy of the trainable tensors (frozen ones are shared, not copied).
        let old_params = self.params.snapshot()?;
        let old_model = Pi0::new(&self.model.cfg, &old_params, &self.device)?;

        // 2. Rollout.
        let t0 = Instant::now();
        let base = cfg.seed.wrapping_mul(1_000_003).wrapping_add(1 << 40);
        let mut counter = self.episode_counter;
        let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed ^ (self.iteration as u64).wrapping_mul(0x5851_F42D));
        let (mut samples, episodes) = {
            let policy = self.policy(io);
            let mut next = || {
                counter += 1;
                Some(base + counter)
            };
            collect(&policy, &cfg, env, &mut next, &mut rng).context("rollout")?
        };
        self.episode_counter = counter;
        let rollout_s = t0.elapsed().as_secs_f64();
        let counted: Vec<_> = episodes.iter().filter(|e| !e.infra_failure).collect();
        let n_ep = counted.len().max(1) as f64;
        metrics.insert("env/success_once".into(), counted.iter().filter(|e| e.success).count() as f64 / n_ep);
        metrics.insert("env/return".into(), counted.iter().map(|e| e.ret as f64).sum::<f64>() / n_ep);
        metrics.insert("env/episode_len".into(), counted.iter().map(|e| e.length as f64).sum::<f64>() / n_ep);
        metrics.insert("env/episodes".into(), episodes.len() as f64);
        metrics.insert("env/infra_failures".into(), (episodes.len() - counted.len()) as f64);
        metrics.insert("env/chunk_samples".into(), samples.len() as f64);

        // 3. GAE over chunk steps, advantages normalised over the batch.
        compute_advantages(&mut samples, cfg.gamma, cfg.gae_lambda);
        let values: Vec<f32> = samples.iter().map(|s| s.value).collect();
        let returns: Vec<f32> = samples.iter().map(|s| s.ret).collect();
        metrics.insert("train/critic/explained_variance".into(), explained_variance(&values, &returns) as f64);
        let mut adv: Vec<f32> = samples.iter().map(|s| s.advantage).collect();
        normalize(&mut adv);
        for (s, a) in samples.iter_mut().zip(adv) {
            s.advantage = a;
        }

        // 4. Update epochs over shuffled minibatches.
        let t1 = Instant::now();
        let lr = scheduled_lr(cfg.actor_lr, self.iteration, cfg.lr_warmup_iters, cfg.iterations, cfg.lr_min_ratio);
        self.actor_opt.set_lr(lr);
        self.critic_opt.set_lr(scheduled_lr(cfg.value_lr, self.iteration, cfg.lr_warmup_iters, cfg.iterations, cfg.lr_min_ratio));
        metrics.insert("train/actor/lr".into(), lr);
        let mut run = Running::default();
        let mut order: Vec<usize> = (0..samples.len()).collect();
        let mut stopped_early = 0.0;
        let planned = cfg.update_epochs * samples.len().div_ceil(cfg.minibatch_size.max(1));
        let mut done_steps = 0;
        'epochs: for _epoch in 0..cfg.update_epochs {
            order.shuffle(&mut self.rng);
            for mb in order.chunks(cfg.minibatch_size) {
                let mut actor_acc = GradAccumulator::new(self.actor_opt.vars.len());
                let mut critic_acc = GradAccumulator::new(self.critic_opt.vars.len());
                let mut epoch_kl = 0.0;
                for micro in mb.chunks(cfg.micro_batch_size) {
                    let batch: Vec<&ChunkSample> = micro.iter().map(|&k| &samples[k]).collect();
                    let weight = micro.len() as f64 / mb.len() as f64;
                    // Until the first optimizer step of the iteration θ is θ_old: L_old is θ's own loss, detached.
                    let (loss, stats, extra) = self.micro_batch_loss(io, &old_model, done_steps == 0, &batch, env.action_dim())?;
                    let grads = (loss * weight)?.backward()?;
                    actor_acc.add(&self.actor_opt.vars, &grads)?;
                    critic_acc.add(&self.critic_opt.vars, &grads)?;
                    for (k, v) in extra {
                        run.add(&k, v);
                    }
                    run.add("train/actor/ratio", stats.ratio_mean);
                    run.extreme("train/actor/ratio", stats.ratio_min, stats.ratio_max);
                    run.add("train/actor/clip_fraction", stats.clip_fraction);
                    run.add("train/actor/approx_kl", stats.approx_kl);
                    epoch_kl += stats.approx_kl * weight;
                }
                let gn = actor_acc.clip_global_norm(cfg.max_grad_norm)?;
                critic_acc.clip_global_norm(cfg.max_grad_norm)?;
                run.add("train/actor/grad_norm", gn);
                self.actor_opt.apply(&actor_acc.grads)?;
                self.critic_opt.apply(&critic_acc.grads)?;
                done_steps += 1;
                if let Some(f) = &self.on_update_step {
                    f(done_steps, planned);
                }
                if let Some(tk) = cfg.target_kl {
                    if epoch_kl > tk {
                        stopped_early = 1.0;
                        break 'epochs;
                    }
                }
            }
        }
        run.into_metrics(&mut metrics);
        metrics.insert("train/actor/target_kl_stop".into(), stopped_early);
        metrics.insert("time/rollout_s".into(), rollout_s);
        metrics.insert("time/update_s".into(), t1.elapsed().as_secs_f64());
        self.iteration += 1;
        metrics.insert("iteration".into(), self.iteration as f64);
        Ok(metrics)
    }

    /// Loss of one micro-batch: the policy term of the configured algorithm + the critic's loss.
    fn micro_batch_loss(
        &mut self,
        io: &PolicyIo,
        old: &Pi0,
        theta_is_old: bool,
        batch: &[&ChunkSample],
        env_dims: usize,
    ) -> Result<(Tensor, RatioStats, Vec<(String, f64)>)> {
        let cfg = &self.cfg;
        let dev = self.device.clone();
        let m = &self.model;
        let (h, a) = (m.cfg.action_horizon, m.cfg.action_dim);
        let b = batch.len();
        let env_obs: Vec<_> = batch.iter().map(|s| &s.obs).collect();
        let obs = io.observation(&env_obs, &dev)?;
        // With the VLM frozen the prefix is the same for θ, θ_old and θ_ref: computed once, without a graph.
        let cache = m.prefix_cache(&obs)?;
        let cache = if cfg.train_scope == TrainScope::Expert { cache.detach() } else { cache };
        let other_cache = |model: &Pi0| -> Result<robofft_model::PrefixCache> {
            Ok(if cfg.train_scope == TrainScope::Expert { cache.clone() } else { model.prefix_cache(&obs)?.detach() })
        };
        let actions = per_sample_chunk(batch, |s| &s.actions, h, a, &dev)?;
        let adv = per_sample(batch, |s| s.advantage, &dev)?;
        let clip = ClipConfig { clip_low: cfg.clip_low, clip_high: cfg.clip_high, beta_neg: cfg.beta_neg };
        let steps = if cfg.loss_on_executed_only { cfg.replan_steps } else { h };
        let dims = if cfg.loss_on_executed_only { env_dims } else { a };
        let mut extra = Vec::new();
        let (policy_loss, stats) = match cfg.algorithm {
            Algorithm::Robofft | Algorithm::Fpo | Algorithm::Drwr => {
                let draws = McDraws::sample(&mut self.rng, b, cfg.n_mc, h, a, cfg.t_sampling, &dev)?;
                let w = element_weights(h, a, steps, dims, &dev)?;
                let l_theta = surrogate_loss(m, &cache, &obs.state, &actions, &draws, &w)?;
                if cfg.algorithm == Algorithm::Drwr {
                    // exp(Â/τ), normalised to mean 1 over the micro-batch, capped for stability.
                    let wv: Vec<f32> = batch.iter().map(|s| (s.advantage as f64 / cfg.drwr_temperature).min(3.0).exp() as f32).collect();
                    let mean = wv.iter().sum::<f32>() / b as f32;
                    let wt = Tensor::from_vec(wv.iter().map(|x| x / mean).collect::<Vec<f32>>(), b, &dev)?;
                    extra.push(("train/actor/fm_loss".into(), l_theta.mean_all()?.to_scalar::<f32>()? as f64));
                    ((l_theta * wt)?.mean_all()?, RatioStats { ratio_mean: 1.0, ratio_min: 1.0, ratio_max: 1.0, ..Default::default() })
                } else {
                    // Same (t_i, ε_i) for θ and θ_old; a separate pass only once θ has moved.
                    let l_old = if theta_is_old { l_theta.detach() } else { surrogate_loss(old, &other_cache(old)?, &obs.state, &actions, &draws, &w)? };
                    let s = surrogate_log_ratio(&l_old, &l_theta, cfg.alpha_ratio, cfg.log_ratio_clamp)?;
                    let (pg, stats) = clipped_objective(&s, &adv, clip)?;
                    extra.push(("train/actor/surrogate_loss".into(), l_theta.mean_all()?.to_scalar::<f32>()? as f64));
                    let mut loss = pg;
                    if cfg.kl_beta > 0.0 {
                        let l_ref = surrogate_loss(&self.reference, &other_cache(&self.reference)?, &obs.state, &actions, &draws, &w)?;
                        let kl = kl_to_reference(&l_theta, &l_ref, cfg.alpha_ratio, cfg.kl_estimator)?.mean_all()?;
                        extra.push(("train/actor/kl_ref".into(), kl.to_scalar::<f32>()? as f64));
                        loss = (loss + (kl * cfg.kl_beta)?)?;
                    }
                    (loss, stats)
                }
            }
            Algorithm::FlowSde => {
                let RolloutSampler::FlowSde { noise_level } = cfg.rollout_sampler else { unreachable!("validated") };
                let mask = executed_mask(h, a, cfg.replan_steps, env_dims, &dev)?;
                let xk = per_sample_chunk(batch, |s| &s.chain[0], h, a, &dev)?;
                let xn = per_sample_chunk(batch, |s| &s.chain[1], h, a, &dev)?;
                let ks: Vec<usize> = batch.iter().map(|s| s.sde_step).collect();
                let lp = flow_sde_log_prob(m, &cache, &obs.state, &xk, &xn, &ks, cfg.denoise_steps, noise_level, &mask)?;
                let old_lp = per_sample(batch, |s| s.old_log_prob, &dev)?;
                clipped_objective(&(lp - old_lp)?, &adv, clip)?
            }
            Algorithm::FlowNoise => {
                let head = self.noise_head.as_ref().expect("flow_noise has a noise head");
                let mask = executed_mask(h, a, cfg.replan_steps, env_dims, &dev)?;
                let k = cfg.denoise_steps;
                let chain: Vec<Tensor> = (0..=k).map(|j| per_sample_chunk(batch, |s| &s.chain[j], h, a, &dev)).collect::<candle_core::Result<_>>()?;
                let (lp, ent) = flow_noise_log_prob(m, head, &cache, &obs.state, &chain, &mask)?;
                let old_lp = per_sample(batch, |s| s.old_log_prob, &dev)?;
                let (pg, stats) = clipped_objective(&(lp - old_lp)?, &adv, clip)?;
                let ent = ent.mean_all()?;
                extra.push(("train/actor/entropy".into(), ent.to_scalar::<f32>()? as f64));
                ((pg - (ent * cfg.entropy_bonus)?)?, stats)
            }
        };
        extra.push(("train/actor/policy_loss".into(), policy_loss.to_scalar::<f32>()? as f64));
        // Critic on detached expert features of the current θ.
        let feats = value_features(m, &cache.detach(), &obs.state)?;
        let values = self.value_head.forward(&feats)?;
        let old_v = per_sample(batch, |s| s.value, &dev)?;
        let rets = per_sample(batch, |s| s.ret, &dev)?;
        let (vloss, vclip) = value_loss(&values, &old_v, &rets, cfg.value_clip, cfg.huber_delta)?;
        extra.push(("train/critic/value_loss".into(), vloss.to_scalar::<f32>()? as f64));
        extra.push(("train/critic/value_clip_ratio".into(), vclip));
        Ok(((policy_loss + vloss)?, stats, extra))
    }
}
