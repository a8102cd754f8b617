//! Imports and helpers shared by the topic modules (glob-imported by each).
#![allow(dead_code)]

pub use candle_core::{DType, Device, Tensor, Var};
pub use rand::SeedableRng;
pub use robofft_env::arena::{Arena, ArenaConfig, ArenaEpisode, Demonstrator};
pub use robofft_env::VecEnv;
pub use robofft_model::flow::gaussian;
pub use robofft_model::init::random_weights;
pub use robofft_model::weights::is_action_expert_param;
pub use robofft_model::{Observation, Params, Pi0, Pi0Config};
pub use robofft_rl::config::{KlEstimator, TimeSampling};
pub use robofft_rl::critic::value_loss;
pub use robofft_rl::flow_policy::{Conditioning, FlowPolicy};
pub use robofft_rl::gae::{chunk_advantage, ChunkStep};
pub use robofft_rl::optim::{scheduled_lr, AdamW, AdamWConfig, GradAccumulator};
pub use robofft_rl::pi_rl::*;
pub use robofft_rl::ppo::{clipped_objective, is_clipped, ClipConfig};
pub use robofft_rl::rollout::executed_mask;
pub use robofft_rl::surrogate::*;

pub type R<T> = std::result::Result<T, Box<dyn std::error::Error>>;

pub fn dev() -> Device {
    Device::Cpu
}

pub fn obs(cfg: &Pi0Config, b: usize, seed: u64) -> R<Observation> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let s = cfg.vision.image_size;
    Ok(Observation {
        images: gaussian(&mut rng, &[b, cfg.num_cameras, 3, s, s], &dev())?.tanh()?,
        image_masks: vec![vec![true, false, false]; b],
        tokens: Tensor::from_vec((0..b * cfg.max_token_len).map(|i| (i * 7 % 1000) as u32).collect::<Vec<_>>(), (b, cfg.max_token_len), &dev())?,
        token_masks: vec![(0..cfg.max_token_len).map(|i| i < 6).collect(); b],
        state: gaussian(&mut rng, &[b, cfg.state_dim], &dev())?,
    })
}

pub fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// Backprop against central differences for three elements (first, middle, last) of every var: |fd − g| <
/// `rel`·max(|fd|, |g|, `floor`) with step `eps`. Returns how many elements were checked.
pub fn check_gradients(vars: &[(String, Var)], params: &Params, loss: &dyn Fn(&Params) -> R<Tensor>, eps: f32, rel: f64, floor: f64) -> R<usize> {
    let grads = loss(params)?.backward()?;
    let mut checked = 0;
    for (name, v) in vars {
        let g = grads.get(v).ok_or_else(|| format!("no gradient for {name}"))?.flatten_all()?.to_vec1::<f32>()?;
        let n = g.len();
        for &i in &[0, n / 2, n - 1] {
            let orig = v.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let at = |d: f32| -> R<f64> {
                let mut x = orig.clone();
                x[i] += d;
                v.set(&Tensor::from_vec(x, v.dims(), &dev())?)?;
                Ok(loss(params)?.to_scalar::<f32>()? as f64)
            };
            let fd = (at(eps)? - at(-eps)?) / (2.0 * eps as f64);
            v.set(&Tensor::from_vec(orig, v.dims(), &dev())?)?;
            let tol = rel * fd.abs().max(g[i].abs() as f64).max(floor);
            assert!((fd - g[i] as f64).abs() < tol, "{name}[{i}]: backprop {} vs finite differences {fd}", g[i]);
            checked += 1;
        }
    }
    Ok(checked)
}
