use super::common::*;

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
    let cache: Conditioning = model.prefix_cache(&o)?.into();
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
    let v = FlowPolicy::velocity(&model, &cache, &o.state, &s.chain[k], &[flow_grid(4)[k] as f32; 2])?.velocity;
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
        let v = FlowPolicy::velocity(&model, &cache, &o.state, &s.chain[j], &[flow_grid(4)[j] as f32; 2])?.velocity;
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
    let cache: Conditioning = model.prefix_cache(&o)?.into();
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

/// The step-by-step Flow-Noise log-prob the benchmarks time as π_RL's and ReinFlow's (one expert pass per
/// denoising step; ReinFlow's with the prefix rebuilt each step) is the batched one's value, and so are its
/// gradients: the baseline rows time the same computation. Bound 1e-5 relative: f32 sums in another order.
#[test]
fn stepwise_flow_noise_log_prob_equals_the_batched_one() -> R<()> {
    let cfg = Pi0Config::tiny();
    let mut params = Params::new(random_weights(&cfg, 13, &dev())?);
    let vars = params.make_trainable(is_action_expert_param)?;
    let model = Pi0::new(&cfg, &params, &dev())?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(14);
    let head = NoiseHead::new(cfg.action_expert.width, cfg.action_dim, [0.08, 0.16], &mut rng, &dev())?;
    let o = obs(&cfg, 3, 15)?;
    let cache: Conditioning = model.prefix_cache(&o)?.detach().into();
    let noise = gaussian(&mut rng, &[3, cfg.action_horizon, cfg.action_dim], &dev())?;
    let mask = executed_mask(cfg.action_horizon, cfg.action_dim, 5, 7, &dev())?;
    let s = flow_noise_rollout(&model, &head, &cache, &o.state, &noise, 4, &mask, &mut rng)?;
    let (lp, ent) = flow_noise_log_prob(&model, &head, &cache, &o.state, &s.chain, &mask)?;
    let g_batched = (lp.sum_all()? + ent.sum_all()?)?.backward()?;
    let rebuild = || -> anyhow::Result<Conditioning> { Ok(model.prefix_cache(&o)?.detach().into()) };
    for per_step in [false, true] {
        let (lp2, ent2) = flow_noise_log_prob_stepwise(&model, &head, &cache, if per_step { Some(&rebuild) } else { None }, &o.state, &s.chain, &mask)?;
        for (a, b) in [(&lp, &lp2), (&ent, &ent2)] {
            let (a, b) = (a.to_vec1::<f32>()?, b.to_vec1::<f32>()?);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0), "prefix per step {per_step}: {a:?} vs {b:?}");
            }
        }
        let g = (lp2.sum_all()? + ent2.sum_all()?)?.backward()?;
        for (name, v) in vars.iter().filter(|(n, _)| n.contains("layers.0.self_attn.q_proj") || n.starts_with("action_out_proj")) {
            let (ga, gb) = (g_batched.get(v.as_tensor()).unwrap(), g.get(v.as_tensor()).unwrap());
            let rel = scalar(&(ga - gb)?.abs()?.max_all()?) / scalar(&ga.abs()?.max_all()?).max(1e-12);
            assert!(rel < 1e-4, "{name}: stepwise gradient differs by {rel:.2e} (relative to its max)");
        }
    }
    Ok(())
}
