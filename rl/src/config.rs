//! Every RL hyperparameter in one struct of documented sections (CleanRL style), with the paper's and
//! π_RL's presets. In a run config each section is a TOML table under `[rl]` (`[rl.ppo]`, `[rl.optim]`, …).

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
    /// ReinFlow: PPO over the Euler chain with a learned per-element noise net, clamped means, normalised and
    /// clamped log-probs, entropy bonus (`algorithms/reinflow.rs`).
    Reinflow,
    /// DPPO (Ren et al. 2024): PPO over the Gaussian transitions of a diffusion policy's finetuned denoising steps,
    /// with the denoising discount and the clip interpolated across steps (`algorithms/dppo.rs`).
    Dppo,
}

impl Algorithm {
    /// The name as in a config.
    pub fn name(self) -> &'static str {
        match self {
            Algorithm::Robofft => "robofft",
            Algorithm::FlowSde => "flow_sde",
            Algorithm::FlowNoise => "flow_noise",
            Algorithm::Fpo => "fpo",
            Algorithm::Drwr => "drwr",
            Algorithm::Reinflow => "reinflow",
            Algorithm::Dppo => "dppo",
        }
    }
}

/// `rl.advantage`: how a rollout's chunk samples get their advantages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Advantage {
    /// Chunk-level GAE on the critic's values, normalised over the batch (PPO + critic; the paper's setting).
    #[default]
    Gae,
    /// Group-relative and critic-free (`[rl.grpo]`, `grpo.rs`): G episodes from one initial state, each
    /// episode's return standardised within its group.
    Grpo,
}

impl Advantage {
    fn is_gae(&self) -> bool {
        *self == Advantage::Gae
    }
}

/// `rl.update.prefix_cache`: where the update gets each sample's prefix (π0: the VLM's KV cache of images and
/// prompt) from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrefixCacheMode {
    /// The default. Reuse the rollout's where the prefix is frozen for the iteration and the kept caches fit
    /// `prefix_cache_budget` of the free memory; recompute otherwise. The run's first lines say which and why.
    /// Reuse equals recomputation to f32 rounding, not bit for bit: candle's CPU products depend on the
    /// batch's row count, and the rollout's batch is not the micro-batch (bound: `rl/tests/rl/prefix_reuse.rs`).
    #[default]
    Auto,
    /// Always reuse the rollout's (an error where the prefix trains: it would not be exact).
    Reuse,
    /// Run the prefix again for every micro-batch of every epoch (what every run did before `auto`; the
    /// figures recorded before then are reproduced bit for bit with this).
    Recompute,
}

/// `rl.update.prefix_cache_dtype`: how a kept prefix cache is stored (f32: exact; bf16: half the bytes, the
/// update then reads rounded keys and values).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CacheDtype {
    #[default]
    F32,
    Bf16,
}

impl CacheDtype {
    pub fn dtype(self) -> candle_core::DType {
        match self {
            CacheDtype::F32 => candle_core::DType::F32,
            CacheDtype::Bf16 => candle_core::DType::BF16,
        }
    }
}

/// `[rl.update]`: how the update epochs get what the rollout already computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UpdateConfig {
    pub prefix_cache: PrefixCacheMode,
    pub prefix_cache_dtype: CacheDtype,
    /// `auto`'s budget: the fraction of the memory free at the iteration's start (MemAvailable) that the
    /// rollout's kept caches may take, in (0, 1].
    pub prefix_cache_budget: f64,
}

impl Default for UpdateConfig {
    fn default() -> Self {
        Self { prefix_cache: PrefixCacheMode::Auto, prefix_cache_dtype: CacheDtype::F32, prefix_cache_budget: 0.5 }
    }
}

impl UpdateConfig {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutSampler {
    /// Deterministic Euler (exploration only through the initial noise).
    Ode,
    /// The paper's SDE sampler with constant η, in one of two forms (`form`, default its Eq. 3).
    Sde {
        eta: f64,
        #[serde(default, skip_serializing_if = "SdeForm::is_default")]
        form: SdeForm,
    },
    /// π_RL's Flow-SDE sampler (one SDE step at a random index, noise level a).
    FlowSde { noise_level: f64 },
    /// The learned-noise chain (noise at every step): π_RL's Flow-Noise or ReinFlow's, by `rl.algorithm`.
    FlowNoise,
    /// A diffusion policy's DDPM chain over its own denoising steps, every step's std floored at `min_std` (DPPO's
    /// `min_sampling_denoising_std`: 0.1 on all four tasks). `rl.rollout.denoise_steps` does not apply.
    Ddpm { min_std: f64 },
}

/// How the SDE sampler's η enters each of the K Euler steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SdeForm {
    /// The paper's Eq. 3, Euler–Maruyama: x ← x − δ·v + η·√δ·ε, nothing clamped.
    #[default]
    EulerMaruyama,
    /// How the paper's Robomimic runs implement it (RoboFFT-F is built on ReinFlow's code, "η = 0.25, implemented
    /// by min_std = max_std = 0.25"): ReinFlow's sampling chain with its noise net's σ fixed at η — every
    /// intermediate mean clamped to ±1, x ← mean + η·clip(ε, ±3), the last state clamped to ±1. Its per-step std
    /// is η itself, not η·√δ: √K times Eq. 3's (3.16× at K = 10).
    ReinflowChain,
}

impl SdeForm {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

impl RolloutSampler {
    /// The policy family the sampler is for (checked against the policy before any simulator starts).
    pub fn family(self) -> crate::flow_policy::PolicyFamily {
        match self {
            RolloutSampler::Ddpm { .. } => crate::flow_policy::PolicyFamily::Diffusion,
            _ => crate::flow_policy::PolicyFamily::Flow,
        }
    }

    /// The name its table takes in a config, for messages.
    pub fn name(self) -> &'static str {
        match self {
            RolloutSampler::Ode => "ode",
            RolloutSampler::Sde { .. } => "sde",
            RolloutSampler::FlowSde { .. } => "flow_sde",
            RolloutSampler::FlowNoise => "flow_noise",
            RolloutSampler::Ddpm { .. } => "ddpm",
        }
    }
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
    /// log π_θ − log π_ref (unbiased, can be negative).
    K1,
    /// (r − 1) − log r with r = π_ref/π_θ (non-negative, low variance; RLinf's `low_var_kl`).
    K3,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainScope {
    /// Action expert + the five projections (+ heads); SigLIP and the PaliGemma LLM frozen (RLinf default).
    Expert,
    /// Every parameter.
    Full,
    /// LoRA adapters on the Gemma linears of `[rl.lora]`'s experts, plus the small projections outside
    /// both Gemma stacks (action in/out, state, time MLPs); every base weight frozen (openpi's `*_lora` variants).
    Lora,
}

impl TrainScope {
    /// The scope named as in the config (`expert`, `lora`, `full`).
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "expert" => TrainScope::Expert,
            "lora" => TrainScope::Lora,
            "full" => TrainScope::Full,
            _ => return None,
        })
    }

    /// The scope's name as in the config.
    pub fn name(self) -> &'static str {
        match self {
            TrainScope::Expert => "expert",
            TrainScope::Full => "full",
            TrainScope::Lora => "lora",
        }
    }

    /// Whether the scope trains tensor `name` (canonical).
    pub fn trains(self, name: &str) -> bool {
        match self {
            TrainScope::Expert => robofft_model::weights::is_action_expert_param(name),
            TrainScope::Full => true,
            TrainScope::Lora => robofft_model::lora::adapted_weight(name).is_some() || !name.starts_with("paligemma_with_expert."),
        }
    }
}

