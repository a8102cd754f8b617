//! DPPO's running reward scale and critic warmup (`rl.critic.reward_scale_running`, `rl.critic.warmup_iters`):
//! the scale against values computed by hand, the warmup's untouched actor in the trainer, both carried exactly
//! through a saved training state, and the settings a critic-free run refuses.

use super::common::*;
use robofft_env::RunEnv;
use robofft_rl::builtin::{mlp_for_state_arena, pretrain_state_policy};
use robofft_rl::gae::RunningRewardScale;
use robofft_rl::pretrain::PretrainConfig;
use robofft_rl::trainer::Trainer;
use robofft_rl::RlConfig;

/// Two environments, one with an episode restart: the discounted sums (γ 0.99) are [0, 1 | 2, 2.98] and [3, 2.97];
/// their population moments (mean 1.99167, variance 1.23361) merged into the prior (mean 0, variance 1, count
/// 1e-4) as DPPO's code merges them — M2 = 1·1e-4 + 1.23361·6 + 1.99167²·1e-4·6/6.0001, over count − 1 = 5.0001 —
/// give mean 1.991633472775454, variance 1.5802443951787621, count 6.0001 (numpy, float64, by hand from those
/// formulas); each reward is divided by √(1.58024 + 1e-8) = 1.25708. Tolerance 1e-12 (f64 arithmetic in a
/// different order) on the moments, 1e-6 on the f32 rewards.
#[test]
fn the_running_reward_scale_is_dppos_by_hand() {
    let mut s = RunningRewardScale::default();
    let mut rewards = vec![vec![0.0f32, 1.0, 2.0, 1.0], vec![3.0, 0.0]];
    let first = vec![vec![true, false, true, false], vec![true, false]];
    s.scale(&mut rewards, &first);
    assert!((s.mean - 1.991633472775454).abs() < 1e-12 && (s.var - 1.5802443951787621).abs() < 1e-12 && (s.count - 6.0001).abs() < 1e-12, "{s:?}");
    let want = [[0.0, 0.7954957601993448, 1.5909915203986895, 0.7954957601993448].as_slice(), &[2.386487280598034, 0.0]];
    for (got, want) in rewards.iter().zip(want) {
        for (g, w) in got.iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-6, "{rewards:?}");
        }
    }
    // A second batch merges into the first's moments: one step of reward 50 → mean 8.84987357323467, variance
    // 330.83314886973403 (the same formulas), 50 / √330.83 = 2.74894.
    let mut more = vec![vec![50.0f32]];
    s.scale(&mut more, &[vec![true]]);
    assert!((s.mean - 8.84987357323467).abs() < 1e-9 && (s.var - 330.83314886973403).abs() < 1e-9, "{s:?}");
    assert!((more[0][0] as f64 - 2.748941482851378).abs() < 1e-5, "{more:?}");
    // Clipped at ±10: after a million unit-variance steps one reward of 1000 moves the variance to ≈ 2.
    let mut settled = RunningRewardScale { mean: 0.0, var: 1.0, count: 1e6 };
    let mut big = vec![vec![1000.0f32, -1000.0]];
    settled.scale(&mut big, &[vec![true, true]]);
    assert_eq!(big, vec![vec![10.0, -10.0]]);
}

/// The state-only arena's MLP flow policy after 5 behaviour-cloning steps: a policy the trainer can step.
fn briefly_cloned_state_policy() -> R<robofft_rl::builtin::StatePolicy> {
    Ok(pretrain_state_policy(
        &mlp_for_state_arena(),
        &Demonstrator::default(),
        8,
        &PretrainConfig { steps: 5, ..PretrainConfig::default() },
        &dev(),
        &|_, _| {},
    )?
    .0)
}

