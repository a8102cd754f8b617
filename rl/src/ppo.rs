//! PPO's clipped objective over any per-sample log-ratio (exact log-probs for π_RL, the surrogate for
//! RoboFFT), with separate low/high clip and the optional negative-advantage discount β_neg.

use candle_core::{Result, Tensor};

#[derive(Debug, Clone, Copy)]
pub struct ClipConfig {
    pub clip_low: f64,
    pub clip_high: f64,
    /// Multiplies the loss of negative-advantage samples (1 = plain PPO).
    pub beta_neg: f64,
}

impl From<&crate::config::PpoConfig> for ClipConfig {
    /// `[rl.ppo]`'s clip settings: the one place they become a `ClipConfig`.
    fn from(p: &crate::config::PpoConfig) -> Self {
        Self { clip_low: p.clip_low, clip_high: p.clip_high, beta_neg: p.beta_neg }
    }
}

#[derive(Debug, Clone, Copy, Default)]
pub struct RatioStats {
    pub ratio_mean: f64,
    pub ratio_min: f64,
    pub ratio_max: f64,
    pub clip_fraction: f64,
    /// E[(ρ − 1) − log ρ]: low-variance estimate of KL(π_old ‖ π_θ).
    pub approx_kl: f64,
}

/// `mean(max(−Â·ρ, −Â·clip(ρ, 1−ε_low, 1+ε_high)))`, with negative-advantage rows scaled by β_neg.
/// log_ratio and advantages are [B].
pub fn clipped_objective(log_ratio: &Tensor, advantages: &Tensor, c: ClipConfig) -> Result<(Tensor, RatioStats)> {
    let n = log_ratio.dim(0)?;
    clipped_objective_with(log_ratio, advantages, &vec![(c.clip_low, c.clip_high); n], c.beta_neg)
}

/// [`clipped_objective`] with a symmetric clip of its own for every row (DPPO's clip per denoising step).
pub fn clipped_objective_per_row(log_ratio: &Tensor, advantages: &Tensor, clips: &[f64], beta_neg: f64) -> Result<(Tensor, RatioStats)> {
    let clips: Vec<(f64, f64)> = clips.iter().map(|&c| (c, c)).collect();
    clipped_objective_with(log_ratio, advantages, &clips, beta_neg)
}

/// The clipped objective with row r clipped to [1 − clips[r].0, 1 + clips[r].1].
fn clipped_objective_with(log_ratio: &Tensor, advantages: &Tensor, clips: &[(f64, f64)], beta_neg: f64) -> Result<(Tensor, RatioStats)> {
    let n = log_ratio.dim(0)?;
    if clips.len() != n || advantages.dim(0)? != n {
        return Err(candle_core::Error::Msg(format!("clipped objective: {n} log-ratios, {} advantages, {} clips", advantages.dim(0)?, clips.len())));
    }
    let dev = log_ratio.device();
    let ratio = log_ratio.exp()?;
    let lower = Tensor::from_vec(clips.iter().map(|c| (1.0 - c.0) as f32).collect::<Vec<f32>>(), n, dev)?;
    let upper = Tensor::from_vec(clips.iter().map(|c| (1.0 + c.1) as f32).collect::<Vec<f32>>(), n, dev)?;
    let unclipped = (advantages.neg()? * &ratio)?;
    let clipped = (advantages.neg()? * ratio.maximum(&lower)?.minimum(&upper)?)?;
    let per_sample = unclipped.maximum(&clipped)?;
    let per_sample = if beta_neg != 1.0 {
        let neg = advantages.lt(0f32)?.to_dtype(candle_core::DType::F32)?;
        let w = ((neg * (beta_neg - 1.0))? + 1.0)?;
        (per_sample * w)?
    } else {
        per_sample
    };
    let loss = per_sample.mean_all()?;
    // The ratio statistics' inputs in one device → host copy.
    let rows = robofft_model::host::to_vec2::<f32>(&Tensor::stack(&[ratio.detach(), advantages.detach(), log_ratio.detach()], 0)?)?;
    let [r, a, lr]: [Vec<f32>; 3] = rows.try_into().map_err(|_| candle_core::Error::Msg("ratio statistics: three rows expected".into()))?;
    let nf = r.len().max(1) as f64;
    let clipped_n = r
        .iter()
        .zip(&a)
        .zip(clips)
        .filter(|((&r, &a), &(lo, hi))| is_clipped(r as f64, a as f64, ClipConfig { clip_low: lo, clip_high: hi, beta_neg }))
        .count();
    let stats = RatioStats {
        ratio_mean: r.iter().map(|&x| x as f64).sum::<f64>() / nf,
        ratio_min: r.iter().cloned().fold(f32::INFINITY, f32::min) as f64,
        ratio_max: r.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64,
        clip_fraction: clipped_n as f64 / nf,
        approx_kl: r.iter().zip(&lr).map(|(&r, &l)| (r as f64 - 1.0) - l as f64).sum::<f64>() / nf,
    };
    Ok((loss, stats))
}

/// Where the clipped branch is the one taken (and its gradient is zero): ρ above 1+ε_high with Â > 0,
/// or below 1−ε_low with Â < 0.
pub fn is_clipped(ratio: f64, advantage: f64, c: ClipConfig) -> bool {
    (advantage > 0.0 && ratio > 1.0 + c.clip_high) || (advantage < 0.0 && ratio < 1.0 - c.clip_low)
}
