//! The policy update as the benchmarks time it: a random micro-batch with the recorded chains of both π_RL
//! samplers, run through the trainer's own objective (`robofft_rl::algorithm`), so `bench rl` and
//! `bench memory` measure exactly the loss code that training runs.

use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::rngs::StdRng;
use robofft_model::flow::gaussian;
use robofft_model::init::random_weights;
use robofft_model::weights::Precision;
use robofft_model::{Observation, Params, Pi0, Pi0Config};
use robofft_rl::algorithm::{objective, MicroBatch, Models, UpdateState};
use robofft_rl::algorithms::{flow_noise::FlowNoiseSample, flow_sde::FlowSdeSample};
use robofft_rl::config::{Algorithm, RlConfig, TrainScope};
use robofft_rl::flow_policy::{Conditioning, FlowPolicy};
use robofft_rl::pi_rl::{flow_noise_log_prob_stepwise, flow_noise_rollout, flow_sde_rollout, ChainSample, NoiseHead};
use robofft_rl::ppo::{clipped_objective, ClipConfig};
use robofft_rl::rollout::{executed_mask, SampleRecord};

/// Denoising steps of the π_RL chains the benchmarks record (RLinf's LIBERO setting).
pub const BENCH_DENOISE_STEPS: usize = 4;

pub struct UpdateBench {
    pub model: Pi0,
    pub reference: Pi0,
    pub head: NoiseHead,
    pub scope: TrainScope,
    obs: Observation,
    actions: Tensor,
    advantages: Tensor,
    noise_chain: ChainSample,
    /// Each sample's record as the Flow-SDE and Flow-Noise objectives keep it from these rollouts.
    sde_records: Vec<SampleRecord>,
    noise_records: Vec<SampleRecord>,
    /// The rollout's prefix cache, one row per chunk sample, as a rollout that keeps it hands it to the update
    /// (`rl.update.prefix_cache`); `None` where the policy keeps none.
    prefix_rows: Option<Vec<Conditioning>>,
    env_dims: usize,
}

impl UpdateBench {
    /// Random weights (θ = θ_old = θ_ref at the start, as in an iteration's first minibatch), `batch` random
    /// observations, and one Flow-SDE and one Flow-Noise rollout of them.
    pub fn new(cfg: &Pi0Config, batch: usize, scope: TrainScope, rng: &mut StdRng, device: &Device) -> Result<Self> {
        Self::with_weights(cfg, random_weights(cfg, 0, device)?, batch, scope, Precision::F32, rng, device)
    }

    /// `new` from given f32 weights, the frozen matrices stored as `precision` says (`bench update`: bf16, as
    /// the trainer keeps them; the same weights for every micro-batch size).
    pub fn with_weights(
        cfg: &Pi0Config,
        weights: std::collections::HashMap<String, Tensor>,
        batch: usize,
        scope: TrainScope,
        precision: Precision,
        rng: &mut StdRng,
        device: &Device,
    ) -> Result<Self> {
        let mut base = Params::new(weights);
        robofft_policy::resolve::apply_precision(&mut base, precision, &|n| scope.trains(n))?;
        let reference = Pi0::new(cfg, &base, device)?;
        let mut params = base.snapshot()?;
        if scope == TrainScope::Lora {
            let l = robofft_rl::config::LoraConfig::default();
            params.add_lora(robofft_model::lora::init(&l.target_weights(cfg)?, l.rank, 0, device)?, l.alpha);
        }
        params.make_trainable(|n| scope.trains(n))?;
        let model = Pi0::new(cfg, &params, device)?;
        let obs = crate::bench::random_observation(cfg, batch, rng, device)?;
        let (h, a) = (cfg.action_horizon, cfg.action_dim);
        let env_dims = 7.min(a);
        let mask = executed_mask(h, a, 5.min(h), env_dims, device)?;
        let noise = gaussian(rng, &[batch, h, a], device)?;
        let cache: Conditioning = model.prefix_cache(&obs)?.detach().into();
        let sde = flow_sde_rollout(&model, &cache, &obs.state, &noise, BENCH_DENOISE_STEPS, 0.5, &mask, rng)?;
        let head = NoiseHead::new(cfg.action_expert.width, a, [0.08, 0.16], rng, device)?;
        let noise_chain = flow_noise_rollout(&model, &head, &cache, &obs.state, &noise, BENCH_DENOISE_STEPS, &mask, rng)?;
        let advantages = gaussian(rng, &[batch], device)?;
        let (sde_records, noise_records) = (FlowSdeSample::records(&sde)?, FlowNoiseSample::records(&noise_chain)?);
        let prefix_rows = model.conditioning_rows(&cache, candle_core::DType::F32)?;
        Ok(Self { model, reference, head, scope, obs, actions: noise, advantages, noise_chain, sde_records, noise_records, prefix_rows, env_dims })
    }