/// `[rl.lora]`: the adapters of `train_scope = "lora"`. The defaults are openpi's `gemma_2b_lora` and
/// `gemma_300m_lora`: rank 16, α 16, all seven linears of every layer, in both experts.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoraConfig {
    /// Rank r of each adapter.
    pub rank: usize,
    /// α: the update is scaled by α / r.
    pub alpha: f64,
    /// Dropout on the adapters' input. Only 0 is accepted: the ratio of θ to θ_old is taken on shared (t, ε),
    /// and dropout noise on θ's side alone would bias it (and unseeded masks would break exact resume).
    pub dropout: f64,
    /// Which linears get adapters: any of q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj.
    pub targets: Vec<String>,
    /// In which Gemma stacks: "prefix" (the PaliGemma LLM) and/or "action" (the action expert).
    pub experts: Vec<String>,
}

impl Default for LoraConfig {
    fn default() -> Self {
        Self {
            rank: 16,
            alpha: 16.0,
            dropout: 0.0,
            targets: robofft_model::lora::TARGETS.iter().map(|s| s.to_string()).collect(),
            experts: vec!["prefix".into(), "action".into()],
        }
    }
}

impl LoraConfig {
    /// Whether the adapters reach the prefix expert (its KV cache then carries θ's graph).
    pub fn adapts_prefix(&self) -> bool {
        self.experts.iter().any(|e| e == "prefix")
    }

    /// The weights (canonical name, [out, in]) that get adapters in `cfg`.
    pub fn target_weights(&self, cfg: &robofft_model::Pi0Config) -> robofft_model::Result<Vec<(String, Vec<usize>)>> {
        use robofft_model::lora::{gemma_linear, Stack};
        let wanted = |stack: Stack| self.experts.iter().any(|e| (e == "prefix" && stack == Stack::Prefix) || (e == "action" && stack == Stack::Action));
        Ok(robofft_model::weights::expected_tensors(cfg)?
            .into_iter()
            .filter(|(name, _)| gemma_linear(name).is_some_and(|(stack, module)| wanted(stack) && self.targets.iter().any(|t| t == module)))
            .collect())
    }

    fn problems(&self) -> Vec<String> {
        let mut bad = Vec::new();
        if self.rank < 1 {
            bad.push(format!("rl.lora.rank = {} is out of range (≥ 1)", self.rank));
        }
        if !(self.alpha > 0.0 && self.alpha.is_finite()) {
            bad.push(format!("rl.lora.alpha = {} is out of range (> 0)", self.alpha));
        }
        if self.dropout != 0.0 {
            bad.push(format!(
                "rl.lora.dropout = {} is not supported (only 0): dropout on θ's side of the θ/θ_old ratio biases it, and its unseeded masks would break exact resume",
                self.dropout
            ));
        }
        if self.targets.is_empty() {
            bad.push("rl.lora.targets is empty (any of q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj)".into());
        }
        for t in &self.targets {
            if !robofft_model::lora::TARGETS.contains(&t.as_str()) {
                bad.push(format!("rl.lora.targets: `{t}` is not a Gemma linear (q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj)"));
            }
        }
        if self.experts.is_empty() {
            bad.push("rl.lora.experts is empty (\"prefix\" and/or \"action\")".into());
        }
        for e in &self.experts {
            if e != "prefix" && e != "action" {
                bad.push(format!("rl.lora.experts: `{e}` is neither \"prefix\" nor \"action\""));
            }
        }
        bad
    }
}

/// Every RL hyperparameter (CleanRL style: one value, one place), in the TOML tables of `[rl]`: the top level
/// names the algorithm and the run, each section one part of the loop.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlConfig {
    /// Which policy objective the update optimises (see `Algorithm`).
    pub algorithm: Algorithm,
    /// RL iterations (rollout + update) of the run.
    pub iterations: usize,
    /// Seed of every random stream (rollout noise, MC draws, minibatch order, heads' init).
    pub seed: u64,
    /// Which parameters the update trains.
    pub train_scope: TrainScope,
    /// The advantage estimator. Left out of a resolved config while it is the default (and `[rl.grpo]` while
    /// it is untouched), so that the resolved config of every run from before GRPO reads the same.
    #[serde(default, skip_serializing_if = "Advantage::is_gae")]
    pub advantage: Advantage,
    /// Used only with `advantage = "grpo"`.
    #[serde(default, skip_serializing_if = "crate::grpo::GrpoConfig::is_default")]
    pub grpo: crate::grpo::GrpoConfig,
    pub rollout: RolloutConfig,
    /// Left out of a resolved config while it is the default, as `[rl.grpo]` is.
    #[serde(default, skip_serializing_if = "UpdateConfig::is_default")]
    pub update: UpdateConfig,
    pub surrogate: SurrogateConfig,
    pub ppo: PpoConfig,
    pub pi_rl: PiRlConfig,
    pub drwr: DrwrConfig,
    /// Used only with `algorithm = "dppo"`; left out of a resolved config while it is the default.
    #[serde(default, skip_serializing_if = "DppoConfig::is_default")]
    pub dppo: DppoConfig,
    /// Used only with `train_scope = "lora"`.
    #[serde(default)]
    pub lora: LoraConfig,
    pub critic: CriticConfig,
    pub optim: OptimConfig,
}

/// `[rl.rollout]`: data collection.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutConfig {
    /// Parallel environments stepped together.
    pub num_envs: usize,
    /// Episodes per environment per iteration (RLinf's rollout epochs).
    pub episodes_per_env: usize,
    /// How chunks are sampled during rollouts (evaluations always use the ODE).
    pub sampler: RolloutSampler,
    /// Denoising steps of the rollout sampler.
    pub denoise_steps: usize,
    /// Actions executed per policy call (the rest of the chunk is discarded).
    pub replan_steps: usize,
}

