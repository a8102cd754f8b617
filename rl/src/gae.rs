//! Generalised advantage estimation over chunk steps (one step = one policy call = one executed chunk).
//! A terminated episode (task solved) bootstraps nothing; a truncated one (time limit) bootstraps with the
//! value of its last observation, because the task could have continued. Before it, optionally, DPPO's running
//! reward scale (`RunningRewardScale`).

use serde::{Deserialize, Serialize};

/// One chunk step of a trajectory.
#[derive(Debug, Clone, Copy)]
pub struct ChunkStep {
    pub reward: f32,
    pub value: f32,
    pub terminated: bool,
    pub truncated: bool,
    /// V(observation after this step), used when the step is `truncated` or is the last one collected
    /// without the episode having ended.
    pub bootstrap_value: f32,
}

/// Advantages and returns (advantage + value) for consecutive steps of one environment; an episode ends at
/// any terminated or truncated step (the next step, if any, starts a new episode).
pub fn chunk_advantage(steps: &[ChunkStep], gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let n = steps.len();
    let mut adv = vec![0f32; n];
    let mut next_adv = 0f32;
    for k in (0..n).rev() {
        let s = steps[k];
        let episode_ends = s.terminated || s.truncated || k + 1 == n;
        let next_value = if s.terminated {
            0.0
        } else if s.truncated || k + 1 == n {
            s.bootstrap_value
        } else {
            steps[k + 1].value
        };
        let delta = s.reward + gamma * next_value - s.value;
        let carry = if episode_ends { 0.0 } else { gamma * lambda * next_adv };
        adv[k] = delta + carry;
        next_adv = adv[k];
    }
    let ret = adv.iter().zip(steps).map(|(a, s)| a + s.value).collect();
    (adv, ret)
}

/// (x − mean) / (std + 1e-5) over the batch.
pub fn normalize(x: &mut [f32]) {
    if x.is_empty() {
        return;
    }
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n;
    let std = var.sqrt();
    for v in x.iter_mut() {
        *v = (*v - mean) / (std + 1e-5);
    }
}

/// 1 − Var(returns − values) / Var(returns): how much of the return the critic explains.
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f32 {
    let n = returns.len().max(1) as f32;
    let mean = |x: &[f32]| x.iter().sum::<f32>() / n;
    let var = |x: &[f32]| {
        let m = mean(x);
        x.iter().map(|v| (v - m).powi(2)).sum::<f32>() / n
    };
    let diff: Vec<f32> = returns.iter().zip(values).map(|(r, v)| r - v).collect();
    let vr = var(returns);
    if vr < 1e-12 {
        f32::NAN
    } else {
        1.0 - var(&diff) / vr
    }
}

/// DPPO's running reward scaler (its `reward_scale_running`, after the return normalisation of Engstrom et al.
/// 2020, §9.3): the discounted sum of each episode's rewards so far, R_t = r_t + γ R_{t−1} (restarted at each
/// episode's first step), feeds running moments over every step seen; each reward is then divided by the
/// running standard deviation and clipped to ±`clip`. The constants are DPPO's (`util/reward_scaling.py`, made
/// with its defaults by the PPO agents): γ 0.99 — not the critic's γ —, clip 10, ε 1e-8 under the root, and
/// moments that start at mean 0, variance 1 with a count of 1e-4 and combine batches as its code does
/// (M2 / (count − 1)). The moments are the run's state: saved with it and restored on resume.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RunningRewardScale {
    pub mean: f64,
    pub var: f64,
    pub count: f64,
}

impl Default for RunningRewardScale {
    fn default() -> Self {
        Self { mean: 0.0, var: 1.0, count: 1e-4 }
    }
}

impl RunningRewardScale {
    pub const GAMMA: f64 = 0.99;
    pub const CLIP: f64 = 10.0;
    pub const EPS: f64 = 1e-8;

    /// Scales `episodes` (each one environment's consecutive steps, `first[k]` where an episode starts) in place:
    /// the moments take in this batch's discounted sums first, then every reward is divided by the new std.
    pub fn scale(&mut self, rewards: &mut [Vec<f32>], first: &[Vec<bool>]) {
        let mut sums = Vec::new();
        for (r, f) in rewards.iter().zip(first) {
            let mut prev = 0.0f64;
            for (&x, &starts) in r.iter().zip(f) {
                prev = x as f64 + if starts { 0.0 } else { Self::GAMMA * prev };
                sums.push(prev);
            }
        }
        if sums.is_empty() {
            return;
        }
        let n = sums.len() as f64;
        let batch_mean = sums.iter().sum::<f64>() / n;
        let batch_var = sums.iter().map(|v| (v - batch_mean).powi(2)).sum::<f64>() / n;
        let delta = batch_mean - self.mean;
        let total = self.count + n;
        let m2 = self.var * self.count + batch_var * n + delta * delta * self.count * n / total;
        self.mean += delta * n / total;
        self.var = m2 / (total - 1.0);
        self.count = total;
        let std = (self.var + Self::EPS).sqrt();
        for x in rewards.iter_mut().flatten() {
            *x = (*x as f64 / std).clamp(-Self::CLIP, Self::CLIP) as f32;
        }
    }
}