    /// `rl` with the benchmark's shape: 5 executed steps, K = 4 chains, this scope.
    pub fn config(&self, mut rl: RlConfig) -> RlConfig {
        rl.rollout.replan_steps = 5.min(self.model.cfg.action_horizon);
        rl.rollout.denoise_steps = BENCH_DENOISE_STEPS;
        rl.train_scope = self.scope;
        rl
    }

    /// One forward + backward of `rl`'s policy loss through the trainer's objective. `theta_is_old`: θ has
    /// not moved yet in the iteration, so no separate θ_old pass.
    pub fn step(&self, rl: &RlConfig, theta_is_old: bool, rng: &mut StdRng) -> Result<()> {
        self.step_with(rl, theta_is_old, None, false, rng)
    }

    /// `step` within an update whose objective state `state` carries over calls (a later epoch of per-iteration
    /// draws: the first call keeps L_old / L_ref, the later ones pay θ's pass only); `None`: a fresh update.
    /// `reuse_prefix`: the micro-batch's prefix is the rollout's kept rows, stacked (as the trainer does under
    /// `rl.update.prefix_cache` where the prefix is frozen), instead of computed again.
    pub fn step_with(&self, rl: &RlConfig, theta_is_old: bool, state: Option<&mut UpdateState>, reuse_prefix: bool, rng: &mut StdRng) -> Result<()> {
        let mut fresh;
        let state = match state {
            Some(s) => s,
            None => {
                fresh = self.update_state(rl, rng)?;
                &mut fresh
            }
        };
        let b = self.obs.batch();
        // What the objective's own sampler would have kept (the surrogate objectives keep nothing).
        let records = match rl.algorithm {
            Algorithm::FlowSde => self.sde_records.clone(),
            Algorithm::FlowNoise => self.noise_records.clone(),
            _ => vec![SampleRecord::default(); b],
        };
        let mb = MicroBatch {
            obs: self.obs.clone(),
            actions: self.actions.clone(),
            advantages: self.advantages.clone(),
            records,
            env_dims: self.env_dims,
            samples: (0..b).collect(),
        };
        let models = Models {
            theta: &self.model,
            old: &self.reference,
            reference: &self.reference,
            noise_head: Some(&self.head),
            anchor: None,
            theta_is_old,
            prefix_trains: rl.prefix_trains(),
        };
        // A frozen prefix once, without a graph (or the rollout's, kept); a training one (full, LoRA on the
        // prefix) keeps θ's graph.
        let cache = match (&self.prefix_rows, reuse_prefix && !rl.prefix_trains()) {
            (Some(rows), true) => self.model.stack_conditioning(&rows.iter().collect::<Vec<_>>())?,
            _ => models.theta_cache(&mb.obs)?,
        };
        let pl = objective(rl.algorithm).policy_loss(rl, &models, &cache, &mb, state, rng)?;
        pl.loss.backward()?;
        Ok(())
    }

    /// The objective's state for an update over this benchmark's `batch` chunk samples.
    pub fn update_state(&self, rl: &RlConfig, rng: &mut StdRng) -> Result<UpdateState> {
        objective(rl.algorithm).begin_update(rl, self.obs.batch(), rng)
    }