/// The trainer on the state-only arena with both settings on: the warmup iterations step the critic and leave
/// every actor tensor bit-equal (and report no ratio), the next iteration moves the actor; the reward scale's
/// moments are reported and advance; a trainer restored from the state saved after the warmup takes the same
/// third iteration bit for bit.
#[test]
fn critic_warmup_leaves_the_actor_and_a_resume_continues_the_reward_scale_exactly() -> R<()> {
    let policy = briefly_cloned_state_policy()?;
    let mut rl = RlConfig { iterations: 3, ..RlConfig::arena_robofft() };
    rl.rollout.num_envs = 4;
    (rl.critic.reward_scale_running, rl.critic.warmup_iters) = (true, 2);
    let arena = robofft_env::arena_run::arena_for_model(0, 0);
    let new_env = || robofft_env::arena_run::ArenaRun::new(arena.clone(), 4);
    let mut tr = Trainer::new(rl.clone().checked()?, &policy.cfg, policy.params.clone(), &dev())?;
    let snapshot =
        |vars: &[(String, Var)]| -> R<Vec<Vec<f32>>> { Ok(vars.iter().map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()) };
    let actor0 = snapshot(&tr.actor_vars)?;
    let mut env = new_env();
    let (mut stds, mut steps) = (vec![], 0.0);
    for it in 1..=2 {
        let critic_before = snapshot(&tr.value_head.mlp.vars)?;
        let m = tr.iterate(&policy.io, env.vec_env())?;
        assert_eq!(m["train/critic/warmup"], 1.0, "iteration {it}");
        assert!(!m.contains_key("train/actor/ratio") && !m.contains_key("train/actor/policy_loss"), "no policy term in a warmup: {m:?}");
        assert!(m["train/optimizer_steps"] >= 1.0);
        assert_eq!(snapshot(&tr.actor_vars)?, actor0, "the actor took no step in warmup iteration {it}");
        assert_ne!(snapshot(&tr.value_head.mlp.vars)?, critic_before, "the critic trains in warmup iteration {it}");
        assert!(m["train/critic/grad_norm"] > 0.0 && m["train/actor/grad_norm"] == 0.0, "only the critic has gradients: {m:?}");
        stds.push(m["train/critic/reward_scale_std"]);
        steps += m["env/chunk_samples"];
    }
    assert!(stds.iter().all(|s| s.is_finite() && *s > 0.0), "{stds:?}");
    assert!((tr.reward_scale.count - (1e-4 + steps)).abs() < 1e-9, "one moment per chunk step: {:?} after {steps}", tr.reward_scale);

    let root = robofft_policy::scratch::temp_dir("test-reward-scale")?;
    tr.save_training_state(&root.join("state"), 0)?;
    let mut back = Trainer::new(rl.clone().checked()?, &policy.cfg, policy.params.clone(), &dev())?;
    back.load_training_state(&root.join("state"), &dev())?;
    assert_eq!(back.reward_scale, tr.reward_scale, "the moments come back");
    let m = tr.iterate(&policy.io, env.vec_env())?;
    assert_eq!(m["train/critic/warmup"], 0.0);
    assert!(m.contains_key("train/actor/ratio"));
    assert_ne!(snapshot(&tr.actor_vars)?, actor0, "after the warmup the actor trains");
    // The restored trainer's third iteration, on an environment that has run the same two iterations' episodes.
    let mut env2 = new_env();
    let mut replay = Trainer::new(rl.clone().checked()?, &policy.cfg, policy.params.clone(), &dev())?;
    for _ in 0..2 {
        replay.collect(&policy.io, env2.vec_env())?;
    }
    back.iterate(&policy.io, env2.vec_env())?;
    assert_eq!(snapshot(&back.actor_vars)?, snapshot(&tr.actor_vars)?, "a resumed run takes the same step");
    assert_eq!(back.reward_scale, tr.reward_scale);

    // A state without the moments (a run that had the scale off) is refused by a run that has it on.
    let mut off = rl.clone();
    off.critic.reward_scale_running = false;
    Trainer::new(off.checked()?, &policy.cfg, policy.params.clone(), &dev())?.save_training_state(&root.join("off"), 0)?;
    let e = format!("{:#}", back.load_training_state(&root.join("off"), &dev()).unwrap_err());
    assert!(e.contains("no running reward scale") && e.contains("rl.critic.reward_scale_running"), "{e}");
    std::fs::remove_dir_all(&root)?;
    Ok(())
}

