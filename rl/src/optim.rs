//! AdamW with f32 master weights, gradient accumulation over micro-batches, global-norm clipping and a
//! warmup + cosine learning-rate schedule (candle has AdamW but no clipping, accumulation or schedules).

use candle_core::{backprop::GradStore, Result, Tensor, Var};

#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        // RLinf's embodied PPO: β = (0.9, 0.95), ε = 1e-8, weight decay 0.01.
        Self { lr: 5e-6, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.01 }
    }
}

pub struct AdamW {
    pub vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: usize,
    pub cfg: AdamWConfig,
}

impl AdamW {
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        let m = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<Result<_>>()?;
        let v = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<Result<_>>()?;
        Ok(Self { vars, m, v, step: 0, cfg })
    }

    /// First and second moments, in `vars` order.
    pub fn moments(&self) -> (&[Tensor], &[Tensor]) {
        (&self.m, &self.v)
    }

    /// Replaces moment `which` (0 = m, 1 = v) of var `i` (restoring a saved state).
    pub fn set_moment(&mut self, which: usize, i: usize, x: Tensor) {
        if which == 0 {
            self.m[i] = x;
        } else {
            self.v[i] = x;
        }
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// One update from accumulated gradients (one per var, `None` = no gradient this step).
    pub fn apply(&mut self, grads: &[Option<Tensor>]) -> Result<()> {
        self.step += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        for (i, ((_, var), g)) in self.vars.iter().zip(grads).enumerate() {
            let Some(g) = g else { continue };
            let m = ((&self.m[i] * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            let v = ((&self.v[i] * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let update = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + c.eps)?)?;
            let theta = var.as_tensor();
            let next = ((theta * (1.0 - c.lr * c.weight_decay))? - (update * c.lr)?)?;
            var.set(&next)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }
}

/// Sums gradients of several backward passes (micro-batches) per var.
pub struct GradAccumulator {
    pub grads: Vec<Option<Tensor>>,
}

impl GradAccumulator {
    pub fn new(n: usize) -> Self {
        Self { grads: vec![None; n] }
    }
    pub fn add(&mut self, vars: &[(String, Var)], store: &GradStore) -> Result<()> {
        for (slot, (_, var)) in self.grads.iter_mut().zip(vars) {
            if let Some(g) = store.get(var.as_tensor()) {
                *slot = Some(match slot.take() {
                    Some(acc) => (acc + g)?,
                    None => g.detach(),
                });
            }
        }
        Ok(())
    }
    /// Global L2 norm; scales all gradients down to `max_norm` when above it. Returns the norm before.
    pub fn clip_global_norm(&mut self, max_norm: f64) -> Result<f64> {
        // Summed on the device (in f64, in tensor order: the same figure as summing on the host), one copy to
        // the host: not one synchronisation per trainable tensor.
        let mut sq: Option<Tensor> = None;
        for g in self.grads.iter().flatten() {
            let s = g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?;
            sq = Some(match sq {
                Some(acc) => (acc + s)?,
                None => s,
            });
        }
        let norm = match sq {
            Some(s) => robofft_model::host::scalar(&s)?.sqrt(),
            None => 0.0,
        };
        if max_norm > 0.0 && norm > max_norm {
            let s = max_norm / (norm + 1e-6);
            for g in self.grads.iter_mut().flatten() {
                *g = (&*g * s)?;
            }
        }
        Ok(norm)
    }
}

/// Whether [`scheduled_lr`] depends on `total` (a cosine decay after the warmup), so that a run lengthened part-way
/// would have taken its earlier steps at other rates.
pub fn decays_over_total(warmup: usize, total: usize, min_ratio: f64) -> bool {
    min_ratio < 1.0 && total > warmup
}

/// DPPO's and ReinFlow's `CosineAnnealingWarmupRestarts` (cycle_mult 1, γ 1), stepped once per iteration: within
/// each cycle of `cycle` steps the rate rises linearly from min_ratio·base to base over the first `warmup`, then
/// falls by a half cosine towards min_ratio·base at the cycle's end, and the next cycle starts again at the bottom.
/// Needs `warmup < cycle` (checked with the config).
pub fn cyclic_lr(base: f64, step: usize, warmup: usize, cycle: usize, min_ratio: f64) -> f64 {
    let (lo, s) = (base * min_ratio, step % cycle.max(1));
    if s < warmup {
        return lo + (base - lo) * s as f64 / warmup as f64;
    }
    lo + (base - lo) * 0.5 * (1.0 + (std::f64::consts::PI * (s - warmup) as f64 / (cycle - warmup).max(1) as f64).cos())
}

/// Linear warmup over `warmup` steps, then constant (`min_ratio` = 1) or cosine decay to `min_ratio`·lr at `total`.
pub fn scheduled_lr(base: f64, step: usize, warmup: usize, total: usize, min_ratio: f64) -> f64 {
    if warmup > 0 && step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    if !decays_over_total(warmup, total, min_ratio) {
        return base;
    }
    let p = ((step - warmup) as f64 / (total - warmup) as f64).min(1.0);
    base * (min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
}
