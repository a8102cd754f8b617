//! GRPO: group-relative, critic-free advantages (Shao et al. 2024, DeepSeekMath; RLinf's embodied GRPO for π0).
//! A group is G episodes from one initial state — G environments of a round reset with the same episode id
//! (an arena seed, a LIBERO task and init-state id; `Trainer::collect` hands them out). Each episode's return R
//! is standardised within its group, A = (R − mean) / (std + ε), and every chunk of the episode carries that A;
//! no critic is evaluated, trained or stepped. Groups whose mean return lies outside the success band are
//! dropped (all-fail or all-succeed groups carry no signal after standardisation, and a band keeps the nearly
//! uniform ones out too). The objective (RoboFFT's surrogate, Flow-SDE, …) is unchanged: it reads `advantage`.
//!
//! The rule as RLinf implements it (github.com/RLinf/RLinf at a3816b5; its π0 GRPO configs
//! `examples/embodiment/config/libero_*_grpo_openpi.yaml`: `group_size: 8`, `filter_rewards: True`,
//! `rewards_lower_bound: 0.1`, `rewards_upper_bound: 0.9`, no value head):
//! - R is the episode's undiscounted sum of rewards (`calculate_scores` in `rlinf/algorithms/utils.py`). In
//!   LIBERO and the arena the reward is 1 at the first success and 0 otherwise, so R is the episode's success
//!   and a group's mean return is its success rate.
//! - A = (R − mean) / (std + ε) with torch's default std, the unbiased one (÷ (G − 1)), and ε = 1e-6
//!   (`compute_grpo_advantages` in `rlinf/algorithms/advantages.py`); the same A is broadcast to every chunk
//!   step of the episode up to its end (the loss mask).
//! - A group is kept when lower ≤ mean return ≤ upper, both bounds inclusive; the others are masked out of the
//!   loss as a whole group (`preprocess_embodied_batch` in `rlinf/utils/utils.py`). Here their samples are left
//!   out of the update, which is the same for a loss averaged over the kept samples.
//!
//! One choice RLinf does not face: an episode lost to an infrastructure failure (a crashed simulator worker)
//! has no return. It leaves its group, which is judged on the episodes that remain, and dropped when fewer
//! than two remain (a standard deviation needs two).

use crate::metrics::{self as key, Metrics};
use crate::rollout::ChunkSample;
use anyhow::{bail, Result};
use robofft_env::EpisodeRecord;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `[rl.grpo]`: the groups and their filter. The defaults are RLinf's π0 setting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GrpoConfig {
    /// G: episodes per group, all from one initial state; `rl.rollout.num_envs` must be a multiple of it.
    pub group_size: usize,
    /// [lower, upper]: groups whose mean return (success rate) lies outside are dropped; both bounds inclusive.
    pub success_band: [f64; 2],
    /// ε of A = (R − mean) / (std + ε).
    pub eps: f64,
}

impl Default for GrpoConfig {
    fn default() -> Self {
        Self { group_size: 8, success_band: [0.1, 0.9], eps: 1e-6 }
    }
}

impl GrpoConfig {
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Problems with the values, each naming its key, the value and the valid range; `on` says whether
    /// `rl.advantage = "grpo"` (only then must the environments split into groups).
    pub fn problems(&self, on: bool, num_envs: usize) -> Vec<String> {
        let mut bad = Vec::new();
        let g = self.group_size;
        if !(2..=65_536).contains(&g) {
            bad.push(format!("rl.grpo.group_size = {g} is out of range (2 to 65536: a group's standard deviation needs two episodes)"));
        } else if on && !num_envs.is_multiple_of(g) {
            bad.push(format!(
                "rl.rollout.num_envs = {num_envs} is not a multiple of rl.grpo.group_size = {g} (each group is {g} environments reset to one initial state)"
            ));
        }
        let [lo, hi] = self.success_band;
        if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi && hi <= 1.0) {
            bad.push(format!("rl.grpo.success_band = [{lo}, {hi}] is out of range (0 ≤ lower ≤ upper ≤ 1)"));
        } else if (2..=65_536).contains(&g) && !(1..g).any(|k| in_band(k as f64 / g as f64, self.success_band)) {
            // A group of G episodes has a mean k/G; only 0 < k < G has a spread to learn from (all-fail and
            // all-succeed groups have A = 0). A band holding none of those drops every group, every iteration.
            let near: Vec<String> = (1..g)
                .map(|k| k as f64 / g as f64)
                .filter(|m| (m - lo).abs() <= 1.5 / g as f64 || (m - hi).abs() <= 1.5 / g as f64)
                .take(4)
                .map(|m| format!("{m:.4}"))
                .collect();
            bad.push(format!(
                "rl.grpo.success_band = [{lo}, {hi}] holds no success rate a group of rl.grpo.group_size = {g} episodes can have with a spread to learn from (k/{g} for 0 < k < {g}; nearest: {}), so every group would be dropped and nothing trained; widen the band",
                near.join(", ")
            ));
        }
        if !(self.eps > 0.0 && self.eps.is_finite()) {
            bad.push(format!("rl.grpo.eps = {} is out of range (> 0)", self.eps));
        }
        bad
    }
}

