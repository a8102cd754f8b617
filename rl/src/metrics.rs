//! The names of the metrics an iteration reports, written once: the trainer emits them, the runner records
//! them in `metrics.jsonl` and prints them, the plots read them.

use std::collections::BTreeMap;

pub type Metrics = BTreeMap<String, f64>;

/// Rollout success rate (episodes that succeeded at least once, infrastructure failures not counted).
pub const ENV_SUCCESS: &str = "env/success_once";
pub const ENV_RETURN: &str = "env/return";
pub const ENV_EPISODE_LEN: &str = "env/episode_len";
pub const ENV_EPISODES: &str = "env/episodes";
pub const ENV_INFRA_FAILURES: &str = "env/infra_failures";
pub const ENV_CHUNK_SAMPLES: &str = "env/chunk_samples";
/// 1 when the iteration's update read every sample's prefix from the rollout (`rl.update.prefix_cache`), 0 when it recomputed.
pub const PREFIX_REUSED: &str = "update/prefix_reused";
/// Environment steps of the iteration's counted episodes (the x-axis of curves accumulates it).
pub const ENV_STEPS_ITER: &str = "env/steps";
pub const ACTOR_LR: &str = "train/actor/lr";
pub const RATIO: &str = "train/actor/ratio";
pub const RATIO_MIN: &str = "train/actor/ratio_min";
pub const RATIO_MAX: &str = "train/actor/ratio_max";
pub const CLIP_FRACTION: &str = "train/actor/clip_fraction";
/// Low-variance estimate of KL(π_old‖π_θ).
pub const APPROX_KL: &str = "train/actor/approx_kl";
/// The surrogate KL(π_θ‖π_ref) (RoboFFT with β > 0).
pub const KL_REF: &str = "train/actor/kl_ref";
/// The actor's and the critic's global gradient norms before `rl.optim.max_grad_norm` clips them (mean over the
/// iteration's optimiser steps).
pub const GRAD_NORM: &str = "train/actor/grad_norm";
pub const CRITIC_GRAD_NORM: &str = "train/critic/grad_norm";
pub const POLICY_LOSS: &str = "train/actor/policy_loss";
pub const SURROGATE_LOSS: &str = "train/actor/surrogate_loss";
pub const FM_LOSS: &str = "train/actor/fm_loss";
pub const ENTROPY: &str = "train/actor/entropy";
/// The learned noise net's upper bound σ_max this iteration (ReinFlow's `learn_decay` lowers it).
pub const NOISE_STD_MAX: &str = "train/actor/noise_std_max";
pub const TARGET_KL_STOP: &str = "train/actor/target_kl_stop";
/// Fraction of the update's micro-batches whose L_old / L_ref came from an earlier epoch (fixed draws).
pub const FROZEN_REUSED: &str = "train/actor/frozen_reused";
/// RoboFFT-D's anchor term: θ's surrogate matching loss on the anchor's samples (before its weight λ_anchor).
pub const ANCHOR_LOSS: &str = "train/actor/anchor_loss";
/// Whether the held-out evaluation refreshed RoboFFT-D's best-evaluation anchor (1) or kept it (0).
pub const ANCHOR_REFRESHED: &str = "eval/anchor_refreshed";
/// Optimiser steps of the iteration skipped for a non-finite loss or gradient norm.
pub const SKIPPED_UPDATES: &str = "train/skipped_updates";
/// Optimiser steps the iteration made. 0 means it trained nothing (GRPO with every group outside its success
/// band, every step skipped): said in a warning, and a run none of whose iterations trained fails.
pub const OPTIMIZER_STEPS: &str = "train/optimizer_steps";
pub const VALUE_LOSS: &str = "train/critic/value_loss";
pub const VALUE_CLIP_RATIO: &str = "train/critic/value_clip_ratio";
pub const EXPLAINED_VARIANCE: &str = "train/critic/explained_variance";
/// The running reward scale's divisor, √(var + ε) (`rl.critic.reward_scale_running`).
pub const REWARD_SCALE_STD: &str = "train/critic/reward_scale_std";
/// 1 in a critic-warmup iteration (`rl.critic.warmup_iters`): the actor took no step.
pub const CRITIC_WARMUP: &str = "train/critic/warmup";
/// GRPO (critic-free, so no critic metrics): the rollout's groups, those inside the success band (trained on),
/// their chunk samples, and the mean within-group standard deviation of the return over the kept groups.
pub const GRPO_GROUPS: &str = "train/grpo/groups";
pub const GRPO_KEPT_GROUPS: &str = "train/grpo/kept_groups";
pub const GRPO_KEPT_SAMPLES: &str = "train/grpo/kept_samples";
pub const GRPO_RETURN_STD: &str = "train/grpo/return_std";
pub const TIME_ROLLOUT: &str = "time/rollout_s";
pub const TIME_UPDATE: &str = "time/update_s";
/// Parts of `time/rollout_s`: the policy calls' prefixes (pre-processing + VLM), their samplers (denoising),
/// the environments' resets and steps.
pub const TIME_ROLLOUT_PREFIX: &str = "time/rollout_prefix_s";
pub const TIME_ROLLOUT_DENOISE: &str = "time/rollout_denoise_s";
pub const TIME_ROLLOUT_ENV: &str = "time/rollout_env_s";
pub const ITERATION: &str = "iteration";
/// Cumulative environment steps of the run (a `metrics.jsonl` field).
pub const ENV_STEPS: &str = "env_steps";
/// Held-out evaluation success (fraction).
pub const EVAL_SUCCESS: &str = "eval/success";
pub const EVAL_EPISODES: &str = "eval/episodes";
pub const EVAL_EPISODE_LEN: &str = "eval/episode_len";
pub const EVAL_INFRA_FAILURES: &str = "eval/infra_failures";