/// Either setting on a critic-free (GRPO) run is refused naming the key; the Robomimic presets carry both.
#[test]
fn warmup_and_reward_scale_settings_are_checked() {
    let mut g = RlConfig::arena_robofft();
    g.advantage = robofft_rl::config::Advantage::Grpo;
    g.critic.reward_scale_running = true;
    let e = g.checked().unwrap_err().to_string();
    assert!(e.contains("rl.critic.reward_scale_running = true") && e.contains("grpo"), "{e}");
    let p = RlConfig::robomimic_robofft();
    assert!(p.critic.reward_scale_running && p.critic.warmup_iters == 2, "the Robomimic presets carry DPPO's and ReinFlow's settings");
    assert!(RlConfig::robomimic_dppo().critic.reward_scale_running && RlConfig::robomimic_reinflow().critic.warmup_iters == 2);
    // And their optimiser: torch AdamW's default betas, no gradient clip, for every Robomimic method.
    for name in ["robomimic_robofft", "robomimic_fpo", "robomimic_drwr", "robomimic_reinflow", "robomimic_robofft_d", "robomimic_dppo"] {
        let o = RlConfig::preset(name).unwrap().optim;
        assert!((o.adam_beta1, o.adam_beta2, o.max_grad_norm) == (0.9, 0.999, 0.0), "{name}: {o:?}");
    }
}

/// `rl.ppo.repeat_samples` (ReinFlow's repeat-samples trick, 10 in the Robomimic flow presets): an epoch goes over
/// every sample r times, ⌈r·n / minibatch⌉ optimiser steps, each index r times; where all r·n rows fit one minibatch
/// the epoch keeps one copy of each (the same mean gradient), and the trainer then takes the unrepeated step bit for
/// bit. Counts by hand on the state arena's iteration of n chunk samples.
#[test]
fn repeated_samples_multiply_an_epochs_steps_and_collapse_inside_one_minibatch() -> R<()> {
    use robofft_rl::trainer::epoch_rows;
    let rows = epoch_rows(15_000, 10, 10_000);
    assert_eq!(rows.len(), 150_000, "the paper's Lift iteration: 15 steps of 10 000 per epoch, not 2");
    let mut counts = vec![0usize; 15_000];
    rows.iter().for_each(|&k| counts[k] += 1);
    assert!(counts.iter().all(|&c| c == 10));
    assert_eq!(epoch_rows(600, 10, 10_000), (0..600).collect::<Vec<_>>(), "600 × 10 ≤ 10 000: one copy each");
    assert_eq!(epoch_rows(600, 10, 5_999).len(), 6_000);
    assert!(
        robofft_rl::config::RlConfig::robomimic_robofft().ppo.repeat_samples == 10
            && robofft_rl::config::RlConfig::robomimic_robofft_d().ppo.repeat_samples == 1
    );

    let policy = briefly_cloned_state_policy()?;
    let arena = robofft_env::arena_run::arena_for_model(0, 0);
    let run = |repeat: usize, minibatch: usize| -> R<(f64, f64, Vec<Vec<f32>>)> {
        let mut rl = RlConfig { iterations: 1, ..RlConfig::arena_robofft() };
        rl.rollout.num_envs = 2;
        (rl.ppo.update_epochs, rl.ppo.minibatch_size, rl.ppo.micro_batch_size, rl.ppo.target_kl, rl.ppo.repeat_samples) =
            (2, minibatch, minibatch.min(64), None, repeat);
        let mut tr = Trainer::new(rl.checked()?, &policy.cfg, policy.params.clone(), &dev())?;
        let mut env = robofft_env::arena_run::ArenaRun::new(arena.clone(), 2);
        let m = tr.iterate(&policy.io, env.vec_env())?;
        let theta = tr.actor_vars.iter().map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect();
        Ok((m["env/chunk_samples"], m["train/optimizer_steps"], theta))
    };
    let (n, steps, _) = run(3, 16)?;
    assert_eq!(steps, 2.0 * (3.0 * n / 16.0).ceil(), "{n} samples × 3 copies in minibatches of 16, 2 epochs");
    let (n1, one_step, plain) = run(1, 4096)?;
    let (_, collapsed_steps, collapsed) = run(3, 4096)?;
    assert!(n1 * 3.0 <= 4096.0 && one_step == 2.0 && collapsed_steps == 2.0);
    assert_eq!(collapsed, plain, "3 copies inside one minibatch: the unrepeated step");
    Ok(())
}