/// `[rl.surrogate]`: RoboFFT's forward-process ratio (RoboFFT, FPO; DRWR uses its loss only).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurrogateConfig {
    /// Monte-Carlo (t, ε) pairs per chunk sample.
    pub n_mc: usize,
    /// Ratio temperature α: s = α·(L_old − L_θ).
    pub alpha_ratio: f64,
    /// How the flow times t_i are drawn.
    pub t_sampling: TimeSampling,
    /// Count only the executed steps × env action dims in L (default) or the whole padded chunk.
    pub loss_on_executed_only: bool,
    /// Clamp on |s| with straight-through gradient (FPO++); absent = off.
    pub log_ratio_clamp: Option<f64>,
    /// Weight β of the KL to the frozen initial policy (0 = off).
    pub kl_beta: f64,
    /// Estimator of that KL from surrogate log-likelihoods.
    pub kl_estimator: KlEstimator,
    /// When the N_mc pairs of a rollout sample are drawn: once per iteration (FPO's choice; L_old and L_ref
    /// are then computed once per sample and later epochs pay only θ's pass) or afresh in every epoch.
    #[serde(default)]
    pub redraw: Redraw,
    /// θ_old and θ_ref take their losses on θ's own (t_i, ε_i) (the paper), so that the ratio differs only
    /// through the parameters; `false` gives them an independent draw (the ablation).
    #[serde(default = "yes")]
    pub shared_draws: bool,
    /// L averages over the counted action dimensions (the paper's per-dimension normalisation, so α's scale
    /// does not grow with the action width); `false` sums over them.
    #[serde(default = "yes")]
    pub per_dim_norm: bool,
    /// λ_anchor of RoboFFT-D's best-evaluation anchor (0 = off; the paper: Square and Transport 0.05): a frozen
    /// copy of the policy, the pretrained one at first and θ again whenever a held-out evaluation's success is no
    /// worse than the best so far, whose samples θ's surrogate matching loss is pulled toward with this weight.
    /// Left out of a resolved config while 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub anchor_weight: f64,
}

fn yes() -> bool {
    true
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// `rl.surrogate.redraw`: how long a rollout sample keeps its Monte-Carlo draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Redraw {
    /// Drawn once per iteration and kept across the update epochs.
    #[default]
    PerIteration,
    /// Drawn afresh in every epoch (L_old and L_ref recomputed with them).
    PerEpoch,
}

/// `[rl.ppo]`: the clipped objective and the update's batching.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Lower clip ε_low: ρ is clipped at 1 − ε_low, in [0, 1).
    pub clip_low: f64,
    /// Upper clip ε_high: ρ is clipped at 1 + ε_high, > 0.
    pub clip_high: f64,
    /// Negative-advantage discount (1 = off).
    pub beta_neg: f64,
    /// Passes over the iteration's samples.
    pub update_epochs: usize,
    /// Samples per optimiser step (global batch).
    pub minibatch_size: usize,
    /// Samples per forward/backward (gradients accumulate to the minibatch).
    pub micro_batch_size: usize,
    /// Stop the update epochs once a minibatch's approx. KL(π_old‖π_θ) exceeds this; absent = never.
    pub target_kl: Option<f64>,
    /// Copies of every sample an epoch goes over (ReinFlow's `repeat_samples`, whose trainer the paper's RoboFFT-F
    /// runs use: 10, "to align with PPODiffusion's batch" of chunks × 10 denoising transitions), so an epoch
    /// takes ⌈r·samples / minibatch_size⌉ optimiser steps, each copy with the sample's stored draws. 1 = none.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub repeat_samples: usize,
}

fn one() -> usize {
    1
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

/// `[rl.dppo]`: DPPO's PPO over the denoising chain (irom-princeton/dppo `model/diffusion/diffusion_ppo.py`, its
/// Robomimic state configs; `docs/dppo.md`). The clip of the last (cleanest) step is `rl.ppo.clip_high`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DppoConfig {
    /// γ_denoise: transition i of the K finetuned ones (i = 0 the noisiest) has its advantage × γ_denoise^(K−1−i).
    pub denoising_discount: f64,
    /// The clip of the noisiest finetuned step (`clip_ploss_coef_base`); the clip rises from it to
    /// `rl.ppo.clip_high` at the last step along (e^{rate·τ} − 1)/(e^{rate} − 1), τ = i/(K−1).
    pub clip_base: f64,
    /// That curve's rate (`clip_ploss_coef_rate`).
    pub clip_rate: f64,
    /// The std floor of the transitions' likelihoods (`min_logprob_denoising_std`).
    pub log_prob_std_floor: f64,
    /// [min, max] every elementwise log-likelihood is clamped to before the ratio.
    pub log_prob_clamp: [f64; 2],
}

impl Default for DppoConfig {
    /// DPPO's Robomimic state values.
    fn default() -> Self {
        Self { denoising_discount: 0.99, clip_base: 1e-3, clip_rate: 3.0, log_prob_std_floor: 0.1, log_prob_clamp: [-5.0, 2.0] }
    }
}

impl DppoConfig {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// `[rl.pi_rl]`: the π_RL baselines' extras.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiRlConfig {
    /// Flow-Noise: weight of the Gaussian entropy bonus.
    pub entropy_bonus: f64,
    /// Flow-Noise: the learned noise std's range [σ_min, σ_max].
    pub noise_std_range: [f64; 2],
    /// ReinFlow's `learn_decay` noise schedule: σ_max lowered over the run (absent: the range stays fixed, ReinFlow's
    /// `learn`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_std_decay: Option<MaxStdDecay>,
}

/// ReinFlow's `learn_decay` (`train_ppo_flow_agent.py`, `max_noise_hold_ratio` / `max_noise_decay_ratio`): the noise
/// net's upper bound σ_max is held for the first `hold_ratio` of the run's iterations, then lowered along a half
/// cosine over the rest to σ_min·(1 − decay_ratio) + σ_max·decay_ratio; σ_min never moves. Why: late in a run, the
/// noisiest samples mostly hurt a policy that already succeeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaxStdDecay {
    /// Fraction of `rl.iterations` before the decay starts (ReinFlow: 0.35).
    pub hold_ratio: f64,
    /// Where σ_max ends, as a fraction of the way from σ_min to the initial σ_max (ReinFlow: 0.7).
    pub decay_ratio: f64,
}

impl PiRlConfig {
    /// The noise range `[σ_min, σ_max]` of the iteration with 0-based index `iteration` of a run of `total`. ReinFlow
    /// sets its bound after each iteration's update from the cosine schedule at that iteration's index, so index 0
    /// runs at the initial σ_max and index i ≥ 1 at the schedule's value at i − 1. Its schedule truncates the hold
    /// and the anneal to whole iterations (`int(n_itr · 0.35)`, `int(n_itr · 0.65)`); an anneal of 0 iterations
    /// (a run of 1 or 2) is taken as 1.
    pub fn noise_std_range_at(&self, iteration: usize, total: usize) -> [f64; 2] {
        let [lo, hi] = self.noise_std_range;
        let Some(d) = self.max_std_decay else { return [lo, hi] };
        let Some(x) = iteration.checked_sub(1) else { return [lo, hi] };
        let hold = (total as f64 * d.hold_ratio) as usize;
        let anneal = ((total as f64 * (1.0 - d.hold_ratio)) as usize).max(1);
        let end = lo * (1.0 - d.decay_ratio) + hi * d.decay_ratio;
        let progress = ((x as f64 - hold as f64) / anneal as f64).clamp(0.0, 1.0);
        [lo, end + (hi - end) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())]
    }
}

/// `[rl.drwr]`: reward-weighted flow matching.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DrwrConfig {
    /// Temperature τ of the weights exp(Â/τ).
    pub temperature: f64,
}

