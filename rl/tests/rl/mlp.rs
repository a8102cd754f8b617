//! The second policy family: the state-input MLP flow policy behind the same interface as π0.

use super::algorithms::small;
use super::common::*;
use robofft_policy::loaded_policy::LoadedPolicy;
use robofft_rl::builtin::arena_config;
use robofft_rl::policies::mlp::{MlpFlowConfig, MlpFlowPolicy};
use robofft_rl::pretrain::{collect_demos, pretrain, PretrainConfig};
use robofft_rl::trainer::Trainer;

/// An MLP policy for the observations and actions of π0's `tiny` bundle (the arena at its resolution).
fn mlp_for(tiny: &Pi0Config) -> MlpFlowConfig {
    MlpFlowConfig {
        state_dim: tiny.state_dim,
        action_horizon: tiny.action_horizon,
        action_dim: tiny.action_dim,
        width: 24,
        depth: 1,
        time_features: 8,
        cameras: (tiny.num_cameras, tiny.vision.image_size),
    }
}

/// d(Σ w ⊙ flow-matching error)/dθ by backprop against central differences, for elements of every block
/// (state embedding, input layer with the time features, hidden layer, velocity read-out; weights and biases).
#[test]
fn mlp_flow_policy_gradient_matches_finite_differences() -> R<()> {
    let tiny = Pi0Config::tiny();
    let cfg = mlp_for(&tiny);
    let mut params = cfg.random_params(5, &dev())?;
    let vars = params.make_trainable(|_| true)?;
    let o = obs(&tiny, 3, 4)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(6);
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let actions = gaussian(&mut rng, &[3, h, a], &dev())?;
    let noise = gaussian(&mut rng, &[6, h, a], &dev())?;
    let t = [0.1f32, 0.35, 0.5, 0.62, 0.8, 0.95];
    let w = gaussian(&mut rng, &[h, a], &dev())?;
    let loss = |p: &Params| -> R<Tensor> {
        let m = MlpFlowPolicy::new(&cfg, p, &dev())?;
        let c = m.condition(&o)?;
        Ok(m.flow_matching_error(&c, &o.state, &actions, &t, &noise)?.broadcast_mul(&w)?.sum_all()?)
    };
    let grads = loss(&params)?.backward()?;
    let mut checked = 0;
    for (name, v) in &vars {
        let g = grads.get(v).ok_or_else(|| format!("no gradient for {name}"))?.flatten_all()?.to_vec1::<f32>()?;
        let n = g.len();
        for &i in &[0, n / 2, n - 1] {
            let eps = 1e-2f32;
            let orig = v.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let at = |d: f32| -> R<f64> {
                let mut x = orig.clone();
                x[i] += d;
                v.set(&Tensor::from_vec(x, v.dims(), &dev())?)?;
                Ok(loss(&params)?.to_scalar::<f32>()? as f64)
            };
            let fd = (at(eps)? - at(-eps)?) / (2.0 * eps as f64);
            v.set(&Tensor::from_vec(orig, v.dims(), &dev())?)?;
            let tol = 2e-2 * fd.abs().max(g[i].abs() as f64).max(1e-1);
            assert!((fd - g[i] as f64).abs() < tol, "{name}[{i}]: backprop {} vs finite differences {fd}", g[i]);
            checked += 1;
        }
    }
    assert_eq!(checked, 3 * 8, "every block's weight and bias checked");
    Ok(())
}

/// BC on the arena's demonstrations, then one iteration of every objective through the unchanged trainer,
/// the arena's state as the observation: finite metrics and moved weights.
#[test]
fn every_objective_trains_the_mlp_flow_policy_on_the_arena_state() -> R<()> {
    let tiny = Pi0Config::tiny();
    let cfg = mlp_for(&tiny);
    // The bundle's I/O (state normalisation and padding, action conventions) is the tiny π0's; the MLP reads
    // only the state of each observation.
    let io = LoadedPolicy::random(tiny.clone(), 3, None, &dev())?.io;
    let demos = collect_demos(&arena_config(&tiny), &Demonstrator::default(), 4, 0, cfg.action_horizon, 0);
    let pcfg = PretrainConfig { steps: 20, batch_size: 8, lr: 3e-3, warmup: 2, seed: 0 };
    let (params, curve) = pretrain(&cfg, cfg.random_params(3, &dev())?, &io, &demos, 2, &pcfg, &dev(), &|_, _| {})?;
    assert!(curve.iter().all(|l| l.is_finite()) && curve.len() == 20, "BC curve {curve:?}");
    for preset in ["robofft", "pi_rl_flow_sde", "pi_rl_flow_noise", "fpo", "drwr"] {
        let rl = small(preset);
        let before = params.snapshot()?.into_tensors();
        let mut env = Arena::new(arena_config(&tiny), rl.rollout.num_envs);
        let mut trainer = Trainer::new(rl.checked()?, &cfg, params.clone(), &dev())?;
        let m = trainer.iterate(&io, &mut env)?;
        assert!(m.values().all(|v| v.is_finite()), "{preset}: non-finite metrics {m:?}");
        let after = trainer.params.snapshot()?.into_tensors();
        let moved = before.iter().any(|(k, t)| (t - &after[k]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        assert!(moved, "{preset}: the MLP's weights did not move");
    }
    // LoRA adapts π0's Gemma linears; the MLP has none, and says so instead of training nothing.
    let mut rl = small("robofft");
    rl.train_scope = robofft_rl::config::TrainScope::Lora;
    let err = Trainer::new(rl.checked()?, &cfg, params.clone(), &dev()).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(err.contains("MLP flow policy"), "{err}");
    Ok(())
}
