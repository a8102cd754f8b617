use super::common::*;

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
    // max_norm 0 (the Robomimic presets, as DPPO's and ReinFlow's trainers without max_grad_norm): the norm is
    // reported, the gradients are left as they are.
    let mut unclipped = GradAccumulator::new(1);
    unclipped.add(&vars, &(x.as_tensor().sqr()?.sum_all()? * 0.5)?.backward()?)?;
    assert!((unclipped.clip_global_norm(0.0)? - 5.0).abs() < 1e-5);
    assert_eq!(unclipped.grads[0].as_ref().unwrap().to_vec1::<f32>()?, vec![3.0, 4.0]);
    let n = acc.clip_global_norm(1.0)?;
    assert!((n - 10.0).abs() < 1e-5, "2·(3, 4) has norm 10, got {n}");
    let clipped = acc.grads[0].as_ref().unwrap().to_vec1::<f32>()?;
    assert!((clipped[0] - 0.6).abs() < 1e-4 && (clipped[1] - 0.8).abs() < 1e-4);
    assert!((scheduled_lr(1.0, 0, 4, 10, 0.1) - 0.25).abs() < 1e-12);
    assert_eq!(scheduled_lr(1.0, 4, 4, 10, 0.1), 1.0);
    assert!((scheduled_lr(1.0, 10, 4, 10, 0.1) - 0.1).abs() < 1e-12);
    assert_eq!(scheduled_lr(1.0, 7, 0, 10, 1.0), 1.0);
    // DPPO's / ReinFlow's cosine cycles (their CosineAnnealingWarmupRestarts stepped once per iteration), by hand
    // for warm-up 10, cycle 100, min 0.4: 0.4 at the start, 0.4 + 0.6·5/10 = 0.7 half-way up, 1 at the top,
    // 0.4 + 0.6·(1 + cos(π/2))/2 = 0.7 half-way down (step 55), the bottom again at the restart (step 100).
    use robofft_rl::optim::cyclic_lr;
    for (step, want) in [(0, 0.4), (5, 0.7), (10, 1.0), (55, 0.7), (100, 0.4), (110, 1.0)] {
        assert!((cyclic_lr(1.0, step, 10, 100, 0.4) - want).abs() < 1e-12, "step {step}: {}", cyclic_lr(1.0, step, 10, 100, 0.4));
    }
    // The ReinFlow preset runs them; the actor's are counted from the end of the critic warm-up (2 iterations),
    // the critic's from the start; neither depends on the run's length.
    let o = robofft_rl::RlConfig::robomimic_reinflow().optim;
    let (a, c) = o.rates(2, 30, 2);
    assert!((a - 2e-5).abs() < 1e-15 && (c - (6.5e-4 * (2e-5 / 4.5e-5) + (6.5e-4 - 6.5e-4 * (2e-5 / 4.5e-5)) * 0.2)).abs() < 1e-15, "{a} {c}");
    assert!((o.rates(12, 30, 2).0 - 4.5e-5).abs() < 1e-15 && o.rates(12, 30, 2) == o.rates(12, 300, 2) && !o.depends_on_length(30));
    Ok(())
}

/// ReinFlow's `learn_decay` (`rl.pi_rl.max_std_decay`) at its own length (201 iterations: hold int(70.35) = 70,
/// anneal int(130.65) = 130, σ_max 0.14 → 0.08·0.3 + 0.14·0.7 = 0.122), its bound set after each iteration's update
/// from the schedule at that iteration, so iteration index i runs at f(i − 1); σ_min stays.
#[test]
fn reinflows_max_std_is_held_then_lowered_along_its_cosine() -> R<()> {
    let p = robofft_rl::RlConfig::robomimic_reinflow().pi_rl;
    let end = 0.08 * 0.3 + 0.14 * 0.7;
    for (i, want) in [
        (0, 0.14),
        (1, 0.14),
        (71, 0.14),
        (72, end + (0.14 - end) * 0.5 * (1.0 + (std::f64::consts::PI / 130.0).cos())),
        (136, (0.14 + end) / 2.0),
        (201, end),
        (300, end),
    ] {
        let [lo, hi] = p.noise_std_range_at(i, 201);
        assert!(lo == 0.08 && (hi - want).abs() < 1e-12, "iteration index {i}: [{lo}, {hi}], want σ_max {want}");
    }
    // The schedule follows the run's length, so a ReinFlow run is not lengthened part-way; without the decay (or
    // with a range of one point) nothing does.
    let mut c = robofft_rl::RlConfig::robomimic_reinflow();
    assert!(c.depends_on_length() && !robofft_rl::RlConfig::robomimic_robofft().depends_on_length());
    c.pi_rl.noise_std_range = [0.1, 0.1];
    assert!(!c.depends_on_length());
    // Out-of-range ratios are refused by name.
    let mut bad = robofft_rl::RlConfig::robomimic_reinflow();
    bad.pi_rl.max_std_decay = Some(robofft_rl::config::MaxStdDecay { hold_ratio: 1.0, decay_ratio: 1.5 });
    let err = format!("{:#}", bad.checked().unwrap_err());
    assert!(err.contains("rl.pi_rl.max_std_decay.hold_ratio = 1") && err.contains("rl.pi_rl.max_std_decay.decay_ratio = 1.5"), "{err}");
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
