use super::common::*;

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
    let cache: Conditioning = theta.prefix_cache(&o)?.into();
    let l_theta = surrogate_loss(&theta, &cache, &o.state, &actions, &draws, &w)?;
    let l_old = surrogate_loss(&old, &old.prefix_cache(&o)?.into(), &o.state, &actions, &draws, &w)?;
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
    let cache: Conditioning = reference.prefix_cache(&o)?.detach().into();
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

/// Per-iteration draws: a chunk's (t_i, ε_i) depend on its seed alone, so they are the same in any
/// micro-batch it lands in and in any epoch (the trainer's reuse is tested in `algorithms`).
#[test]
fn seeded_draws_depend_on_the_chunks_seed_alone() -> R<()> {
    let cfg = Pi0Config::tiny();
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    for sampling in [TimeSampling::Uniform, TimeSampling::Grid { steps: 10 }] {
        let both = McDraws::from_seeds(&[7, 9], 3, h, a, sampling, &dev())?;
        let (d7, d9) = (McDraws::from_seeds(&[7], 3, h, a, sampling, &dev())?, McDraws::from_seeds(&[9], 3, h, a, sampling, &dev())?);
        assert_eq!(both.t, [d7.t.clone(), d9.t.clone()].concat());
        assert_eq!(both.noise.flatten_all()?.to_vec1::<f32>()?, Tensor::cat(&[&d7.noise, &d9.noise], 0)?.flatten_all()?.to_vec1::<f32>()?);
        assert_ne!(d7.t, d9.t, "different seeds, different draws");
    }
    Ok(())
}