/// `[rl.critic]`: the value head and the chunk-level GAE it feeds.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticConfig {
    /// Discount per chunk step.
    pub gamma: f32,
    /// GAE λ.
    pub gae_lambda: f32,
    /// Hidden widths of the value MLP on the expert features.
    pub hidden: Vec<usize>,
    /// Value clip around the rollout's value (PPO's value clipping).
    pub value_clip: f64,
    /// Huber δ of the value loss.
    pub huber_delta: f64,
    /// DPPO's `reward_scale_running` (also ReinFlow's, and the paper's Robomimic runs: "V_φ is trained with reward
    /// normalisation"): each chunk reward is divided by the running standard deviation of the discounted sum of
    /// rewards so far in its episode, then clipped to ±10 (`gae::RunningRewardScale`), before GAE. Off by default.
    #[serde(default)]
    pub reward_scale_running: bool,
    /// DPPO's `n_critic_warmup_itr`: the first iterations train the critic alone (the actor takes no step), so that
    /// the policy's first updates read advantages of a fitted value function rather than of a random one.
    #[serde(default)]
    pub warmup_iters: usize,
}

/// `[rl.optim]`: AdamW for the actor and the critic, schedule, clipping.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// Actor (policy and noise head) learning rate.
    pub actor_lr: f64,
    /// Critic learning rate.
    pub value_lr: f64,
    /// Adam β₁.
    pub adam_beta1: f64,
    /// Adam β₂.
    pub adam_beta2: f64,
    /// Adam ε.
    pub adam_eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// Global gradient-norm clip (actor and critic separately); 0 clips nothing (DPPO's and ReinFlow's Robomimic
    /// configs set no `max_grad_norm`, and their trainers then skip the clip).
    pub max_grad_norm: f64,
    /// Linear warm-up iterations of both learning rates.
    pub lr_warmup_iters: usize,
    /// Cosine decay to this fraction of the lr at the last iteration (1 = constant).
    pub lr_min_ratio: f64,
    /// 0: after the warm-up one cosine spans the rest of the run. n > 0: DPPO's and ReinFlow's
    /// `CosineAnnealingWarmupRestarts` instead ([`crate::optim::cyclic_lr`]) — cycles of n iterations, each rising
    /// linearly from lr_min_ratio·lr to lr over `lr_warmup_iters` and annealing back by a half cosine, the actor's
    /// counted from the end of the critic warm-up (`rl.critic.warmup_iters`), as their trainers step it. The rates
    /// then do not depend on the run's length.
    #[serde(default)]
    pub lr_cycle_iters: usize,
    /// An optimiser step whose loss or gradient norm is not finite is skipped (and logged); this many in a
    /// row stop the run with an error.
    #[serde(default = "default_max_nonfinite")]
    pub max_nonfinite_updates: usize,
}

fn default_max_nonfinite() -> usize {
    3
}

impl OptimConfig {
    /// The actor's and the critic's learning rates at (0-based) iteration `iteration` of a run of `total`
    /// iterations whose first `critic_warmup` train the critic alone.
    pub fn rates(&self, iteration: usize, total: usize, critic_warmup: usize) -> (f64, f64) {
        if self.lr_cycle_iters > 0 {
            let at = |base: f64, step: usize| crate::optim::cyclic_lr(base, step, self.lr_warmup_iters, self.lr_cycle_iters, self.lr_min_ratio);
            (at(self.actor_lr, iteration.saturating_sub(critic_warmup)), at(self.value_lr, iteration))
        } else {
            let at = |base: f64| crate::optim::scheduled_lr(base, iteration, self.lr_warmup_iters, total, self.lr_min_ratio);
            (at(self.actor_lr), at(self.value_lr))
        }
    }

    /// Whether the rates of a run's iterations depend on its length `total` (a cosine decaying over the run), so
    /// that a run lengthened part-way would have taken its earlier steps at other rates.
    pub fn depends_on_length(&self, total: usize) -> bool {
        self.lr_cycle_iters == 0 && crate::optim::decays_over_total(self.lr_warmup_iters, total, self.lr_min_ratio)
    }
}

/// The most hidden layers `rl.critic.hidden` may list.
pub const MAX_CRITIC_LAYERS: usize = 64;

/// Keys of the flat `[rl]` table before it was split into sections: old name → new place.
pub const MOVED_KEYS: &[(&str, &str)] = &[
    ("num_envs", "rollout.num_envs"),
    ("episodes_per_env", "rollout.episodes_per_env"),
    ("rollout_sampler", "rollout.sampler"),
    ("denoise_steps", "rollout.denoise_steps"),
    ("replan_steps", "rollout.replan_steps"),
    ("n_mc", "surrogate.n_mc"),
    ("alpha_ratio", "surrogate.alpha_ratio"),
    ("t_sampling", "surrogate.t_sampling"),
    ("loss_on_executed_only", "surrogate.loss_on_executed_only"),
    ("log_ratio_clamp", "surrogate.log_ratio_clamp"),
    ("kl_beta", "surrogate.kl_beta"),
    ("kl_estimator", "surrogate.kl_estimator"),
    ("clip_low", "ppo.clip_low"),
    ("clip_high", "ppo.clip_high"),
    ("beta_neg", "ppo.beta_neg"),
    ("update_epochs", "ppo.update_epochs"),
    ("minibatch_size", "ppo.minibatch_size"),
    ("micro_batch_size", "ppo.micro_batch_size"),
    ("target_kl", "ppo.target_kl"),
    ("entropy_bonus", "pi_rl.entropy_bonus"),
    ("noise_std_range", "pi_rl.noise_std_range"),
    ("drwr_temperature", "drwr.temperature"),
    ("gamma", "critic.gamma"),
    ("gae_lambda", "critic.gae_lambda"),
    ("critic_hidden", "critic.hidden"),
    ("value_clip", "critic.value_clip"),
    ("huber_delta", "critic.huber_delta"),
    ("actor_lr", "optim.actor_lr"),
    ("value_lr", "optim.value_lr"),
    ("adam_beta1", "optim.adam_beta1"),
    ("adam_beta2", "optim.adam_beta2"),
    ("adam_eps", "optim.adam_eps"),
    ("weight_decay", "optim.weight_decay"),
    ("max_grad_norm", "optim.max_grad_norm"),
    ("lr_warmup_iters", "optim.lr_warmup_iters"),
    ("lr_min_ratio", "optim.lr_min_ratio"),
];

impl RlConfig {
    /// Whether any iteration's schedule (learning rates, ReinFlow's σ_max) depends on the run's length
    /// `rl.iterations`, so that a run lengthened part-way would have taken its earlier iterations differently.
    pub fn depends_on_length(&self) -> bool {
        let [lo, hi] = self.pi_rl.noise_std_range;
        let noise_decays = self.pi_rl.max_std_decay.is_some_and(|d| d.decay_ratio < 1.0 && hi > lo);
        self.optim.depends_on_length(self.iterations) || noise_decays
    }

