//! Every RL hyperparameter in one struct (CleanRL style), with the paper's and π_RL's presets.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algorithm {
    /// RoboFFT: surrogate log-ratio from the MC flow-matching loss, tight clip, KL to the initial policy.
    Robofft,
    /// π_RL Flow-SDE: exact log-prob of one random SDE step of the chain.
    FlowSde,
    /// π_RL Flow-Noise: learned noise head, every step stochastic, mean log-prob over the chain.
    FlowNoise,
    /// FPO (McAllister et al.): the surrogate with α = 1, no KL, ODE rollouts.
    Fpo,
    /// Reward-weighted flow matching: the flow-matching loss weighted by exp(Â/τ), no ratio.
    Drwr,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutSampler {
    /// Deterministic Euler (exploration only through the initial noise).
    Ode,
    /// The paper's Euler–Maruyama sampler with constant η.
    Sde { eta: f64 },
    /// π_RL's Flow-SDE sampler (one SDE step at a random index, noise level a).
    FlowSde { noise_level: f64 },
    /// π_RL's Flow-Noise sampler (learned noise at every step); only with `Algorithm::FlowNoise`.
    FlowNoise,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeSampling {
    /// t ~ U(0, 1) (the paper).
    Uniform,
    /// t uniform over the sampler's time grid of `steps` points (FPO's discretised t).
    Grid { steps: usize },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KlEstimator {
    K1,
    K3,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainScope {
    /// Action expert + the five projections (+ heads); SigLIP and the PaliGemma LLM frozen (RLinf default).
    Expert,
    /// Every parameter.
    Full,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlConfig {
    pub algorithm: Algorithm,
    pub iterations: usize,
    pub seed: u64,
    // ---- rollout
    pub num_envs: usize,
    /// Episodes per environment per iteration (RLinf's rollout epochs).
    pub episodes_per_env: usize,
    pub rollout_sampler: RolloutSampler,
    /// Denoising steps of the rollout sampler.
    pub denoise_steps: usize,
    /// Actions executed per policy call (the rest of the chunk is discarded).
    pub replan_steps: usize,
    // ---- surrogate (RoboFFT / FPO)
    pub n_mc: usize,
    pub alpha_ratio: f64,
    pub t_sampling: TimeSampling,
    /// Count only the executed steps × env action dims in L (default) or the whole padded chunk.
    pub loss_on_executed_only: bool,
    /// Clamp on |s| with straight-through gradient (FPO++); `None` = off.
    pub log_ratio_clamp: Option<f64>,
    pub kl_beta: f64,
    pub kl_estimator: KlEstimator,
    // ---- PPO
    pub clip_low: f64,
    pub clip_high: f64,
    /// Negative-advantage discount (1 = off).
    pub beta_neg: f64,
    pub update_epochs: usize,
    /// Samples per optimiser step (global batch).
    pub minibatch_size: usize,
    /// Samples per forward/backward (gradients accumulate to the minibatch).
    pub micro_batch_size: usize,
    pub target_kl: Option<f64>,
    // ---- π_RL
    pub entropy_bonus: f64,
    pub noise_std_range: [f64; 2],
    // ---- DRWR
    pub drwr_temperature: f64,
    // ---- critic / GAE
    pub gamma: f32,
    pub gae_lambda: f32,
    pub critic_hidden: Vec<usize>,
    pub value_clip: f64,
    pub huber_delta: f64,
    // ---- optimiser
    pub actor_lr: f64,
    pub value_lr: f64,
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    pub adam_eps: f64,
    pub weight_decay: f64,
    pub max_grad_norm: f64,
    pub lr_warmup_iters: usize,
    /// Cosine decay to this fraction of the lr at the last iteration (1 = constant).
    pub lr_min_ratio: f64,
    pub train_scope: TrainScope,
}

impl RlConfig {
    /// The paper's VLA setting (RoboFFT on π0/LIBERO): π_RL's data collection and PPO, with the surrogate
    /// log-prob, KL β = 0.5, clip 0.05/0.05, N_mc = 8.
    pub fn robofft_vla() -> Self {
        Self {
            algorithm: Algorithm::Robofft,
            iterations: 100,
            seed: 0,
            num_envs: 64,
            episodes_per_env: 8,
            rollout_sampler: RolloutSampler::FlowSde { noise_level: 0.5 },
            denoise_steps: 4,
            replan_steps: 5,
            n_mc: 8,
            alpha_ratio: 1.0,
            t_sampling: TimeSampling::Uniform,
            loss_on_executed_only: true,
            log_ratio_clamp: None,
            kl_beta: 0.5,
            kl_estimator: KlEstimator::K3,
            clip_low: 0.05,
            clip_high: 0.05,
            beta_neg: 1.0,
            update_epochs: 4,
            minibatch_size: 2048,
            micro_batch_size: 128,
            target_kl: None,
            entropy_bonus: 0.0,
            noise_std_range: [0.08, 0.16],
            drwr_temperature: 1.0,
            gamma: 0.99,
            gae_lambda: 0.95,
            critic_hidden: vec![512, 256, 128],
            value_clip: 0.2,
            huber_delta: 10.0,
            actor_lr: 5e-6,
            value_lr: 1e-4,
            adam_beta1: 0.9,
            adam_beta2: 0.95,
            adam_eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: 1.0,
            lr_warmup_iters: 0,
            lr_min_ratio: 1.0,
            train_scope: TrainScope::Expert,
        }
    }

    /// π_RL's π0 PPO (RLinf `libero_*_ppo_openpi`): Flow-SDE log-prob, clip 0.2/0.2, no KL.
    pub fn pi_rl_flow_sde() -> Self {
        Self { algorithm: Algorithm::FlowSde, clip_low: 0.2, clip_high: 0.2, kl_beta: 0.0, ..Self::robofft_vla() }
    }

    /// π_RL Flow-Noise (RLinf's ManiSkill reference config): learned noise, entropy bonus 0.005.
    pub fn pi_rl_flow_noise() -> Self {
        Self { algorithm: Algorithm::FlowNoise, rollout_sampler: RolloutSampler::FlowNoise, entropy_bonus: 0.005, ..Self::pi_rl_flow_sde() }
    }

    /// FPO: no SDE exploration, α = 1, N_mc = 8, clip 0.05, no KL, t on the sampling grid.
    pub fn fpo() -> Self {
        Self {
            algorithm: Algorithm::Fpo,
            rollout_sampler: RolloutSampler::Ode,
            alpha_ratio: 1.0,
            n_mc: 8,
            kl_beta: 0.0,
            t_sampling: TimeSampling::Grid { steps: 10 },
            denoise_steps: 10,
            ..Self::robofft_vla()
        }
    }

    /// Reward-weighted flow matching (no ratio, no clip).
    pub fn drwr() -> Self {
        Self { algorithm: Algorithm::Drwr, kl_beta: 0.0, n_mc: 1, ..Self::robofft_vla() }
    }

    /// RoboFFT sized for the built-in arena and the tiny π0 on a CPU: the same method with task-scale
    /// hyperparameters — α = 2 (the paper's Robomimic value), N_mc = 4, a light KL (β = 0.05: with a
    /// 200k-parameter model the surrogate KL grows fast and β = 0.5 freezes the policy), tiny-model lr.
    pub fn arena_robofft() -> Self {
        Self {
            iterations: 50,
            num_envs: 32,
            episodes_per_env: 2,
            n_mc: 4,
            alpha_ratio: 2.0,
            kl_beta: 0.05,
            minibatch_size: 64,
            micro_batch_size: 64,
            actor_lr: 3e-4,
            value_lr: 1e-3,
            critic_hidden: vec![64, 64],
            ..Self::robofft_vla()
        }
    }

    /// π_RL Flow-SDE on the arena: the same shared settings as `arena_robofft`, π_RL's clip and no KL.
    pub fn arena_flow_sde() -> Self {
        Self { algorithm: Algorithm::FlowSde, clip_low: 0.2, clip_high: 0.2, kl_beta: 0.0, ..Self::arena_robofft() }
    }

    pub fn preset(name: &str) -> Option<Self> {
        Some(match name {
            "robofft" => Self::robofft_vla(),
            "pi_rl_flow_sde" | "flow_sde" => Self::pi_rl_flow_sde(),
            "pi_rl_flow_noise" | "flow_noise" => Self::pi_rl_flow_noise(),
            "fpo" => Self::fpo(),
            "drwr" => Self::drwr(),
            "arena_robofft" => Self::arena_robofft(),
            "arena_flow_sde" => Self::arena_flow_sde(),
            _ => return None,
        })
    }

    pub fn validate(&self) -> Result<(), String> {
        let mut bad = Vec::new();
        if self.num_envs == 0 || self.episodes_per_env == 0 {
            bad.push("num_envs and episodes_per_env must be > 0".to_string());
        }
        if self.n_mc == 0 && matches!(self.algorithm, Algorithm::Robofft | Algorithm::Fpo | Algorithm::Drwr) {
            bad.push("n_mc must be > 0".into());
        }
        if self.micro_batch_size == 0 || self.minibatch_size == 0 {
            bad.push("minibatch_size and micro_batch_size must be > 0".into());
        }
        if self.micro_batch_size > self.minibatch_size {
            bad.push(format!("micro_batch_size {} > minibatch_size {}", self.micro_batch_size, self.minibatch_size));
        }
        if !(0.0..1.0).contains(&self.clip_low) || self.clip_high <= 0.0 {
            bad.push(format!("clip_low must be in [0, 1) and clip_high > 0 (got {} / {})", self.clip_low, self.clip_high));
        }
        if self.denoise_steps == 0 || self.replan_steps == 0 {
            bad.push("denoise_steps and replan_steps must be > 0".into());
        }
        if (self.algorithm == Algorithm::FlowNoise) != (self.rollout_sampler == RolloutSampler::FlowNoise) {
            bad.push("the flow_noise algorithm and the flow_noise rollout sampler go together".into());
        }
        if self.algorithm == Algorithm::FlowSde && !matches!(self.rollout_sampler, RolloutSampler::FlowSde { .. }) {
            bad.push("the flow_sde algorithm needs the flow_sde rollout sampler (its log-prob is of that chain)".into());
        }
        if !(self.beta_neg > 0.0 && self.beta_neg <= 1.0) {
            bad.push(format!("beta_neg must be in (0, 1], got {}", self.beta_neg));
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }
}
