//! Reward-weighted flow matching: the flow-matching loss of each rollout chunk weighted by exp(Â/τ)
//! (normalised to mean 1 over the micro-batch, exponent capped for stability); no ratio, no clip.

use crate::algorithm::{MicroBatch, Models, PolicyLoss, PolicyObjective, UpdateState};
use crate::algorithms::surrogate_ppo::{draws, loss_weights};
use crate::config::RlConfig;
use crate::flow_policy::Conditioning;
use crate::metrics as key;
use crate::ppo::RatioStats;
use crate::surrogate::surrogate_loss;
use anyhow::Result;
use candle_core::Tensor;
use rand::rngs::StdRng;

pub struct Drwr;

impl PolicyObjective for Drwr {
    fn check(&self, cfg: &RlConfig) -> Vec<String> {
        let mut bad = Vec::new();
        if cfg.surrogate.n_mc == 0 {
            bad.push(format!("rl.surrogate.n_mc = {} is out of range (≥ 1)", cfg.surrogate.n_mc));
        }
        if cfg.drwr.temperature.is_nan() || cfg.drwr.temperature <= 0.0 {
            bad.push(format!("rl.drwr.temperature = {} is out of range (> 0)", cfg.drwr.temperature));
        }
        if matches!(cfg.rollout.sampler, crate::config::RolloutSampler::FlowNoise) {
            bad.push("rl.rollout.sampler = \"flow_noise\" goes with the flow_noise algorithm only".into());
        }
        bad
    }

    fn policy_loss(
        &self,
        cfg: &RlConfig,
        models: &Models,
        theta_cache: &Conditioning,
        mb: &MicroBatch,
        _state: &mut UpdateState,
        rng: &mut StdRng,
    ) -> Result<PolicyLoss> {
        let draws = draws(cfg, mb, None, 0, rng)?;
        let w = loss_weights(cfg, mb)?;
        let l_theta = surrogate_loss(models.theta, theta_cache, &mb.obs.state, &mb.actions, &draws, &w)?;
        let b = mb.len();
        let weights: Vec<f32> =
            robofft_model::host::to_vec1::<f32>(&mb.advantages)?.iter().map(|&a| (a as f64 / cfg.drwr.temperature).min(3.0).exp() as f32).collect();
        let mean = weights.iter().sum::<f32>() / b as f32;
        let wt = Tensor::from_vec(weights.iter().map(|x| x / mean).collect::<Vec<f32>>(), b, mb.actions.device())?;
        let extra = vec![(key::FM_LOSS.to_string(), robofft_model::host::scalar(&l_theta.mean_all()?)?)];
        let stats = RatioStats { ratio_mean: 1.0, ratio_min: 1.0, ratio_max: 1.0, ..Default::default() };
        Ok(PolicyLoss { loss: (l_theta * wt)?.mean_all()?, stats, extra })
    }
}
