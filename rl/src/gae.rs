//! Generalised advantage estimation over chunk steps (one step = one policy call = one executed chunk).
//! A terminated episode (task solved) bootstraps nothing; a truncated one (time limit) bootstraps with the
//! value of its last observation, because the task could have continued.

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
