//! DDPM as DPPO runs its diffusion policies (Ren et al., 2024; `model/diffusion/diffusion.py` and
//! `sampling.py` of irom-princeton/dppo): the cosine schedule, ε-prediction with x̂0 clamped, the posterior
//! step with its clipped log-variance, DDIM with η = 0 as the option the pixel runs use — and RoboFFT-D's
//! clipped log-SNR weights on a finetuning grid (the paper's appendix, "Delta-log-SNR weighting").
//!
//! Indices are DPPO's: denoising index k ∈ {0, …, T−1}, k = T−1 the noisiest, sampling runs k = T−1 down to 0,
//! and "the last K steps" finetuned are k ∈ {0, …, K−1}. The schedule is computed in f64 (DPPO computes its
//! betas in numpy f64 and holds them as f32 tensors: the difference is f32 rounding, ≤ 6e-8 relative).

use crate::error::{Error, Result};
use candle_core::Tensor;

/// Improved-DDPM's offset of the cosine schedule (Nichol & Dhariwal, 2021), DPPO's `s`.
pub const COSINE_OFFSET: f64 = 0.008;
/// DPPO clips every β at this.
pub const MAX_BETA: f64 = 0.999;
/// DPPO clips the posterior variance at this before its log (the variance at k = 0 is exactly 0).
pub const MIN_POSTERIOR_VAR: f64 = 1e-20;
/// DPPO's std floor of the evaluation sampler's noisy steps.
pub const EVAL_STD_FLOOR: f64 = 1e-3;

/// A diffusion policy's denoising settings, as its bundle records them (DPPO's Robomimic state runs: 20 steps, the
/// last 10 finetuned).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionConfig {
    /// T: denoising steps of the cosine DDPM.
    pub denoising_steps: usize,
    /// K: the last K steps (k < K) are finetuned through a trainable copy; the earlier ones stay frozen.
    pub ft_denoising_steps: usize,
    /// σ_min of RoboFFT-D's clipped log-SNR weights (σ̃² = max(1 − ᾱ, σ_min²)). The paper gives no value; robofft's
    /// 0.05 bounds the weight of the cleanest step at (λ̃_clean − λ̃_0)/2 ≈ 0.58 on DPPO's 20-step schedule.
    #[serde(default = "default_log_snr_sigma_min")]
    pub log_snr_sigma_min: f64,
    /// The evaluation sampler: absent, DPPO's deterministic-mode DDPM over all T steps (its state runs); a number
    /// n, deterministic DDIM (η = 0) on DPPO's uniform grid of n steps (its pixel runs' evaluation). Rollouts
    /// always run DDPM.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_ddim_steps: Option<usize>,
}

fn default_log_snr_sigma_min() -> f64 {
    0.05
}

impl DiffusionConfig {
    /// DPPO's Robomimic state setting: 20 steps, 10 finetuned.
    pub fn dppo() -> Self {
        Self { denoising_steps: 20, ft_denoising_steps: 10, log_snr_sigma_min: default_log_snr_sigma_min(), eval_ddim_steps: None }
    }

    /// Every value in range, each problem naming its key.
    pub fn validate(&self) -> Result<()> {
        if self.denoising_steps == 0 {
            return Err(Error::Input("diffusion.denoising_steps = 0 is out of range (≥ 1)".into()));
        }
        if !(1..=self.denoising_steps).contains(&self.ft_denoising_steps) {
            return Err(Error::Input(format!(
                "diffusion.ft_denoising_steps = {} is out of range (1 to diffusion.denoising_steps, {})",
                self.ft_denoising_steps, self.denoising_steps
            )));
        }
        let s = self.log_snr_sigma_min;
        if !(s > 0.0 && s * s < 0.5) {
            return Err(Error::Input(format!("diffusion.log_snr_sigma_min = {s} is out of range (0 < σ_min, σ_min² < 0.5)")));
        }
        if let Some(n) = self.eval_ddim_steps {
            if !(1..=self.denoising_steps).contains(&n) {
                return Err(Error::Input(format!(
                    "diffusion.eval_ddim_steps = {n} is out of range (1 to diffusion.denoising_steps, {})",
                    self.denoising_steps
                )));
            }
        }
        Ok(())
    }