    /// The names `preset` accepts.
    pub const PRESETS: [&'static str; 16] = [
        "robofft",
        "pi_rl_flow_sde",
        "pi_rl_flow_noise",
        "fpo",
        "drwr",
        "arena_robofft",
        "arena_flow_sde",
        "arena_flow_noise",
        "arena_fpo",
        "arena_drwr",
        "robomimic_robofft",
        "robomimic_fpo",
        "robomimic_drwr",
        "robomimic_reinflow",
        "robomimic_robofft_d",
        "robomimic_dppo",
    ];

    /// The paper's VLA setting (RoboFFT on π0/LIBERO): π_RL's data collection and PPO, with the surrogate
    /// log-prob, KL β = 0.5, clip 0.05/0.05, N_mc = 8.
    pub fn robofft_vla() -> Self {
        Self {
            algorithm: Algorithm::Robofft,
            iterations: 100,
            seed: 0,
            train_scope: TrainScope::Expert,
            advantage: Advantage::Gae,
            grpo: crate::grpo::GrpoConfig::default(),
            update: UpdateConfig::default(),
            rollout: RolloutConfig {
                num_envs: 64,
                episodes_per_env: 8,
                sampler: RolloutSampler::FlowSde { noise_level: 0.5 },
                denoise_steps: 4,
                replan_steps: 5,
            },
            surrogate: SurrogateConfig {
                n_mc: 8,
                alpha_ratio: 1.0,
                t_sampling: TimeSampling::Uniform,
                loss_on_executed_only: true,
                log_ratio_clamp: None,
                kl_beta: 0.5,
                kl_estimator: KlEstimator::K3,
                redraw: Redraw::PerIteration,
                shared_draws: true,
                per_dim_norm: true,
                anchor_weight: 0.0,
            },
            ppo: PpoConfig {
                clip_low: 0.05,
                clip_high: 0.05,
                beta_neg: 1.0,
                update_epochs: 4,
                minibatch_size: 2048,
                micro_batch_size: 128,
                target_kl: None,
                repeat_samples: 1,
            },
            pi_rl: PiRlConfig { entropy_bonus: 0.0, noise_std_range: [0.08, 0.16], max_std_decay: None },
            drwr: DrwrConfig { temperature: 1.0 },
            dppo: DppoConfig::default(),
            lora: LoraConfig::default(),
            critic: CriticConfig {
                gamma: 0.99,
                gae_lambda: 0.95,
                hidden: vec![512, 256, 128],
                value_clip: 0.2,
                huber_delta: 10.0,
                reward_scale_running: false,
                warmup_iters: 0,
            },
            optim: OptimConfig {
                actor_lr: 5e-6,
                value_lr: 1e-4,
                adam_beta1: 0.9,
                adam_beta2: 0.95,
                adam_eps: 1e-8,
                weight_decay: 0.01,
                max_grad_norm: 1.0,
                lr_warmup_iters: 0,
                lr_min_ratio: 1.0,
                lr_cycle_iters: 0,
                max_nonfinite_updates: default_max_nonfinite(),
            },
        }
    }

    /// π_RL's π0 PPO (RLinf `libero_*_ppo_openpi`): Flow-SDE log-prob, clip 0.2/0.2, no KL.
    pub fn pi_rl_flow_sde() -> Self {
        let mut c = Self::robofft_vla();
        c.algorithm = Algorithm::FlowSde;
        (c.ppo.clip_low, c.ppo.clip_high, c.surrogate.kl_beta) = (0.2, 0.2, 0.0);
        c
    }

    /// π_RL Flow-Noise (RLinf's ManiSkill reference config): learned noise, entropy bonus 0.005.
    pub fn pi_rl_flow_noise() -> Self {
        let mut c = Self::pi_rl_flow_sde();
        c.algorithm = Algorithm::FlowNoise;
        c.rollout.sampler = RolloutSampler::FlowNoise;
        c.pi_rl.entropy_bonus = 0.005;
        c
    }

    /// FPO: no SDE exploration, α = 1, N_mc = 8, clip 0.05, no KL, t on the sampling grid.
    pub fn fpo() -> Self {
        let mut c = Self::robofft_vla();
        c.algorithm = Algorithm::Fpo;
        c.rollout.sampler = RolloutSampler::Ode;
        c.rollout.denoise_steps = 10;
        c.surrogate.alpha_ratio = 1.0;
        c.surrogate.n_mc = 8;
        c.surrogate.kl_beta = 0.0;
        c.surrogate.t_sampling = TimeSampling::Grid { steps: 10 };
        c
    }

    /// Reward-weighted flow matching (no ratio, no clip).
    pub fn drwr() -> Self {
        let mut c = Self::robofft_vla();
        c.algorithm = Algorithm::Drwr;
        c.surrogate.kl_beta = 0.0;
        c.surrogate.n_mc = 1;
        c
    }

    /// RoboFFT sized for the built-in arena and the tiny π0 on a CPU: the same method with task-scale
    /// hyperparameters — α = 2 (the paper's Robomimic value), N_mc = 4, a light KL (β = 0.05: with a
    /// 200k-parameter model the surrogate KL grows fast and β = 0.5 freezes the policy), tiny-model lr, and
    /// (t, ε) redrawn every epoch: with draws fixed for the iteration the tight clip binds on those few draws
    /// after an epoch or two and the tiny model learns less per iteration (60 iterations from `arena_bc`:
    /// 90.7 / 90.3 % held-out against 97.0 / 96.7 % redrawn; the ablation study has both).
    pub fn arena_robofft() -> Self {
        let mut c = Self::robofft_vla();
        c.iterations = 50;
        c.surrogate.redraw = Redraw::PerEpoch;
        (c.rollout.num_envs, c.rollout.episodes_per_env) = (32, 2);
        (c.surrogate.n_mc, c.surrogate.alpha_ratio, c.surrogate.kl_beta) = (4, 2.0, 0.05);
        (c.ppo.minibatch_size, c.ppo.micro_batch_size) = (64, 64);
        (c.optim.actor_lr, c.optim.value_lr) = (3e-4, 1e-3);
        c.critic.hidden = vec![64, 64];
        c
    }

    /// π_RL Flow-SDE on the arena: the same shared settings as `arena_robofft`, π_RL's clip and no KL.
    pub fn arena_flow_sde() -> Self {
        let mut c = Self::arena_robofft();
        c.algorithm = Algorithm::FlowSde;
        (c.ppo.clip_low, c.ppo.clip_high, c.surrogate.kl_beta) = (0.2, 0.2, 0.0);
        c
    }

    /// π_RL Flow-Noise on the arena: `arena_flow_sde`'s shared settings with the learned-noise sampler and
    /// its entropy bonus (0.005, RLinf's).
    pub fn arena_flow_noise() -> Self {
        let mut c = Self::arena_flow_sde();
        c.algorithm = Algorithm::FlowNoise;
        c.rollout.sampler = RolloutSampler::FlowNoise;
        c.pi_rl.entropy_bonus = 0.005;
        c
    }

