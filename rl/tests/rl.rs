//! RL core tests: the surrogate's identities and gradient, PPO clipping, GAE, the π_RL kernels against
//! closed forms, the optimiser, the critic loss, and the built-in task.

use candle_core::{DType, Device, Tensor, Var};
use rand::SeedableRng;
use robofft_env::VecEnv;
use robofft_model::flow::gaussian;
use robofft_model::init::random_weights;
use robofft_model::weights::is_action_expert_param;
use robofft_model::{Observation, Params, Pi0, Pi0Config};
use robofft_rl::arena::{Arena, ArenaConfig, ArenaEpisode, Demonstrator};
use robofft_rl::config::{KlEstimator, TimeSampling};
use robofft_rl::critic::value_loss;
use robofft_rl::gae::{chunk_advantage, ChunkStep};
use robofft_rl::optim::{scheduled_lr, AdamW, AdamWConfig, GradAccumulator};
use robofft_rl::pi_rl::*;
use robofft_rl::ppo::{clipped_objective, is_clipped, ClipConfig};
use robofft_rl::rollout::executed_mask;
use robofft_rl::surrogate::*;

type R<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn dev() -> Device {
    Device::Cpu
}

fn obs(cfg: &Pi0Config, b: usize, seed: u64) -> R<Observation> {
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

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

#[test]
fn ratio_is_one_and_kl_zero_when_all_policies_coincide() -> R<()> {
    let cfg = Pi0Config::tiny();
    let params = Params::new(random_weights(&cfg, 1, &dev())?);
    let theta = Pi0::new(&cfg, &params, &dev())?;
    let old = Pi0::new(&cfg, &params.snapshot()?, &dev())?;
    let o = obs(&cfg, 3, 2)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let actions = gaussian(&mut rng, &[3, cfg.action_horizon, cfg.action_dim], &dev())?;
    let draws = McDraws::sample(&mut rng, 3, 8, cfg.action_horizon, cfg.action_dim, TimeSampling::Uniform, &dev())?;
    let w = element_weights(cfg.action_horizon, cfg.action_dim, 2, 7, &dev())?;
    let cache = theta.prefix_cache(&o)?;
    let l_theta = surrogate_loss(&theta, &cache, &o.state, &actions, &draws, &w)?;
    let l_old = surrogate_loss(&old, &old.prefix_cache(&o)?, &o.state, &actions, &draws, &w)?;
    let s = surrogate_log_ratio(&l_old, &l_theta, 2.0, None)?;
    assert_eq!(s.to_vec1::<f32>()?, vec![0.0; 3], "shared (t, ε) make ρ exactly 1");
    for est in [KlEstimator::K1, KlEstimator::K3] {
        assert_eq!(kl_to_reference(&l_theta, &l_old, 2.0, est)?.to_vec1::<f32>()?, vec![0.0; 3]);
    }
    // Different draws do not: the identity above is not vacuous.
    let other = McDraws::sample(&mut rng, 3, 8, cfg.action_horizon, cfg.action_dim, TimeSampling::Uniform, &dev())?;
    let l_other = surrogate_loss(&old, &cache, &o.state, &actions, &other, &w)?;
    assert!(surrogate_log_ratio(&l_other, &l_theta, 2.0, None)?.abs()?.max(0)?.to_scalar::<f32>()? > 1e-4);
    // L is the per-dim mean summed over the executed steps: 2 steps × 7 dims with weight 1/7.
    assert!((w.sum_all()?.to_scalar::<f32>()? - 2.0).abs() < 1e-6);
    Ok(())
}

#[test]
fn robofft_objective_gradient_matches_finite_differences() -> R<()> {
    let cfg = Pi0Config::tiny();
    let base = Params::new(random_weights(&cfg, 4, &dev())?);
    let reference = Pi0::new(&cfg, &base, &dev())?;
    // θ_old = θ_ref = base; θ = base moved a little, so that ρ ≠ 1 but mostly inside the clip range.
    let mut p = base.snapshot()?;
    let vars = p.make_trainable(is_action_expert_param)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    for (_, v) in &vars {
        let n = gaussian(&mut rng, v.dims(), &dev())?;
        v.set(&(v.as_tensor() + (n * 2e-3)?)?)?;
    }
    let theta = Pi0::new(&cfg, &p, &dev())?;
    let o = obs(&cfg, 4, 6)?;
    let cache = reference.prefix_cache(&o)?.detach();
    let actions = gaussian(&mut rng, &[4, cfg.action_horizon, cfg.action_dim], &dev())?;
    let adv = Tensor::new(&[1.0f32, -0.5, 2.0, -1.5], &dev())?;
    let draws = McDraws::sample(&mut rng, 4, 4, cfg.action_horizon, cfg.action_dim, TimeSampling::Uniform, &dev())?;
    let w = element_weights(cfg.action_horizon, cfg.action_dim, cfg.action_horizon, 7, &dev())?;
    let clip = ClipConfig { clip_low: 0.2, clip_high: 0.2, beta_neg: 0.5 };
    let l_old = surrogate_loss(&reference, &cache, &o.state, &actions, &draws, &w)?;
    let objective = || -> R<Tensor> {
        let l = surrogate_loss(&theta, &cache, &o.state, &actions, &draws, &w)?;
        let s = surrogate_log_ratio(&l_old, &l, 1.0, None)?;
        let (pg, _) = clipped_objective(&s, &adv, clip)?;
        let kl = kl_to_reference(&l, &l_old, 1.0, KlEstimator::K3)?.mean_all()?;
        Ok((pg + (kl * 0.5)?)?)
    };
    let grads = objective()?.backward()?;
    let mut checked = 0;
    for suffix in [
        "gemma_expert.model.layers.0.self_attn.q_proj.weight",
        "gemma_expert.model.layers.1.mlp.down_proj.weight",
        "action_out_proj.weight",
        "action_time_mlp_in.weight",
        "state_proj.bias",
    ] {
        let (name, var) = vars.iter().find(|(n, _)| n.ends_with(suffix)).unwrap();
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
        let orig = var.as_tensor().copy()?;
        let d = gaussian(&mut rng, orig.dims(), &dev())?;
        let d = (&d / scalar(&d.sqr()?.sum_all()?.sqrt()?))?;
        let analytic = scalar(&(g * &d)?.sum_all()?);
        let h = 2e-3;
        var.set(&(&orig + (&d * h)?)?)?;
        let lp = scalar(&objective()?);
        var.set(&(&orig - (&d * h)?)?)?;
        let lm = scalar(&objective()?);
        var.set(&orig)?;
        let fd = (lp - lm) / (2.0 * h);
        assert!((analytic - fd).abs() <= 3e-2 * analytic.abs().max(fd.abs()) + 1e-4, "{name}: analytic {analytic} vs fd {fd}");
        assert!(analytic.abs() > 1e-5, "{name}: zero gradient");
        checked += 1;
    }
    assert_eq!(checked, 5);
    Ok(())
}

#[test]
fn clipping_is_active_exactly_outside_the_range_with_the_sign_of_the_advantage() -> R<()> {
    let c = ClipConfig { clip_low: 0.05, clip_high: 0.1, beta_neg: 1.0 };
    let ratios = [0.90f64, 0.949, 0.951, 1.0, 1.099, 1.101, 1.3];
    for &adv in &[1.0f32, -1.0] {
        for &r in &ratios {
            let s = Var::new(&[(r as f32).ln()], &dev())?;
            let a = Tensor::new(&[adv], &dev())?;
            let (loss, stats) = clipped_objective(s.as_tensor(), &a, c)?;
            let g = loss.backward()?.get(s.as_tensor()).map(|g| g.to_vec1::<f32>().unwrap()[0]).unwrap_or(0.0);
            let clipped = is_clipped(r, adv as f64, c);
            let expect_clipped = (adv > 0.0 && r > 1.1) || (adv < 0.0 && r < 0.95);
            assert_eq!(clipped, expect_clipped, "r {r} A {adv}");
            assert_eq!(stats.clip_fraction, clipped as u8 as f64);
            if clipped {
                assert_eq!(g, 0.0, "no gradient where clipped (r {r}, A {adv})");
            } else {
                // d/ds of −A·e^s = −A·ρ.
                assert!((g as f64 + adv as f64 * r).abs() < 1e-4, "r {r} A {adv}: grad {g}");
            }
        }
    }
    // β_neg scales negative-advantage samples only.
    let s = Tensor::new(&[0.0f32, 0.0], &dev())?;
    let a = Tensor::new(&[1.0f32, -1.0], &dev())?;
    let (l, _) = clipped_objective(&s, &a, ClipConfig { beta_neg: 0.25, ..c })?;
    assert!((l.to_scalar::<f32>()? - (-1.0 + 0.25) / 2.0).abs() < 1e-6);
    // Straight-through clamp: forward clamped, gradient of the identity.
    let lo = Var::new(&[3.0f32], &dev())?;
    let th = Tensor::new(&[0.0f32], &dev())?;
    let s = surrogate_log_ratio(lo.as_tensor(), &th, 1.0, Some(1.0))?;
    assert_eq!(s.to_vec1::<f32>()?, vec![1.0]);
    assert_eq!(s.sum_all()?.backward()?.get(lo.as_tensor()).unwrap().to_vec1::<f32>()?, vec![1.0]);
    Ok(())
}

#[test]
fn gae_matches_a_hand_computed_case_with_truncation() {
    let (g, l) = (0.9f32, 0.8f32);
    // Episode 1: 2 steps, truncated at the second (bootstrap 0.5). Episode 2: 2 steps, terminated with reward 1.
    let steps = [
        ChunkStep { reward: 0.0, value: 0.2, terminated: false, truncated: false, bootstrap_value: 0.0 },
        ChunkStep { reward: 0.0, value: 0.3, terminated: false, truncated: true, bootstrap_value: 0.5 },
        ChunkStep { reward: 0.0, value: 0.4, terminated: false, truncated: false, bootstrap_value: 0.0 },
        ChunkStep { reward: 1.0, value: 0.6, terminated: true, truncated: false, bootstrap_value: 9.0 },
    ];
    let (adv, ret) = chunk_advantage(&steps, g, l);
    let d1 = 0.0 + g * 0.5 - 0.3; // truncated: bootstraps with V(last obs)
    let d0 = 0.0 + g * 0.3 - 0.2;
    let d3 = 1.0 - 0.6; // terminated: nothing after
    let d2 = 0.0 + g * 0.6 - 0.4;
    let want = [d0 + g * l * d1, d1, d2 + g * l * d3, d3];
    for k in 0..4 {
        assert!((adv[k] - want[k]).abs() < 1e-6, "step {k}: {} vs {}", adv[k], want[k]);
        assert!((ret[k] - (want[k] + steps[k].value)).abs() < 1e-6);
    }
}

#[test]
fn flow_sde_std_table_and_log_probs_match_closed_forms() -> R<()> {
    let table = |k, a| flow_sde_std(k, a).iter().map(|x| (x * 1000.0).round() / 1000.0).collect::<Vec<_>>();
    assert_eq!(table(4, 0.5), vec![0.5, 0.433, 0.25, 0.144]);
    assert_eq!(table(3, 0.5), vec![0.5, 0.408, 0.204]);
    assert_eq!(table(5, 0.3), vec![0.3, 0.268, 0.164, 0.11, 0.067]);
    assert_eq!(flow_grid(4), vec![1.0, 0.75, 0.5, 0.25, 0.0]);
    // Gaussian log-density against its closed form.
    let x = Tensor::new(&[0.3f32, -1.0], &dev())?;
    let m = Tensor::new(&[0.1f32, 0.0], &dev())?;
    let s = Tensor::new(&[0.5f32, 2.0], &dev())?;
    let lp = gaussian_log_prob(&x, &m, &s)?.to_vec1::<f32>()?;
    for i in 0..2 {
        let (xv, mv, sv): (f64, f64, f64) = ([0.3, -1.0][i], [0.1, 0.0][i], [0.5, 2.0][i]);
        let want = -(sv.ln()) - 0.5 * (2.0 * std::f64::consts::PI).ln() - 0.5 * ((xv - mv) / sv).powi(2);
        assert!((lp[i] as f64 - want).abs() < 1e-5);
    }
    // σ = 0 turns the Flow-SDE mean into the Euler step; σ > 0 shifts it by −σ²δ/(2t)·x1_pred.
    let xk = Tensor::new(&[[0.7f32, -0.2]], &dev())?;
    let v = Tensor::new(&[[1.5f32, 0.4]], &dev())?;
    let euler = (&xk - (&v * 0.25)?)?;
    assert!(transition_mean(&xk, &v, 0.75, 0.25, 0.0)?.sub(&euler)?.abs()?.max(1)?.to_vec1::<f32>()?[0] < 1e-6);
    let sig = 0.866f64;
    let x1 = (&xk + (&v * 0.25)?)?;
    let want = (&euler - (x1 * (sig * sig * 0.25 / 1.5))?)?;
    assert!(transition_mean(&xk, &v, 0.75, 0.25, sig)?.sub(&want)?.abs()?.max(1)?.to_vec1::<f32>()?[0] < 1e-6);

    // Rollout log-prob ≡ recomputation at the same θ (ratio 1), and it equals the closed form of the chain.
    let cfg = Pi0Config::tiny();
    let model = Pi0::new(&cfg, &Params::new(random_weights(&cfg, 7, &dev())?), &dev())?;
    let o = obs(&cfg, 2, 8)?;
    let cache = model.prefix_cache(&o)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let noise = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let mask = executed_mask(cfg.action_horizon, cfg.action_dim, 5, 7, &dev())?;
    let s = flow_sde_rollout(&model, &cache, &o.state, &noise, 4, 0.5, &mask, &mut rng)?;
    let k = s.sde_step.unwrap();
    let lp = flow_sde_log_prob(&model, &cache, &o.state, &s.chain[k], &s.chain[k + 1], &[k, k], 4, 0.5, &mask)?.to_vec1::<f32>()?;
    for i in 0..2 {
        assert!((lp[i] - s.log_prob[i]).abs() < 1e-3 * s.log_prob[i].abs().max(1.0), "{lp:?} vs {:?}", s.log_prob);
    }
    // Closed form: x_{k+1} − mean is std·ε, so log p = Σ_executed [−log std − ½log 2π − ½ε²].
    let v = model.velocity(&cache, &o.state, &s.chain[k], &[flow_grid(4)[k] as f32; 2])?.velocity;
    let mean = transition_mean(&s.chain[k], &v, flow_grid(4)[k], 0.25, flow_sde_sigma(4, 0.5)[k])?;
    let std = flow_sde_std(4, 0.5)[k];
    let eps: Vec<Vec<Vec<f32>>> = ((&s.chain[k + 1] - mean)? / std)?.to_vec3()?;
    for (sample, lp) in eps.iter().zip(&s.log_prob) {
        // The executed elements: the first 5 steps × 7 env dims.
        let want: f64 =
            sample[..5].iter().flat_map(|step| &step[..7]).map(|&e| -std.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln() - 0.5 * (e as f64).powi(2)).sum();
        assert!((want - *lp as f64).abs() < 1e-3 * want.abs().max(1.0));
    }
    // The other steps are deterministic Euler steps.
    for j in (0..4).filter(|&j| j != k) {
        let v = model.velocity(&cache, &o.state, &s.chain[j], &[flow_grid(4)[j] as f32; 2])?.velocity;
        let want = (&s.chain[j] - (v * 0.25)?)?;
        assert!((&s.chain[j + 1] - want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()? < 1e-5);
    }
    Ok(())
}

#[test]
fn flow_noise_head_and_log_prob() -> R<()> {
    let cfg = Pi0Config::tiny();
    let model = Pi0::new(&cfg, &Params::new(random_weights(&cfg, 10, &dev())?), &dev())?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let head = NoiseHead::new(cfg.action_expert.width, cfg.action_dim, [0.08, 0.16], &mut rng, &dev())?;
    let o = obs(&cfg, 2, 12)?;
    let cache = model.prefix_cache(&o)?;
    let noise = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let mask = executed_mask(cfg.action_horizon, cfg.action_dim, 5, 7, &dev())?;
    let s = flow_noise_rollout(&model, &head, &cache, &o.state, &noise, 4, &mask, &mut rng)?;
    assert_eq!(s.chain.len(), 5);
    let (lp, ent) = flow_noise_log_prob(&model, &head, &cache, &o.state, &s.chain, &mask)?;
    let lp = lp.to_vec1::<f32>()?;
    for i in 0..2 {
        assert!((lp[i] - s.log_prob[i]).abs() < 1e-3 * s.log_prob[i].abs().max(1.0), "{lp:?} vs {:?}", s.log_prob);
    }
    // std stays inside [0.08, 0.16], and the entropy is that of such Gaussians.
    let hidden = gaussian(&mut rng, &[3, 5, cfg.action_expert.width], &dev())?;
    let std = (head.std(&(hidden * 100.0)?)?).flatten_all()?.to_vec1::<f32>()?;
    assert!(std.iter().all(|&s| (0.08 - 1e-6..=0.16 + 1e-6).contains(&s)), "{std:?}");
    let e = ent.to_vec1::<f32>()?;
    let lo = 0.5 * (2.0 * std::f32::consts::PI * std::f32::consts::E * 0.08f32.powi(2)).ln();
    let hi = 0.5 * (2.0 * std::f32::consts::PI * std::f32::consts::E * 0.16f32.powi(2)).ln();
    assert!(e.iter().all(|&x| x >= lo - 1e-4 && x <= hi + 1e-4), "{e:?}");
    Ok(())
}

#[test]
fn adamw_clipping_and_schedule() -> R<()> {
    let v = Var::new(&[1.0f32, -2.0], &dev())?;
    let cfg = AdamWConfig { lr: 0.1, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.01 };
    let mut opt = AdamW::new(vec![("w".into(), v.clone())], cfg)?;
    let g = Tensor::new(&[0.5f32, -0.25], &dev())?;
    opt.apply(&[Some(g.clone())])?;
    // First step: m̂ = g, v̂ = g², update = g/|g| = sign(g); decoupled decay θ(1 − lr·λ).
    let got = v.as_tensor().to_vec1::<f32>()?;
    let want = [1.0 * (1.0 - 0.001) - 0.1, -2.0 * (1.0 - 0.001) + 0.1];
    assert!((got[0] - want[0]).abs() < 1e-5 && (got[1] - want[1]).abs() < 1e-5, "{got:?}");
    // Accumulate two backward passes, then clip to norm 1.
    let x = Var::new(&[3.0f32, 4.0], &dev())?;
    let vars = vec![("x".to_string(), x.clone())];
    let mut acc = GradAccumulator::new(1);
    for _ in 0..2 {
        acc.add(&vars, &(x.as_tensor().sqr()?.sum_all()? * 0.5)?.backward()?)?;
    }
    let n = acc.clip_global_norm(1.0)?;
    assert!((n - 10.0).abs() < 1e-5, "2·(3, 4) has norm 10, got {n}");
    let clipped = acc.grads[0].as_ref().unwrap().to_vec1::<f32>()?;
    assert!((clipped[0] - 0.6).abs() < 1e-4 && (clipped[1] - 0.8).abs() < 1e-4);
    assert!((scheduled_lr(1.0, 0, 4, 10, 0.1) - 0.25).abs() < 1e-12);
    assert_eq!(scheduled_lr(1.0, 4, 4, 10, 0.1), 1.0);
    assert!((scheduled_lr(1.0, 10, 4, 10, 0.1) - 0.1).abs() < 1e-12);
    assert_eq!(scheduled_lr(1.0, 7, 0, 10, 1.0), 1.0);
    Ok(())
}

#[test]
fn critic_loss_is_clipped_huber() -> R<()> {
    let v = Tensor::new(&[0.5f32, 2.0], &dev())?;
    let old = Tensor::new(&[0.0f32, 0.0], &dev())?;
    let ret = Tensor::new(&[1.0f32, 20.0], &dev())?;
    let (l, frac) = value_loss(&v, &old, &ret, 0.2, 10.0)?;
    // Sample 0: unclipped err 0.5 → 0.125; clipped V = 0.2 → err 0.8 → 0.32: max 0.32.
    // Sample 1: err 18 → 10·(18 − 5) = 130; clipped V 0.2 → err 19.8 → 10·(19.8 − 5) = 148: max 148.
    assert!((l.to_scalar::<f32>()? - (0.32 + 148.0) / 2.0).abs() < 1e-3);
    assert_eq!(frac, 1.0);
    Ok(())
}

#[test]
fn arena_rewards_success_and_truncates() -> R<()> {
    let cfg = ArenaConfig::default();
    let mut env = Arena::new(cfg.clone(), 2);
    let o = env.reset(0, 5)?;
    assert_eq!(o.images.len(), 3);
    assert_eq!(o.image_masks, vec![true, false, false]);
    let ep = ArenaEpisode::sample(5);
    assert_eq!(o.prompt, ep.prompt());
    assert!(o.prompt.starts_with("reach the ") && o.prompt.ends_with(" target"));
    // The named target's colour is drawn at its position.
    let (colour, pos) = ep.targets[ep.goal];
    let px = |v: f32| ((v + 1.0) * 0.5 * 55.0).round() as usize;
    let i = (px(pos[1]) * 56 + px(pos[0])) * 3;
    assert_eq!(&o.images[0].data[i..i + 3], &robofft_rl::arena::COLOURS[colour].1);
    // Heading straight for the goal succeeds, with reward 1 and termination.
    env.reset(1, 6)?;
    let goal = env.episodes[1].goal_position();
    let mut done = None;
    for t in 0..cfg.max_steps {
        let a = env.episodes[1].agent;
        let act = vec![(goal[0] - a[0]).clamp(-0.15, 0.15), (goal[1] - a[1]).clamp(-0.15, 0.15)];
        let (_, out) = env.step(&[1], &[act])?.remove(0);
        if out.done() {
            done = Some((t, out));
            break;
        }
    }
    let (t, out) = done.expect("reaches the goal");
    assert!(out.success && out.terminated && !out.truncated && out.reward == 1.0 && t < 10);
    // Standing still truncates at max_steps without reward.
    let mut last = None;
    for _ in 0..cfg.max_steps {
        last = Some(env.step(&[0], &[vec![0.0, 0.0]])?.remove(0).1);
    }
    let out = last.unwrap();
    assert!(out.truncated && !out.terminated && out.reward == 0.0);
    assert!(env.step(&[0], &[vec![0.0, 0.0]]).is_err(), "stepping a finished episode is an error");
    // The demonstrator is imperfect by design: its hesitant episodes (p = 0.5) mostly time out.
    let demo = Demonstrator::default();
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut wins = 0;
    for e in 0..300u64 {
        let mut a = Arena::new(cfg.clone(), 1);
        a.reset(0, 10_000 + e)?;
        let plan = demo.plan(&a.episodes[0], cfg.max_step, &mut rng);
        for t in 0..cfg.max_steps {
            let act = demo.act(a.episodes[0].agent, &plan, t, &mut rng);
            let o = a.apply(0, &act);
            if o.done() {
                wins += o.success as usize;
                break;
            }
        }
    }
    let rate = wins as f64 / 300.0;
    assert!((0.4..0.7).contains(&rate), "demonstrator success {rate}: full-speed episodes succeed, hesitant ones mostly time out");
    Ok(())
}
