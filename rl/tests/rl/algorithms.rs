use super::common::*;
use robofft_rl::builtin::arena_config;
use robofft_rl::loaded_policy::LoadedPolicy;
use robofft_rl::trainer::Trainer;
use robofft_rl::RlConfig;

/// Every algorithm through the whole trainer (rollout, critic, GAE, update) on both variants: one small
/// iteration must give finite metrics, move the action expert and leave the VLM untouched.
#[test]
fn every_algorithm_updates_pi0_and_pi05_through_the_trainer() -> R<()> {
    for model_cfg in [Pi0Config::tiny(), Pi0Config::tiny_pi05()] {
        for preset in ["robofft", "pi_rl_flow_sde", "pi_rl_flow_noise", "fpo", "drwr"] {
            let mut rl = RlConfig::preset(preset).unwrap();
            (rl.rollout.num_envs, rl.rollout.episodes_per_env, rl.rollout.denoise_steps) = (4, 1, 3);
            (rl.ppo.update_epochs, rl.ppo.minibatch_size, rl.ppo.micro_batch_size) = (1, 16, 8);
            rl.surrogate.n_mc = rl.surrogate.n_mc.min(2);
            (rl.optim.actor_lr, rl.optim.value_lr) = (1e-3, 1e-3);
            rl.critic.hidden = vec![16];
            rl.validate()?;
            let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
            let before = start.params.snapshot()?.into_tensors();
            let mut env = Arena::new(arena_config(&model_cfg), rl.rollout.num_envs);
            let mut trainer = Trainer::new(rl, &model_cfg, start.params.clone(), &dev())?;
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