    /// FPO on the arena: the shared settings with FPO's own (ODE rollouts, α = 1, no KL, t on the grid of the
    /// rollout's steps, (t, ε) drawn once per iteration as its reference code does) and RoboFFT's clip and N_mc.
    pub fn arena_fpo() -> Self {
        let mut c = Self::arena_robofft();
        c.algorithm = Algorithm::Fpo;
        c.surrogate.redraw = Redraw::PerIteration;
        c.rollout.sampler = RolloutSampler::Ode;
        (c.surrogate.alpha_ratio, c.surrogate.kl_beta) = (1.0, 0.0);
        c.surrogate.t_sampling = TimeSampling::Grid { steps: c.rollout.denoise_steps };
        c
    }

    /// Reward-weighted flow matching on the arena: the shared settings, one draw per chunk, no KL.
    pub fn arena_drwr() -> Self {
        let mut c = Self::arena_robofft();
        c.algorithm = Algorithm::Drwr;
        (c.surrogate.n_mc, c.surrogate.kl_beta) = (1, 0.0);
        c
    }

    /// RoboFFT-F on Robomimic's state tasks, the paper's settings (its Robomimic table, L945–975): 10 denoising
    /// steps in rollouts and evaluations, the exploration SDE with a fixed η = 0.25 in the form its runs use
    /// ("implemented by min_std = max_std = 0.25" on ReinFlow's code: `SdeForm::ReinflowChain`, a per-step std of
    /// η, where Eq. 3's η·√δ would give 0.079), clip 0.02, α_ratio 2, N_mc 1,
    /// the surrogate's flow times on the inference grid, log-ratio per action dimension, no KL, γ 0.999,
    /// λ 0.95, 10 epochs, target KL 1e-2, actor lr 2e-6 and critic lr 1e-3, batch 10 000, every weight trained.
    /// Chunks of 4 executed actions (DPPO's act_steps; Transport: set replan_steps = 8 and α_ratio = 1). The
    /// value head reads the state ([256]×3, as ReinFlow's and DPPO's critics), without value clipping and with
    /// a squared loss (Huber δ above any return): DPPO's reward is 1 at every successful step, so raw returns
    /// reach the hundreds. Rewards are scaled by DPPO's running reward scaler and the first 2 iterations train the
    /// critic alone, as DPPO's and ReinFlow's Robomimic configs do (the paper's runs are built on them; its timing
    /// runs, L1393, name the critic warmup as one they turned off). The data collection (envs, episodes per
    /// iteration) is this machine's budget, not the paper's 50 envs: the configs say what they chose.
    pub fn robomimic_robofft() -> Self {
        let mut c = Self::robofft_vla();
        c.iterations = 20;
        c.train_scope = TrainScope::Full;
        c.rollout = RolloutConfig {
            num_envs: 8,
            episodes_per_env: 1,
            sampler: RolloutSampler::Sde { eta: 0.25, form: SdeForm::ReinflowChain },
            denoise_steps: 10,
            replan_steps: 4,
        };
        c.surrogate.n_mc = 1;
        c.surrogate.alpha_ratio = 2.0;
        c.surrogate.kl_beta = 0.0;
        c.surrogate.t_sampling = TimeSampling::Grid { steps: 10 };
        c.ppo = PpoConfig {
            clip_low: 0.02,
            clip_high: 0.02,
            beta_neg: 1.0,
            update_epochs: 10,
            minibatch_size: 10_000,
            micro_batch_size: 2_500,
            target_kl: Some(1e-2),
            // The paper's table: "the repeat-samples trick" (ReinFlow's trainer, 10 copies per epoch). At the
            // paper's 15 000 decisions per iteration an epoch is 15 steps of 10 000, not 2.
            repeat_samples: 10,
        };
        // DPPO's and ReinFlow's Robomimic configs: reward_scale_running True, n_critic_warmup_itr 2.
        c.critic = CriticConfig {
            gamma: 0.999,
            gae_lambda: 0.95,
            hidden: vec![256, 256, 256],
            value_clip: 1e9,
            huber_delta: 1e9,
            reward_scale_running: true,
            warmup_iters: 2,
        };
        (c.optim.actor_lr, c.optim.value_lr, c.optim.weight_decay) = (2e-6, 1e-3, 0.0);
        // The optimiser of the code bases these runs are built on: torch's AdamW at its default betas (0.9, 0.999)
        // for actor and critic, and no gradient clipping (DPPO's and ReinFlow's trainers clip only when a config
        // sets max_grad_norm, which none of their Robomimic configs does) — not the VLA presets' β₂ 0.95 and clip 1.
        (c.optim.adam_beta1, c.optim.adam_beta2, c.optim.max_grad_norm) = (0.9, 0.999, 0.0);
        c
    }

    /// FPO on Robomimic: `robomimic_robofft`'s shared settings with FPO's own — ODE rollouts (no SDE), α = 1,
    /// N_mc 8.
    pub fn robomimic_fpo() -> Self {
        let mut c = Self::robomimic_robofft();
        c.algorithm = Algorithm::Fpo;
        c.rollout.sampler = RolloutSampler::Ode;
        (c.surrogate.alpha_ratio, c.surrogate.n_mc) = (1.0, 8);
        c
    }

    /// DRWR on Robomimic: the shared settings, reward-weighted flow matching with one draw per chunk.
    pub fn robomimic_drwr() -> Self {
        let mut c = Self::robomimic_robofft();
        c.algorithm = Algorithm::Drwr;
        c.surrogate.n_mc = 1;
        c
    }

    /// ReinFlow as its state config defines it (`cfg/robomimic/finetune/transport/ft_ppo_reflow_mlp.yaml`, the only
    /// state-input ReinFlow config for Robomimic): 4 denoising steps all finetuned, the noise net's σ in
    /// [0.08, 0.14], entropy coefficient 0.01, clip 0.01, 5 epochs, target KL 1e-2, actor lr 4.5e-5, critic lr
    /// 6.5e-4 in its cosine cycles (warm-up 10 from 2e-5, cycle 100), batch 10 000, γ 0.999, λ 0.95 — on
    /// `robomimic_robofft`'s data collection and critic, so that the two methods share everything but the policy update.
    pub fn robomimic_reinflow() -> Self {
        let mut c = Self::robomimic_robofft();
        c.algorithm = Algorithm::Reinflow;
        c.rollout.sampler = RolloutSampler::FlowNoise;
        c.rollout.denoise_steps = 4;
        // Its noise schedule `learn_decay`: σ_max held for 35 % of the run, then down to 0.08·0.3 + 0.14·0.7 = 0.122.
        let decay = MaxStdDecay { hold_ratio: 0.35, decay_ratio: 0.7 };
        c.pi_rl = PiRlConfig { entropy_bonus: 0.01, noise_std_range: [0.08, 0.14], max_std_decay: Some(decay) };
        (c.ppo.clip_low, c.ppo.clip_high, c.ppo.update_epochs) = (0.01, 0.01, 5);
        (c.optim.actor_lr, c.optim.value_lr) = (4.5e-5, 6.5e-4);
        // Its schedule: cosine cycles of 100 iterations, 10 of linear warm-up from min_lr 2e-5 (the actor's; the
        // critic's 3e-4 of 6.5e-4 is a ratio of 0.46 where one ratio for both gives 0.44: 2.9e-4, reached only at the
        // end of a cycle).
        (c.optim.lr_warmup_iters, c.optim.lr_cycle_iters, c.optim.lr_min_ratio) = (10, 100, 2e-5 / 4.5e-5);
        c
    }