    /// Flow-Noise's PPO loss (clipped ratio, entropy bonus) with the chain's log-prob evaluated step by step as
    /// π_RL does (`prefix_per_step` false: one prefix per micro-batch) or as ReinFlow does (true: the whole
    /// network, prefix included, per denoising step); forward + backward.
    pub fn step_flow_noise_stepwise(&self, rl: &RlConfig, prefix_per_step: bool) -> Result<()> {
        let device = self.model.device();
        let (h, a) = (self.model.cfg.action_horizon, self.model.cfg.action_dim);
        let mask = executed_mask(h, a, rl.rollout.replan_steps, self.env_dims, device)?;
        let prefix = || -> anyhow::Result<Conditioning> {
            let c = self.model.prefix_cache(&self.obs)?;
            Ok(if rl.prefix_trains() { c } else { c.detach() }.into())
        };
        let cache = prefix()?;
        let (lp, ent) = flow_noise_log_prob_stepwise(
            &self.model,
            &self.head,
            &cache,
            if prefix_per_step { Some(&prefix) } else { None },
            &self.obs.state,
            &self.noise_chain.chain,
            &mask,
        )?;
        let old = Tensor::from_vec(self.noise_chain.log_prob.clone(), self.obs.batch(), device)?;
        let clip = ClipConfig::from(&rl.ppo);
        let (pg, _) = clipped_objective(&(lp - old)?, &self.advantages, clip)?;
        (pg - (ent.mean_all()? * rl.pi_rl.entropy_bonus)?)?.backward()?;
        Ok(())
    }
}

/// Matrix-product FLOPs of one chunk sample, forward: the prefix (SigLIP over the `cameras` present + the
/// PaliGemma expert over their image tokens and the prompt) and one suffix row (the action expert over its tokens, attending to
/// the prefix). Elementwise work (norms, softmax, activations) is left out: it is what makes small models
/// cost more than this count says.
pub fn forward_flops(cfg: &Pi0Config, cameras: usize) -> (f64, f64) {
    let v = &cfg.vision;
    let img = ((v.image_size / v.patch_size) * (v.image_size / v.patch_size)) as f64;
    let (vw, vm) = (v.width as f64, v.mlp_dim as f64);
    let patch = img * 2.0 * (3 * v.patch_size * v.patch_size) as f64 * vw;
    let siglip = patch + v.depth as f64 * (2.0 * img * (4.0 * vw * vw + 2.0 * vw * vm) + 4.0 * img * img * vw);
    let gemma = |g: &robofft_model::config::GemmaConfig, tokens: f64, keys: f64| {
        let (w, hd) = (g.width as f64, g.head_dim as f64);
        let (q, kv) = (g.num_heads as f64 * hd, g.num_kv_heads as f64 * hd);
        let linear = 2.0 * tokens * (w * q + 2.0 * w * kv + q * w + 3.0 * w * g.mlp_dim as f64);
        g.depth as f64 * (linear + 4.0 * tokens * keys * q)
    };
    let prefix_tokens = cameras as f64 * img + cfg.max_token_len as f64;
    let prefix = cameras as f64 * siglip + gemma(&cfg.paligemma, prefix_tokens, prefix_tokens);
    let suffix_tokens = (cfg.action_horizon + usize::from(!cfg.pi05)) as f64;
    let suffix = gemma(&cfg.action_expert, suffix_tokens, prefix_tokens + suffix_tokens);
    (prefix, suffix)
}

#[cfg(test)]
mod tests {
    /// The real π0 by hand (LIBERO's two cameras, 48 prompt tokens): SigLIP so400m 2 × 256 tokens × 27 layers
    /// × 2·(4·1152² + 2·1152·4304) ≈ 0.42 TFLOP, Gemma-2B 560 tokens × 18 layers × 2·(2·2048² + 2·2048·256 +
    /// 3·2048·16384) ≈ 2.22 TFLOP plus attention; one suffix row of 51 tokens through Gemma-300M ≈ 31.8 GFLOP
    /// plus its attention to 611 keys ≈ 4.6 GFLOP.
    #[test]
    fn flop_count_of_the_real_pi0_matches_the_hand_count() {
        let (p, s) = super::forward_flops(&robofft_model::Pi0Config::pi0(), 2);
        assert!((p / 1e12 - 2.69).abs() < 0.05, "prefix {:.3} TFLOP", p / 1e12);
        assert!((s / 1e9 - 36.4).abs() < 1.0, "suffix row {:.2} GFLOP", s / 1e9);
    }
}