/// A = (R − mean) / (std + ε) for the returns of one group, std unbiased (÷ (n − 1)) as torch's default.
pub fn group_advantages(returns: &[f64], eps: f64) -> Vec<f64> {
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let std = var.sqrt();
    returns.iter().map(|r| (r - mean) / (std + eps)).collect()
}

/// Whether a group with this mean return is trained on: lower ≤ mean ≤ upper.
pub fn in_band(mean: f64, band: [f64; 2]) -> bool {
    band[0] <= mean && mean <= band[1]
}

/// The GRPO advantages of a rollout: `samples` and `episodes` as `rollout::collect` returns them (rounds of one
/// episode per environment, samples of an environment in time order, records in round-major environment order).
/// Returns the samples of the kept groups, each with its episode's advantage (`ret` = its return; `value`
/// stays 0: there is no critic), and the metrics of the grouping.
pub fn assign(samples: Vec<ChunkSample>, episodes: &[EpisodeRecord], num_envs: usize, cfg: &GrpoConfig) -> Result<(Vec<ChunkSample>, Metrics)> {
    let g = cfg.group_size;
    if num_envs == 0 || !num_envs.is_multiple_of(g) || !episodes.len().is_multiple_of(num_envs) {
        bail!("GRPO: {} episodes on {num_envs} environments do not split into rounds of groups of rl.grpo.group_size = {g}", episodes.len());
    }
    // Each environment's samples split into its episodes at the chunk that ended each (terminated or
    // truncated; an infrastructure failure ends as truncated): the k-th is episode k·num_envs + env.
    let mut episode_of = vec![usize::MAX; samples.len()];
    let mut seen = vec![0usize; num_envs];
    for (k, s) in samples.iter().enumerate() {
        let Some(round) = seen.get_mut(s.env) else { bail!("GRPO: a sample of environment {} on {num_envs} environments", s.env) };
        episode_of[k] = *round * num_envs + s.env;
        if s.terminated || s.truncated {
            *round += 1;
        }
    }
    let rounds = episodes.len() / num_envs;
    if seen.iter().any(|&r| r != rounds) {
        bail!("GRPO: the samples end {seen:?} episodes per environment, the rollout recorded {rounds}");
    }
    // Groups by episode id: the same id is the same initial state. Each must be G episodes of one round.
    let mut groups: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
    for (i, e) in episodes.iter().enumerate() {
        groups.entry(e.episode).or_default().push(i);
    }
    let mut advantage: Vec<Option<(f64, f64)>> = vec![None; episodes.len()];
    let (mut kept, mut stds) = (0usize, Vec::new());
    for (id, members) in &groups {
        if members.len() != g || members.iter().any(|&i| i / g != members[0] / g) {
            bail!("GRPO: episode id {id} was reset in {} environments ({members:?}), not in one group of rl.grpo.group_size = {g}", members.len());
        }
        let counted: Vec<usize> = members.iter().copied().filter(|&i| !episodes[i].infra_failure).collect();
        if counted.len() < 2 {
            continue;
        }
        let returns: Vec<f64> = counted.iter().map(|&i| episodes[i].ret as f64).collect();
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        if !in_band(mean, cfg.success_band) {
            continue;
        }
        kept += 1;
        let adv = group_advantages(&returns, cfg.eps);
        let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (returns.len() - 1) as f64;
        stds.push(var.sqrt());
        for ((&i, a), r) in counted.iter().zip(adv).zip(returns) {
            advantage[i] = Some((a, r));
        }
    }
    let kept_samples: Vec<ChunkSample> = samples
        .into_iter()
        .zip(episode_of)
        .filter_map(|(mut s, e)| {
            let (a, r) = advantage[e]?;
            (s.advantage, s.ret) = (a as f32, r as f32);
            Some(s)
        })
        .collect();
    let mut m = Metrics::new();
    m.insert(key::GRPO_GROUPS.into(), groups.len() as f64);
    m.insert(key::GRPO_KEPT_GROUPS.into(), kept as f64);
    m.insert(key::GRPO_KEPT_SAMPLES.into(), kept_samples.len() as f64);
    if !stds.is_empty() {
        m.insert(key::GRPO_RETURN_STD.into(), stds.iter().sum::<f64>() / stds.len() as f64);
    }
    Ok((kept_samples, m))
}