    /// RoboFFT-D with the paper's Robomimic state settings (its appendix table): DDPM rollouts with DPPO's std floor
    /// 0.1, N_mc 16 (k_i uniform on the finetuning grid), α_ratio 1 (Square / Transport 0.5), β_neg 0.125
    /// (Transport 1), target KL 0.05, actor lr 2e-5, batch 2 500, γ 0.999, λ 0.95; DPPO's 10 epochs, critic and
    /// critic lr 1e-3. The clip is DPPO's last-step clip_ploss_coef 0.01: the paper's table gives none for RoboFFT-D.
    pub fn robomimic_robofft_d() -> Self {
        let mut c = Self::robomimic_robofft();
        c.rollout.sampler = RolloutSampler::Ddpm { min_std: 0.1 };
        c.rollout.denoise_steps = 20;
        c.surrogate.n_mc = 16;
        c.surrogate.alpha_ratio = 1.0;
        c.surrogate.t_sampling = TimeSampling::Uniform;
        c.ppo = PpoConfig {
            clip_low: 0.01,
            clip_high: 0.01,
            beta_neg: 0.125,
            update_epochs: 10,
            minibatch_size: 2_500,
            // 500 chunks × N_mc 16 = 8 000 network rows per forward: 40 000 thrash a CPU's caches (2.5× slower per
            // row, `robofft bench robomimic-update`); gradients accumulate to the 2 500 of the minibatch alike.
            micro_batch_size: 500,
            target_kl: Some(0.05),
            // DPPO's trainer, which RoboFFT-D is built on, has no repeat (its batches count transitions already).
            repeat_samples: 1,
        };
        (c.optim.actor_lr, c.optim.value_lr) = (2e-5, 1e-3);
        c
    }

    /// DPPO as its Robomimic state configs define it (`cfg/robomimic/finetune/{lift,can}/ft_ppo_diffusion_mlp.yaml`):
    /// DDPM rollouts with std floor 0.1, the last 10 of 20 steps finetuned, log-prob std floor 0.1, γ_denoise 0.99,
    /// clip 1e-3 → 0.01 across the steps, 10 epochs, target KL 1, actor lr 1e-4, critic lr 1e-3, batch 7 500
    /// transitions (750 chunks of 10), γ 0.999, λ 0.95 — on the data collection and critic RoboFFT-D uses.
    pub fn robomimic_dppo() -> Self {
        let mut c = Self::robomimic_robofft_d();
        c.algorithm = Algorithm::Dppo;
        c.ppo = PpoConfig {
            clip_low: 0.01,
            clip_high: 0.01,
            beta_neg: 1.0,
            update_epochs: 10,
            minibatch_size: 750,
            micro_batch_size: 750,
            target_kl: Some(1.0),
            repeat_samples: 1,
        };
        c.dppo = DppoConfig::default();
        (c.optim.actor_lr, c.optim.value_lr) = (1e-4, 1e-3);
        c
    }

    /// Whether the update trains anything in the prefix (the VLM): θ's prefix cache then keeps its graph and
    /// θ_old/θ_ref need their own.
    pub fn prefix_trains(&self) -> bool {
        match self.train_scope {
            TrainScope::Expert => false,
            TrainScope::Full => true,
            TrainScope::Lora => self.lora.adapts_prefix(),
        }
    }

    /// Whether the run trains a critic: GAE reads its values, GRPO has none (no value forward, loss or step).
    pub fn uses_critic(&self) -> bool {
        self.advantage == Advantage::Gae
    }