    /// RoboFFT-D's weight Δλ̃_k/2 of each finetuned index k = 0..K (the DDPM finetuning grid).
    pub fn surrogate_weights(&self, schedule: &DdpmSchedule) -> Result<Vec<f64>> {
        let grid: Vec<usize> = (0..self.ft_denoising_steps).collect();
        Ok(schedule.delta_log_snr_weights(&grid, self.log_snr_sigma_min.powi(2))?.into_iter().map(|w| w / 2.0).collect())
    }
}

/// The noise schedule of a T-step DDPM and the coefficients its forward and reverse steps use.
#[derive(Debug, Clone, PartialEq)]
pub struct DdpmSchedule {
    /// β_k, k = 0..T.
    pub betas: Vec<f64>,
    /// ᾱ_k = Π_{j ≤ k} (1 − β_j).
    pub alpha_bar: Vec<f64>,
}

/// The reverse step k → k−1 of DDPM: μ = `mu_x0`·x̂0 + `mu_xk`·x_k, variance exp(`logvar`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Posterior {
    pub mu_x0: f64,
    pub mu_xk: f64,
    pub logvar: f64,
}

impl DdpmSchedule {
    /// DPPO's cosine schedule of `steps` denoising steps: ᾱ(u) = cos²((u + s)/(1 + s)·π/2) normalised by ᾱ(0) at
    /// u = i/T, i = 0..=T, and β_i = 1 − ᾱ(u_{i+1})/ᾱ(u_i) clipped to [0, 0.999]. (DPPO writes the grid as
    /// linspace(0, T+1, T+1)/(T+1), which is i/T.)
    pub fn cosine(steps: usize) -> Result<Self> {
        if steps == 0 {
            return Err(Error::Input("a diffusion policy needs at least 1 denoising step, got 0".into()));
        }
        let f = |i: usize| {
            let u = i as f64 / steps as f64;
            ((u + COSINE_OFFSET) / (1.0 + COSINE_OFFSET) * std::f64::consts::FRAC_PI_2).cos().powi(2)
        };
        let betas: Vec<f64> = (0..steps).map(|i| (1.0 - f(i + 1) / f(i)).clamp(0.0, MAX_BETA)).collect();
        let mut alpha_bar = Vec::with_capacity(steps);
        let mut acc = 1.0;
        for b in &betas {
            acc *= 1.0 - b;
            alpha_bar.push(acc);
        }
        Ok(Self { betas, alpha_bar })
    }

    /// T.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// ᾱ_{k−1}, with ᾱ_{−1} = 1 (the clean action).
    pub fn alpha_bar_prev(&self, k: usize) -> f64 {
        if k == 0 {
            1.0
        } else {
            self.alpha_bar[k - 1]
        }
    }

    /// The forward process q(x_k | x_0): x_k = `.0`·x_0 + `.1`·ε.
    pub fn forward_coefs(&self, k: usize) -> (f64, f64) {
        let a = self.alpha_bar[k];
        (a.sqrt(), (1.0 - a).sqrt())
    }

    /// x̂0 from an ε prediction: x̂0 = `.0`·x_k − `.1`·ε.
    pub fn x0_coefs(&self, k: usize) -> (f64, f64) {
        let a = self.alpha_bar[k];
        ((1.0 / a).sqrt(), (1.0 / a - 1.0).sqrt())
    }

    /// The posterior q(x_{k−1} | x_k, x_0) DDPM samples from: mean coefficients and the clipped log-variance
    /// β_k (1 − ᾱ_{k−1}) / (1 − ᾱ_k).
    pub fn posterior(&self, k: usize) -> Posterior {
        let (b, a, a_prev) = (self.betas[k], self.alpha_bar[k], self.alpha_bar_prev(k));
        Posterior {
            mu_x0: b * a_prev.sqrt() / (1.0 - a),
            mu_xk: (1.0 - a_prev) * (1.0 - b).sqrt() / (1.0 - a),
            logvar: (b * (1.0 - a_prev) / (1.0 - a)).max(MIN_POSTERIOR_VAR).ln(),
        }
    }

    /// The posterior's std at step k (1e-10 at k = 0, where the variance is clipped at 1e-20).
    pub fn posterior_std(&self, k: usize) -> f64 {
        (0.5 * self.posterior(k).logvar).exp()
    }

    /// The std of step k in a finetuning rollout: the posterior's floored at `floor` at every step, the last
    /// (k = 0) included (DPPO's `min_sampling_denoising_std`, 0.1 in all four of its Robomimic state configs).
    pub fn rollout_std(&self, k: usize, floor: f64) -> f64 {
        self.posterior_std(k).max(floor)
    }

