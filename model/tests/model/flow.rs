use super::common::*;

#[test]
fn samplers_follow_the_time_grid_and_replay_from_a_seed() -> R<()> {
    let g = time_grid(10);
    assert_eq!(g.len(), 10);
    assert_eq!(g[0], 1.0);
    assert!((g[9] - 0.1).abs() < 1e-6);
    assert_eq!(time_grid(4).len(), 4);
    let cfg = tiny();
    let (m, _) = model(&cfg, 15)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(16);
    let obs = observation(&cfg, &mut rng)?;
    let noise = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let ode = sample_actions(&m, &obs, &noise, Sampler::Ode { steps: 10 }, &mut rng)?;
    assert_eq!(ode.chain.len(), 11);
    assert!(ode.step_noise.is_empty());
    // Each Euler step is x − δ·v(x, t), with v from the uncached forward.
    let v0 = m.velocity_joint(&obs, &noise, &[1.0, 1.0])?.velocity;
    assert!(max_abs_diff(&ode.chain[1], &(&noise - (v0 * 0.1)?)?)? < 1e-5);
    let sde0 = sample_actions(&m, &obs, &noise, Sampler::Sde { steps: 10, eta: 0.0 }, &mut rng)?;
    assert!(max_abs_diff(&sde0.actions, &ode.actions)? < 1e-6, "η = 0 is the ODE");
    let run = |seed| -> R<Tensor> {
        let mut r = rand::rngs::StdRng::seed_from_u64(seed);
        Ok(sample_actions(&m, &obs, &noise, Sampler::Sde { steps: 4, eta: 0.5 }, &mut r)?.actions)
    };
    assert_eq!(bits(&run(1)?), bits(&run(1)?), "same seed, same chain");
    assert!(max_abs_diff(&run(1)?, &run(2)?)? > 1e-3, "another seed explores");
    // SDE step: x_{k+1} = x_k − δ v + η √δ ε, with the recorded ε.
    let mut r = rand::rngs::StdRng::seed_from_u64(3);
    let s = sample_actions(&m, &obs, &noise, Sampler::Sde { steps: 4, eta: 0.5 }, &mut r)?;
    let cache = m.prefix_cache(&obs)?;
    let v = m.velocity(&cache, &obs.state, &s.chain[1], &[0.75, 0.75])?.velocity;
    let expect = ((&s.chain[1] - (v * 0.25)?)? + (&s.step_noise[1] * (0.5 * 0.5))?)?;
    assert!(max_abs_diff(&s.chain[2], &expect)? < 1e-5);
    Ok(())
}

#[test]
fn flow_matching_loss_matches_its_definition() -> R<()> {
    let cfg = tiny();
    let (m, _) = model(&cfg, 17)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(18);
    let obs = observation(&cfg, &mut rng)?;
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let actions = gaussian(&mut rng, &[2, h, a], &dev())?;
    let n = 3;
    let t: Vec<f32> = (0..2 * n).map(|_| rng.random::<f32>()).collect();
    let noise = gaussian(&mut rng, &[2 * n, h, a], &dev())?;
    let cache = m.prefix_cache(&obs)?;
    // Mask: the first 2 steps × 7 real action dims, as an executed LIBERO chunk would be.
    let mut mv = vec![0f32; h * a];
    for s in 0..2 {
        for d in 0..7 {
            mv[s * a + d] = 1.0;
        }
    }
    let mask = Tensor::from_vec(mv, (h, a), &dev())?;
    let loss = flow_matching_loss(&m, &cache, &obs.state, &actions, &t, &noise, Some(&mask))?;
    let a0 = repeat_rows(&actions, n)?;
    let rep = obs.repeat_rows(n)?;
    for (r, &tr) in t.iter().enumerate().take(2 * n) {
        let tr = tr as f64;
        let x_t = ((noise.narrow(0, r, 1)? * tr)? + (a0.narrow(0, r, 1)? * (1.0 - tr))?)?;
        let row = rep.rows(r, 1)?;
        let v = m.velocity_joint(&row, &x_t, &[tr as f32])?.velocity;
        let u = (noise.narrow(0, r, 1)? - a0.narrow(0, r, 1)?)?;
        let e = (v - u)?.sqr()?;
        assert!(max_abs_diff(&e, &loss.per_element.narrow(0, r, 1)?)? < 1e-4);
        let masked = (e.squeeze(0)? * &mask)?.sum_all()?.to_scalar::<f32>()? / 14.0;
        let got = loss.per_sample.get(r)?.to_scalar::<f32>()?;
        assert!((masked - got).abs() < 1e-4 * masked.max(1.0), "row {r}: {masked} vs {got}");
    }
    let bad = flow_matching_loss(&m, &cache, &obs.state, &actions, &t[..5], &noise, None);
    assert!(matches!(bad, Err(Error::Input(_))));
    Ok(())
}
