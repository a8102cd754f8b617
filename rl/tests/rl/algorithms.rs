use super::common::*;
use robofft_policy::loaded_policy::LoadedPolicy;
use robofft_rl::builtin::arena_config;
use robofft_rl::trainer::Trainer;
use robofft_rl::RlConfig;

/// `preset` at the size of these tests: 4 envs × 1 episode, 3 denoising steps, one epoch of 16-sample
/// minibatches in micro-batches of 8, N_mc ≤ 2, a 16-wide critic, learning rates 1e-3.
pub fn small(preset: &str) -> RlConfig {
    let mut rl = RlConfig::preset(preset).unwrap();
    (rl.rollout.num_envs, rl.rollout.episodes_per_env, rl.rollout.denoise_steps) = (4, 1, 3);
    (rl.ppo.update_epochs, rl.ppo.minibatch_size, rl.ppo.micro_batch_size) = (1, 16, 8);
    rl.surrogate.n_mc = rl.surrogate.n_mc.min(2);
    (rl.optim.actor_lr, rl.optim.value_lr) = (1e-3, 1e-3);
    rl.critic.hidden = vec![16];
    rl
}

/// Every algorithm through the whole trainer (rollout, critic, GAE, update) on both variants: one small
/// iteration must give finite metrics, move the action expert and leave the VLM untouched.
#[test]
fn every_algorithm_updates_pi0_and_pi05_through_the_trainer() -> R<()> {
    for model_cfg in [Pi0Config::tiny(), Pi0Config::tiny_pi05()] {
        for preset in ["robofft", "pi_rl_flow_sde", "pi_rl_flow_noise", "fpo", "drwr"] {
            let rl = small(preset);
            let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
            let before = start.params.snapshot()?.into_tensors();
            let mut env = Arena::new(arena_config(&model_cfg), rl.rollout.num_envs);
            let mut trainer = Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?;
            let m = trainer.iterate(&start.io, &mut env)?;
            let what = format!("{preset} on {}", model_cfg.variant_name());
            assert!(m.values().all(|v| v.is_finite()), "{what}: non-finite metrics {m:?}");
            let after = trainer.params.snapshot()?.into_tensors();
            let moved = |pred: &dyn Fn(&str) -> bool| {
                before
                    .iter()
                    .filter(|(k, _)| pred(k))
                    .any(|(k, t)| (t - &after[k]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)
            };
            assert!(moved(&|k| is_action_expert_param(k)), "{what}: the action expert did not move");
            assert!(!moved(&|k| !is_action_expert_param(k)), "{what}: the frozen VLM moved");
            if model_cfg.pi05 {
                assert!(moved(&|k| k.contains("layernorm.dense") || k.starts_with("time_mlp")), "{what}: adaRMSNorm / time MLP did not move");
            }
        }
    }
    Ok(())
}

/// The learned-noise trainer applies `rl.pi_rl.max_std_decay`: each iteration's rollout and update run the noise
/// net at that iteration's range (recorded as `train/actor/noise_std_max`), and the head keeps the last one.
#[test]
fn the_trainer_runs_each_iteration_at_its_scheduled_noise_range() -> R<()> {
    use robofft_rl::config::MaxStdDecay;
    let model_cfg = Pi0Config::tiny();
    let mut rl = small("pi_rl_flow_noise");
    rl.iterations = 4;
    rl.pi_rl.max_std_decay = Some(MaxStdDecay { hold_ratio: 0.0, decay_ratio: 0.5 });
    let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
    let mut env = Arena::new(arena_config(&model_cfg), rl.rollout.num_envs);
    let mut trainer = Trainer::new(rl.clone().checked()?, &model_cfg, start.params.clone(), &dev())?;
    let mut seen = Vec::new();
    for i in 0..rl.iterations {
        let m = trainer.iterate(&start.io, &mut env)?;
        let want = rl.pi_rl.noise_std_range_at(i, rl.iterations)[1];
        seen.push(m[robofft_rl::metrics::NOISE_STD_MAX]);
        assert_eq!(m[robofft_rl::metrics::NOISE_STD_MAX], want, "iteration index {i}");
    }
    // No hold, an anneal of 4 towards 0.08·0.5 + 0.16·0.5 = 0.12: 0.16 for indices 0 and 1 (the bound is set after
    // an update), then the cosine at 1/4 and half-way, 0.14.
    assert!(seen[0] == 0.16 && seen[1] == 0.16 && seen[2] < 0.16 && seen[2] > 0.14 && (seen[3] - 0.14).abs() < 1e-12, "{seen:?}");
    let head = trainer.noise_head.as_ref().unwrap();
    assert!((head.log_var_max - (seen[3] * seen[3]).ln()).abs() < 1e-12 && (head.log_var_min - (0.08f64 * 0.08).ln()).abs() < 1e-12);
    Ok(())
}

/// LoRA scope through the whole trainer, for a likelihood-ratio algorithm (Flow-SDE: θ_old/θ_ref's own prefix
/// passes) and RoboFFT, with adapters on the prefix only and on both stacks: every base weight stays as it
/// was (θ_ref shares it, no copy trains), the adapters and the small projections move.
#[test]
fn lora_scope_trains_adapters_and_projections_only() -> R<()> {
    use robofft_rl::config::TrainScope;
    let model_cfg = Pi0Config::tiny();
    for (preset, experts) in [("pi_rl_flow_sde", vec!["prefix"]), ("robofft", vec!["prefix", "action"])] {
        let mut rl = small(preset);
        (rl.train_scope, rl.ppo.update_epochs) = (TrainScope::Lora, 2);
        (rl.lora.rank, rl.lora.alpha) = (4, 8.0);
        rl.lora.experts = experts.iter().map(|s| s.to_string()).collect();
        let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
        let before = start.params.snapshot()?.into_tensors();
        let mut env = Arena::new(arena_config(&model_cfg), rl.rollout.num_envs);
        let mut trainer = Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?;
        let n_adapters = trainer.actor_vars.iter().filter(|(n, _)| n.contains(".lora_")).count();
        assert_eq!(n_adapters, 2 * 7 * 2 * experts.len(), "{preset}: two halves × seven linears × two layers per stack");
        let m = trainer.iterate(&start.io, &mut env)?;
        assert!(m.values().all(|v| v.is_finite()), "{preset}: non-finite metrics {m:?}");
        let after = trainer.params.snapshot()?.into_tensors();
        for (k, t) in &before {
            let d = (t - &after[k])?.abs()?.max_all()?.to_scalar::<f32>()?;
            let trains = !k.starts_with("paligemma_with_expert.");
            assert!(trains || d == 0.0, "{preset}: base weight {k} moved by {d}");
        }
        let b_moved = trainer
            .actor_vars
            .iter()
            .filter(|(n, _)| n.ends_with(".lora_B"))
            .any(|(_, v)| v.as_tensor().abs().and_then(|t| t.max_all()).and_then(|t| t.to_scalar::<f32>()).is_ok_and(|x| x > 0.0));
        assert!(b_moved, "{preset}: no adapter left zero");
        assert!(trainer.actor_vars.iter().any(|(n, _)| n == "action_out_proj.weight"), "{preset}: the projections train");
    }
    Ok(())
}

/// Device → host copies (`robofft_model::host`, each a synchronisation on a GPU), counted here on the CPU: one
/// policy call (and turning its chunks into env actions) makes the same fixed few whatever the batch and the
/// number of denoising steps, for each rollout sampler; an update makes a fixed few per micro-batch, the same
/// for expert and full scope (the gradient norm is summed on the device, not copied per tensor).
#[test]
fn host_copies_are_a_fixed_few_per_policy_call_and_per_micro_batch() -> R<()> {
    use robofft_model::host::copies;
    use robofft_rl::config::TrainScope;
    use robofft_rl::rollout::decide;
    let cfg = Pi0Config::tiny();
    let start = LoadedPolicy::random(cfg.clone(), 3, None, &dev())?;
    let small = |preset: &str| -> RlConfig {
        let mut rl = small(preset);
        rl.ppo.minibatch_size = 8;
        rl
    };
    // ODE (fpo), Flow-SDE (robofft's VLA preset) and Flow-Noise rollouts: values, actions, and the chain's
    // log-prob and steps where the sampler has them.
    for (preset, at_most) in [("fpo", 2), ("robofft", 4), ("pi_rl_flow_noise", 4)] {
        let rl = small(preset);
        let trainer = Trainer::new(rl.clone().checked()?, &cfg, start.params.clone(), &dev())?;
        let mut counts = Vec::new();
        for (n_envs, steps) in [(2, 2), (6, 7)] {
            let mut env = Arena::new(arena_config(&cfg), n_envs);
            let obs: Vec<_> = (0..n_envs).map(|i| env.reset(i, i as u64)).collect::<anyhow::Result<_>>()?;
            let refs: Vec<_> = obs.iter().collect();
            let states: Vec<&[f32]> = obs.iter().map(|o| o.state.as_slice()).collect();
            let mut rc = rl.rollout.clone();
            rc.denoise_steps = steps;
            let policy = trainer.policy(&start.io);
            let mut rng = rand::rngs::StdRng::seed_from_u64(0);
            let before = copies();
            let d = decide(&policy, &rc, &refs, 2, policy.keep_prefix, &mut rng)?;
            policy.io.env_actions(&d.chunks, &states, rc.replan_steps, 2)?;
            counts.push(copies() - before);
        }
        println!("{preset}: {counts:?} device → host copies per policy call for (2 envs, 2 steps) and (6 envs, 7 steps)");
        assert_eq!(counts[0], counts[1], "{preset}: copies per policy call depend on the batch or the steps: {counts:?}");
        assert!(counts[0] <= at_most, "{preset}: {} copies per policy call (at most {at_most})", counts[0]);
    }
    // The update: the same rollout (same start, same seed) through expert and full scope, one and two epochs.
    let mut per_scope = Vec::new();
    for scope in [TrainScope::Expert, TrainScope::Full] {
        let mut by_epochs = Vec::new();
        for epochs in [1, 2] {
            let mut rl = small("robofft");
            (rl.train_scope, rl.ppo.update_epochs) = (scope, epochs);
            let mut trainer = Trainer::new(rl.checked()?, &cfg, start.params.clone(), &dev())?;
            let mut env = Arena::new(arena_config(&cfg), 4);
            let rollout = trainer.collect(&start.io, &mut env)?;
            let micro_batches = rollout.samples.len().div_ceil(8);
            let before = copies();
            trainer.update(rollout)?;
            by_epochs.push((copies() - before, micro_batches));
        }
        let ((c1, mb), (c2, _)) = (by_epochs[0], by_epochs[1]);
        let per_epoch = c2 - c1;
        println!("{scope:?}: update copies {c1} (1 epoch) / {c2} (2 epochs) for {mb} micro-batches per epoch");
        assert!(per_epoch as usize <= 10 * mb, "{scope:?}: {per_epoch} copies per epoch of {mb} micro-batches");
        per_scope.push(by_epochs);
    }
    assert_eq!(per_scope[0], per_scope[1], "expert and full scope copy differently: {per_scope:?}");
    Ok(())
}

/// `rl.surrogate.redraw = "per_iteration"` through the trainer: from the second epoch on every micro-batch
/// takes L_old and L_ref from the first epoch's passes on the same (t_i, ε_i) — with θ kept at θ_old (a
/// vanishing learning rate) every ratio of both epochs is then 1 to float rounding, which a kept loss put
/// on the wrong sample, or a draw that changed between epochs, would break; per-epoch redraws reuse nothing,
/// and independent draws for θ_old (the ablation) move the ratio off 1 even at θ = θ_old.
#[test]
fn per_iteration_draws_reuse_the_first_epochs_frozen_losses() -> R<()> {
    use robofft_rl::config::Redraw;
    let model_cfg = Pi0Config::tiny();
    let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
    let run = |redraw: Redraw, shared: bool| -> R<robofft_rl::trainer::Metrics> {
        let mut rl = small("robofft");
        rl.ppo.update_epochs = 2;
        rl.optim.actor_lr = 1e-30;
        (rl.surrogate.redraw, rl.surrogate.shared_draws) = (redraw, shared);
        let mut env = Arena::new(arena_config(&model_cfg), rl.rollout.num_envs);
        let mut trainer = Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?;
        Ok(trainer.iterate(&start.io, &mut env)?)
    };
    let fixed = run(Redraw::PerIteration, true)?;
    let reused = fixed["train/actor/frozen_reused"];
    assert!((reused - 0.5).abs() < 1e-9, "2 epochs: the second epoch's micro-batches (half) reuse, got {reused}");
    for k in ["train/actor/ratio_min", "train/actor/ratio_max"] {
        assert!((fixed[k] - 1.0).abs() < 1e-4, "θ = θ_old and kept losses: {k} = {}", fixed[k]);
    }
    let fresh = run(Redraw::PerEpoch, true)?;
    assert_eq!(fresh.get("train/actor/frozen_reused"), None, "per-epoch redraws keep nothing");
    assert!((fresh["train/actor/ratio_max"] - 1.0).abs() < 1e-4);
    let independent = run(Redraw::PerIteration, false)?;
    let spread = independent["train/actor/ratio_max"] - independent["train/actor/ratio_min"];
    assert!(spread > 1e-3, "independent draws for θ_old should move ρ off 1 at θ = θ_old: spread {spread}");
    Ok(())
}
