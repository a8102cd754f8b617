//! The second policy family: the state-input MLP flow policy behind the same interface as π0.

use super::algorithms::small;
use super::common::*;
use robofft_env::arena::{ArenaObservation, COLOURS, STATE_DIM};
use robofft_env::arena_run::arena_for_model;
use robofft_rl::builtin::{mlp_for_state_arena, pretrain_state_policy};
use robofft_rl::policies::mlp::{MlpFlowConfig, MlpFlowPolicy};
use robofft_rl::pretrain::PretrainConfig;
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
    let checked = check_gradients(&vars, &params, &loss, 1e-2, 2e-2, 1e-1)?;
    assert_eq!(checked, 3 * 8, "every block's weight and bias checked");
    Ok(())
}

/// The state-only arena plays the image arena's episodes (same draws for the same id) and observes them as
/// numbers: the agent as the image arena's state, each target's position and colour, the named colour.
#[test]
fn the_state_only_arena_observes_the_image_arenas_episodes() -> R<()> {
    let image = ArenaConfig::default();
    let state = arena_for_model(0, 0);
    assert_eq!((image.observation, state.observation), (ArenaObservation::Image, ArenaObservation::State));
    let (mut a, mut b) = (Arena::new(image, 2), Arena::new(state, 2));
    for id in [0u64, 7, 1 << 50] {
        let (oa, ob) = (a.reset(0, id)?, b.reset(0, id)?);
        let ep = ArenaEpisode::sample(id);
        assert!(ob.images.is_empty() && ob.image_masks.is_empty() && !oa.images.is_empty());
        assert_eq!((ob.state.len(), &ob.state[..2], &ob.prompt), (STATE_DIM, oa.state.as_slice(), &oa.prompt));
        for (k, &(colour, pos)) in ep.targets.iter().enumerate() {
            let at = &ob.state[2 + 6 * k..2 + 6 * (k + 1)];
            assert_eq!(&at[..2], pos.as_slice());
            assert_eq!(at[2..].iter().position(|&x| x == 1.0), Some(colour));
        }
        let named = ob.state[STATE_DIM - 3..].iter().position(|&x| x == 1.0).unwrap();
        assert_eq!(named, ep.goal);
        assert!(oa.prompt.contains(COLOURS[ep.targets[named].0].0), "{} names target {named}", oa.prompt);
        // The same actions give the same outcomes and agent positions.
        let (sa, sb) = (a.step(&[0], &[vec![0.1, -0.05]])?, b.step(&[0], &[vec![0.1, -0.05]])?);
        assert_eq!((sa[0].1.success, sa[0].1.truncated, sa[0].0.state.as_slice()), (sb[0].1.success, sb[0].1.truncated, &sb[0].0.state[..2]));
    }
    Ok(())
}

/// BC on the state-only arena's demonstrations, then one iteration of every objective through the unchanged
/// trainer with the state-only I/O: finite metrics and moved weights. The state-only I/O refuses an image
/// observation with a message that names the state-only variant.
#[test]
fn every_objective_trains_the_mlp_flow_policy_on_the_state_only_arena() -> R<()> {
    let cfg = MlpFlowConfig { width: 24, depth: 1, time_features: 8, ..mlp_for_state_arena() };
    let pcfg = PretrainConfig { steps: 20, batch_size: 8, lr: 3e-3, warmup: 2, seed: 0 };
    let (policy, curve) = pretrain_state_policy(&cfg, &Demonstrator::default(), 4, &pcfg, &dev(), &|_, _| {})?;
    assert!(curve.iter().all(|l| l.is_finite()) && curve.len() == 20, "BC curve {curve:?}");
    let (params, io) = (policy.params, policy.io);
    let o = io.observation(&[&Arena::new(arena_for_model(0, 0), 1).observe(0)], &dev())?;
    assert_eq!((o.state.dims(), o.images.dims(), o.tokens.dims()), (&[1, STATE_DIM][..], &[1, 0, 3, 0, 0][..], &[1, 0][..]));
    let image_obs = Arena::new(ArenaConfig::default(), 1).observe(0);
    let err = io.observation(&[&image_obs], &dev()).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(err.contains("env.observation = \"state\""), "{err}");
    for preset in ["robofft", "pi_rl_flow_sde", "pi_rl_flow_noise", "fpo", "drwr"] {
        let rl = small(preset);
        let before = params.snapshot()?.into_tensors();
        let mut env = Arena::new(arena_for_model(0, 0), rl.rollout.num_envs);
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