    /// The std of step k when evaluating (DPPO's deterministic DDPM): none at the last step, else the
    /// posterior's floored at 1e-3.
    pub fn eval_std(&self, k: usize) -> f64 {
        if k == 0 {
            0.0
        } else {
            self.posterior_std(k).max(EVAL_STD_FLOOR)
        }
    }

    /// The mean of the reverse step k from the network's ε prediction (DPPO's `p_mean_var`, DDPM): x̂0 clamped
    /// to ±`x0_clip` (DPPO's `denoised_clip_value`, 1), then the posterior mean. `x` and `eps` alike, any shape.
    pub fn ddpm_mean(&self, k: usize, x: &Tensor, eps: &Tensor, x0_clip: Option<f64>) -> Result<Tensor> {
        let (cx, ce) = self.x0_coefs(k);
        let mut x0 = ((x * cx)? - (eps * ce)?)?;
        if let Some(c) = x0_clip {
            x0 = x0.clamp(-c, c)?;
        }
        let p = self.posterior(k);
        Ok(((x0 * p.mu_x0)? + (x * p.mu_xk)?)?)
    }

    /// DPPO's DDIM grid for `ddim_steps` (its "uniform" discretisation): k_i = i·⌊T / ddim_steps⌋, returned in
    /// sampling order (noisiest first).
    pub fn ddim_grid(&self, ddim_steps: usize) -> Result<Vec<usize>> {
        if ddim_steps == 0 || ddim_steps > self.steps() {
            return Err(Error::Input(format!("ddim_steps = {ddim_steps} must be in 1..={} (the denoising steps)", self.steps())));
        }
        let ratio = self.steps() / ddim_steps;
        Ok((0..ddim_steps).rev().map(|i| i * ratio).collect())
    }

    /// One deterministic DDIM step (η = 0) at grid position `i` of `grid` (sampling order): x̂0 from ε, clamped,
    /// ε re-derived from the clamped x̂0 (as DPPO does), then x_prev = √ᾱ_prev·x̂0 + √(1 − ᾱ_prev)·ε, with
    /// ᾱ_prev the next grid point's (1 after the last).
    pub fn ddim_step(&self, grid: &[usize], i: usize, x: &Tensor, eps: &Tensor, x0_clip: Option<f64>) -> Result<Tensor> {
        let a = self.alpha_bar[grid[i]];
        let a_prev = grid.get(i + 1).map_or(1.0, |&k| self.alpha_bar[k]);
        let mut x0 = ((x - (eps * (1.0 - a).sqrt())?)? / a.sqrt())?;
        let mut eps = eps.clone();
        if let Some(c) = x0_clip {
            x0 = x0.clamp(-c, c)?;
            eps = ((x - (&x0 * a.sqrt())?)? / (1.0 - a).sqrt())?;
        }
        Ok(((x0 * a_prev.sqrt())? + (eps * (1.0 - a_prev).sqrt())?)?)
    }

    /// RoboFFT-D's clipped log-SNR at cumulative alpha ᾱ: σ̃² = max(1 − ᾱ, σ²_min), λ̃ = log(max(1 − σ̃², σ²_min)/σ̃²).
    pub fn clipped_log_snr(alpha_bar: f64, sigma2_min: f64) -> f64 {
        let s2 = (1.0 - alpha_bar).max(sigma2_min);
        ((1.0 - s2).max(sigma2_min) / s2).ln()
    }