    /// How many environments of a round reset with one episode id (one initial state): GRPO's G, else 1.
    pub fn envs_per_initial_state(&self) -> usize {
        match self.advantage {
            Advantage::Gae => 1,
            Advantage::Grpo => self.grpo.group_size,
        }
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
            "arena_flow_noise" => Self::arena_flow_noise(),
            "arena_fpo" => Self::arena_fpo(),
            "arena_drwr" => Self::arena_drwr(),
            "robomimic_robofft" => Self::robomimic_robofft(),
            "robomimic_fpo" => Self::robomimic_fpo(),
            "robomimic_drwr" => Self::robomimic_drwr(),
            "robomimic_reinflow" => Self::robomimic_reinflow(),
            "robomimic_robofft_d" => Self::robomimic_robofft_d(),
            "robomimic_dppo" => Self::robomimic_dppo(),
            _ => return None,
        })
    }

    /// Every problem with the settings' own values, each naming its key, the value and the valid range (NaN
    /// fails every range), in the order of the sections (LoRA's only in its scope). What the algorithm needs of
    /// them (its rollout sampler…) its objective checks: `RlConfig::checked` (in `algorithm.rs`) runs both,
    /// so that the configuration does not call into the algorithms it configures.
    pub(crate) fn setting_problems(&self) -> Vec<String> {
        let mut bad = Vec::new();
        let mut check = |key: &str, value: &dyn std::fmt::Display, ok: bool, range: &str| {
            if !ok {
                bad.push(format!("rl.{key} = {value} is out of range ({range})"));
            }
        };
        let pos = |v: f64| v > 0.0 && v.is_finite();
        let nonneg = |v: f64| v >= 0.0 && v.is_finite();
        let unit_open = |v: f64| (0.0..1.0).contains(&v);
        check("iterations", &self.iterations, self.iterations >= 1, "≥ 1");
        let r = &self.rollout;
        check("rollout.num_envs", &r.num_envs, r.num_envs >= 1, "≥ 1");
        check("rollout.episodes_per_env", &r.episodes_per_env, r.episodes_per_env >= 1, "≥ 1");
        check("rollout.denoise_steps", &r.denoise_steps, (1..=1000).contains(&r.denoise_steps), "1 to 1000");
        check("rollout.replan_steps", &r.replan_steps, r.replan_steps >= 1, "≥ 1, at most the model's action horizon");
        match r.sampler {
            RolloutSampler::Sde { eta, form: SdeForm::EulerMaruyama } => check("rollout.sampler.sde.eta", &eta, nonneg(eta), "≥ 0"),
            // ReinFlow's chain draws from N(mean, η²) at every step: η is a standard deviation, so it must be > 0.
            RolloutSampler::Sde { eta, form: SdeForm::ReinflowChain } => check("rollout.sampler.sde.eta", &eta, pos(eta), "> 0 with form = \"reinflow_chain\""),
            RolloutSampler::FlowSde { noise_level } => check("rollout.sampler.flow_sde.noise_level", &noise_level, pos(noise_level), "> 0"),
            RolloutSampler::Ddpm { min_std } => check("rollout.sampler.ddpm.min_std", &min_std, pos(min_std), "> 0"),
            RolloutSampler::Ode | RolloutSampler::FlowNoise => {}
        }
        let u = &self.update;
        check("update.prefix_cache_budget", &u.prefix_cache_budget, u.prefix_cache_budget > 0.0 && u.prefix_cache_budget <= 1.0, "(0, 1]");
        // Pushed after the range checks (whose closure holds `bad`).
        let reuse_problem = (u.prefix_cache == PrefixCacheMode::Reuse && self.prefix_trains()).then(|| {
            format!(
                "rl.update.prefix_cache = \"reuse\" needs a prefix frozen for the iteration (train_scope = \"expert\", or \"lora\" with adapters on the action expert only); with train_scope = \"{}\"{} the prefix trains, so use \"auto\" or \"recompute\"",
                self.train_scope.name(),
                if self.train_scope == TrainScope::Lora { " and adapters on the prefix" } else { "" }
            )
        });
        let sc = &self.surrogate;
        check("surrogate.n_mc", &sc.n_mc, sc.n_mc <= 1024, "≤ 1024");
        check("surrogate.alpha_ratio", &sc.alpha_ratio, pos(sc.alpha_ratio), "> 0");
        if let TimeSampling::Grid { steps } = sc.t_sampling {
            check("surrogate.t_sampling.grid.steps", &steps, (1..=1000).contains(&steps), "1 to 1000");
        }
        if let Some(c) = sc.log_ratio_clamp {
            check("surrogate.log_ratio_clamp", &c, pos(c), "> 0, or absent for none");
        }
        check("surrogate.kl_beta", &sc.kl_beta, nonneg(sc.kl_beta), "≥ 0");
        check("surrogate.anchor_weight", &sc.anchor_weight, nonneg(sc.anchor_weight), "≥ 0");
        let p = &self.ppo;
        check("ppo.clip_low", &p.clip_low, unit_open(p.clip_low), "[0, 1)");
        check("ppo.clip_high", &p.clip_high, pos(p.clip_high), "> 0");
        check("ppo.beta_neg", &p.beta_neg, p.beta_neg > 0.0 && p.beta_neg <= 1.0, "(0, 1]");
        check("ppo.update_epochs", &p.update_epochs, p.update_epochs >= 1, "≥ 1");
        check("ppo.minibatch_size", &p.minibatch_size, p.minibatch_size >= 1, "≥ 1");
        check("ppo.repeat_samples", &p.repeat_samples, (1..=1000).contains(&p.repeat_samples), "1 to 1000");
        check("ppo.micro_batch_size", &p.micro_batch_size, (1..=p.minibatch_size.max(1)).contains(&p.micro_batch_size), "1 to ppo.minibatch_size");
        if let Some(t) = p.target_kl {
            check("ppo.target_kl", &t, pos(t), "> 0, or absent for none");
        }
        check("pi_rl.entropy_bonus", &self.pi_rl.entropy_bonus, nonneg(self.pi_rl.entropy_bonus), "≥ 0");
        if let Some(d) = &self.pi_rl.max_std_decay {
            check("pi_rl.max_std_decay.hold_ratio", &d.hold_ratio, (0.0..1.0).contains(&d.hold_ratio), "[0, 1)");
            check("pi_rl.max_std_decay.decay_ratio", &d.decay_ratio, (0.0..=1.0).contains(&d.decay_ratio), "[0, 1]");
        }
        let d = &self.dppo;
        check("dppo.denoising_discount", &d.denoising_discount, d.denoising_discount > 0.0 && d.denoising_discount <= 1.0, "(0, 1]");
        check("dppo.clip_base", &d.clip_base, pos(d.clip_base), "> 0");
        check("dppo.clip_rate", &d.clip_rate, pos(d.clip_rate), "> 0");
        check("dppo.log_prob_std_floor", &d.log_prob_std_floor, pos(d.log_prob_std_floor), "> 0");
        let [lo, hi] = d.log_prob_clamp;
        check("dppo.log_prob_clamp", &format!("[{lo}, {hi}]"), lo.is_finite() && hi.is_finite() && lo < hi, "[min, max] with min < max");
        let c = &self.critic;
        check("critic.gamma", &c.gamma, c.gamma > 0.0 && c.gamma <= 1.0, "(0, 1]");
        check("critic.gae_lambda", &c.gae_lambda, (0.0..=1.0).contains(&c.gae_lambda), "[0, 1]");
        // The length first: a list of millions of layers is refused as one problem, before anything loops over it.
        let layers = c.hidden.len();
        check("critic.hidden (its length)", &layers, layers <= MAX_CRITIC_LAYERS, &format!("at most {MAX_CRITIC_LAYERS} layers; π_RL's value head has 3"));
        if layers <= MAX_CRITIC_LAYERS {
            for (i, &w) in c.hidden.iter().enumerate() {
                check(&format!("critic.hidden[{i}]"), &w, (1..=65_536).contains(&w), "1 to 65536");
            }
        }
        check("critic.value_clip", &c.value_clip, pos(c.value_clip), "> 0");
        check("critic.huber_delta", &c.huber_delta, pos(c.huber_delta), "> 0");
        let o = &self.optim;
        check("optim.actor_lr", &o.actor_lr, pos(o.actor_lr), "> 0");
        check("optim.value_lr", &o.value_lr, pos(o.value_lr), "> 0");
        check("optim.adam_beta1", &o.adam_beta1, unit_open(o.adam_beta1), "[0, 1)");
        check("optim.adam_beta2", &o.adam_beta2, unit_open(o.adam_beta2), "[0, 1)");
        check("optim.adam_eps", &o.adam_eps, pos(o.adam_eps), "> 0");
        check("optim.weight_decay", &o.weight_decay, nonneg(o.weight_decay), "≥ 0");
        check("optim.max_grad_norm", &o.max_grad_norm, nonneg(o.max_grad_norm), "≥ 0; 0: no clip");
        check("optim.lr_min_ratio", &o.lr_min_ratio, (0.0..=1.0).contains(&o.lr_min_ratio), "[0, 1]");
        check("optim.max_nonfinite_updates", &o.max_nonfinite_updates, o.max_nonfinite_updates >= 1, "≥ 1");
        bad.extend(reuse_problem);
        if o.lr_cycle_iters > 0 && o.lr_warmup_iters >= o.lr_cycle_iters {
            bad.push(format!(
                "rl.optim.lr_warmup_iters = {} must be below rl.optim.lr_cycle_iters = {} (each cycle warms up, then anneals)",
                o.lr_warmup_iters, o.lr_cycle_iters
            ));
        }
        if self.advantage == Advantage::Grpo && (c.reward_scale_running || c.warmup_iters > 0) {
            bad.push(format!(
                "rl.critic.reward_scale_running = {} / rl.critic.warmup_iters = {} need a critic, and rl.advantage = \"grpo\" trains none: remove them",
                c.reward_scale_running, c.warmup_iters
            ));
        }
        bad.extend(self.grpo.problems(self.advantage == Advantage::Grpo, r.num_envs));
        if self.train_scope == TrainScope::Lora {
            bad.extend(self.lora.problems());
        }
        bad
    }
}