    /// RoboFFT-D's weights Δλ̃_j = λ̃_{j−1} − λ̃_j for the denoising indices `grid` of the finetuning grid, given
    /// from the cleanest (ascending k); the index before the cleanest is the clean action (ᾱ = 1), so its
    /// weight is the drop from the clamp's ceiling. Returned in the order of `grid`.
    pub fn delta_log_snr_weights(&self, grid: &[usize], sigma2_min: f64) -> Result<Vec<f64>> {
        if !(sigma2_min > 0.0 && sigma2_min < 0.5) {
            return Err(Error::Input(format!("sigma_min² = {sigma2_min} must be in (0, 0.5)")));
        }
        if grid.is_empty() || grid.windows(2).any(|w| w[0] >= w[1]) || grid.iter().any(|&k| k >= self.steps()) {
            return Err(Error::Input(format!("the finetuning grid {grid:?} must be increasing denoising indices below {}", self.steps())));
        }
        let mut prev = Self::clipped_log_snr(1.0, sigma2_min);
        Ok(grid
            .iter()
            .map(|&k| {
                let l = Self::clipped_log_snr(self.alpha_bar[k], sigma2_min);
                let w = prev - l;
                prev = l;
                w
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};
    use rand::SeedableRng;

    #[test]
    fn the_cosine_schedule_matches_its_formula_by_hand() {
        // T = 2, s = 0.008: f(u) = cos²((u + s)/(1 + s)·π/2) at u = 0, 1/2, 1.
        let f = |u: f64| ((u + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let (f0, f1, f2) = (f(0.0), f(0.5), f(1.0));
        // f(1) = cos²(π/2) = 0 up to rounding, so β_1 = 1 is clipped to 0.999.
        assert!(f2 < 1e-30, "{f2}");
        let s = DdpmSchedule::cosine(2).unwrap();
        assert!((s.betas[0] - (1.0 - f1 / f0)).abs() < 1e-15);
        assert_eq!(s.betas[1], 0.999);
        // f(0) = cos²(0.0124666) = 0.999845, f(1/2) = cos²(0.791626) = 0.493767: β_0 = 1 − 0.493767/0.999845 = 0.506156.
        assert!((s.betas[0] - 0.506_156).abs() < 1e-6, "{}", s.betas[0]);
        assert!((s.alpha_bar[1] - (1.0 - s.betas[0]) * 0.001).abs() < 1e-15);
        // T = 20 (DPPO's Robomimic setting): β increasing, the first tiny, ᾱ falling from ≈ 1 to ≈ 0.
        let s = DdpmSchedule::cosine(20).unwrap();
        assert!(s.betas.windows(2).all(|w| w[0] < w[1]), "{:?}", s.betas);
        // DPPO's own numbers for T = 20, computed from its formula in plain float64 Python (independently of this
        // file): β_0, β_17, ᾱ_9, ᾱ_19, the posterior std at k = 1 and 19.
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * b.abs();
        assert!(close(s.betas[0], 0.00799272) && close(s.betas[17], 0.551024) && s.betas[19] == 0.999, "{:?}", s.betas);
        assert!(close(s.alpha_bar[9], 0.493844) && close(s.alpha_bar[19], 6.05964e-6), "{:?}", s.alpha_bar);
        let close4 = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs(); // those two given to 4 digits
        assert!(close4(s.posterior_std(1), 0.07583) && close4(s.posterior_std(19), 0.9965) && s.posterior_std(0) < 1.1e-10);
        assert!(DdpmSchedule::cosine(0).is_err());
    }

    #[test]
    fn log_snr_weights_on_a_three_step_grid_by_hand() {
        // ᾱ = (0.9, 0.5, 0.02) on grid (0, 1, 2), σ²_min = 0.05:
        //   clean:  σ̃² = max(0, 0.05) = 0.05,    λ̃ = ln(0.95/0.05) = ln 19
        //   k = 0:  σ̃² = 0.1,                     λ̃ = ln(0.9/0.1)  = ln 9
        //   k = 1:  σ̃² = 0.5,                     λ̃ = ln(0.5/0.5)  = 0
        //   k = 2:  σ̃² = 0.98, 1 − σ̃² = 0.02 < σ²_min → 0.05: λ̃ = ln(0.05/0.98)
        // Δλ̃ = (ln 19 − ln 9, ln 9 − 0, 0 − ln(0.05/0.98)) = (0.747214, 2.197225, 2.975530).
        let s = DdpmSchedule { betas: vec![0.1, 1.0 - 0.5 / 0.9, 1.0 - 0.02 / 0.5], alpha_bar: vec![0.9, 0.5, 0.02] };
        let w = s.delta_log_snr_weights(&[0, 1, 2], 0.05).unwrap();
        let want = [(19f64 / 9.0).ln(), 9f64.ln(), -(0.05f64 / 0.98).ln()];
        for (a, b) in w.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{w:?} vs {want:?}");
        }
        assert!((w[0] - 0.747_214).abs() < 1e-6 && (w[1] - 2.197_225).abs() < 1e-6 && (w[2] - 2.975_530).abs() < 1e-6);
        // A sub-grid (DDIM-like): the previous index is the grid's, not k − 1.
        let w = s.delta_log_snr_weights(&[0, 2], 0.05).unwrap();
        assert!((w[1] - (9f64.ln() - (0.05f64 / 0.98).ln())).abs() < 1e-12);
        assert!(s.delta_log_snr_weights(&[1, 0], 0.05).is_err() && s.delta_log_snr_weights(&[3], 0.05).is_err());
        assert!(s.delta_log_snr_weights(&[0], 0.0).is_err());
    }

    /// A fixed ε "network" the f32 sampler and the f64 reference both evaluate.
    fn eps_f64(x: f64, k: usize, j: usize) -> f64 {
        (0.7 * x + 0.05 * k as f64 - 0.1 * j as f64).tanh()
    }

    /// The DDPM sampler (f32 tensors) against a scalar f64 reference of the same schedule and the same noises, 20
    /// steps, x̂0 clamped, the rollout's std floored at 0.1 at every step. Tolerance 2e-5: f32 rounding of x̂0's
    /// coefficients (√(1/ᾱ) reaches ~1e2 at the noisiest steps) before the ±1 clamp, over 20 steps.
    #[test]
    fn the_ddpm_sampler_matches_a_float64_reference() {
        let dev = Device::Cpu;
        let s = DdpmSchedule::cosine(20).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let n = 12;
        let noises: Vec<Tensor> = (0..=20).map(|_| crate::flow::gaussian(&mut rng, &[n], &dev).unwrap().clamp(-3.0, 3.0).unwrap()).collect();
        let eps_t = |x: &Tensor, k: usize| -> Tensor {
            let v: Vec<f32> = x.to_vec1::<f32>().unwrap().iter().enumerate().map(|(j, &x)| eps_f64(x as f64, k, j) as f32).collect();
            Tensor::from_vec(v, n, &dev).unwrap()
        };
        let mut x = noises[20].clone();
        let mut xr: Vec<f64> = noises[20].to_vec1::<f32>().unwrap().iter().map(|&v| v as f64).collect();
        for k in (0..20).rev() {
            let mean = s.ddpm_mean(k, &x, &eps_t(&x, k), Some(1.0)).unwrap();
            let std = s.rollout_std(k, 0.1);
            x = (mean + (&noises[k] * std).unwrap()).unwrap();
            let (cx, ce) = s.x0_coefs(k);
            let p = s.posterior(k);
            let z: Vec<f32> = noises[k].to_vec1().unwrap();
            xr = xr
                .iter()
                .enumerate()
                .map(|(j, &xv)| {
                    let x0 = (cx * xv - ce * eps_f64(xv, k, j)).clamp(-1.0, 1.0);
                    p.mu_x0 * x0 + p.mu_xk * xv + std * z[j] as f64
                })
                .collect();
        }
        let got: Vec<f32> = x.to_vec1().unwrap();
        let err = got.iter().zip(&xr).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
        assert!(err < 2e-5, "max |f32 − f64| = {err}");
        // Rollouts keep the floor at the last step too; evaluation adds no noise there.
        assert!(s.rollout_std(0, 0.1) == 0.1 && s.eval_std(0) == 0.0 && (s.eval_std(1) - 0.07583).abs() < 1e-5);
    }

    #[test]
    fn ddim_follows_dppos_grid_and_is_deterministic() {
        let dev = Device::Cpu;
        let s = DdpmSchedule::cosine(20).unwrap();
        assert_eq!(s.ddim_grid(5).unwrap(), vec![16, 12, 8, 4, 0]);
        assert!(s.ddim_grid(0).is_err() && s.ddim_grid(21).is_err());
        let grid = s.ddim_grid(5).unwrap();
        let x0 = Tensor::new(&[0.3f32, -0.6, 0.9], &dev).unwrap();
        // An ε that is exactly the forward noise of x0 recovers x0 through the whole chain (η = 0).
        let z = Tensor::new(&[0.5f32, -1.0, 0.2], &dev).unwrap();
        let (a, b) = s.forward_coefs(grid[0]);
        let mut x = ((&x0 * a).unwrap() + (&z * b).unwrap()).unwrap();
        for i in 0..grid.len() {
            let (a, _) = s.forward_coefs(grid[i]);
            let eps = ((&x - (&x0 * a).unwrap()).unwrap() / (1.0 - a * a).sqrt()).unwrap();
            x = s.ddim_step(&grid, i, &x, &eps, Some(1.0)).unwrap();
        }
        let err: f32 = (x - x0).unwrap().abs().unwrap().max(0).unwrap().to_scalar().unwrap();
        assert!(err < 1e-5, "{err}");
    }
}
