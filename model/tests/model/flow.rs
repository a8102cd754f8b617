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

/// `Precision::Bf16` keeps the frozen matrices in bf16 and everything trainable (and every vector) in f32;
/// the model runs on it unchanged (each product widens its weight), the trainable expert still gets its
/// gradient, and the results stay within what bf16's 8-bit significand (relative rounding ≤ 2⁻⁹ per weight)
/// allows. Tolerances: about 4× the deviations measured here (below).
#[test]
fn bf16_frozen_weights_run_train_and_stay_close_to_f32() -> R<()> {
    use robofft_model::weights::Precision;
    for cfg in variants() {
        let tensors = random_weights(&cfg, 5, &dev())?;
        let run = |precision: Precision| -> R<(Tensor, f32, Vec<f32>, Params)> {
            let mut params = Params::new(tensors.clone());
            params.store_as(&|n, s| precision.storage(n, s, &is_action_expert_param))?;
            params.set_bf16_compute(precision.computes_in_bf16());
            let vars = params.make_trainable(is_action_expert_param)?;
            let model = Pi0::new(&cfg, &params, &dev())?;
            let mut rng = rand::rngs::StdRng::seed_from_u64(9);
            let obs = observation(&cfg, &mut rng)?;
            let noise = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
            let chunk = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
            let eps = gaussian(&mut rng, &[8, cfg.action_horizon, cfg.action_dim], &dev())?;
            let t: Vec<f32> = (0..8).map(|i| 0.1 + 0.1 * i as f32).collect();
            let actions = sample_actions(&model, &obs, &noise, Sampler::Ode { steps: 10 }, &mut rng)?.actions;
            let cache = model.prefix_cache(&obs)?.detach();
            let loss = flow_matching_loss(&model, &cache, &obs.state, &chunk, &t, &eps, None)?.per_sample.mean_all()?;
            let grads = loss.backward()?;
            let mut g = Vec::new();
            for (name, v) in &vars {
                let gv = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient under {precision:?}"));
                g.extend(gv.flatten_all()?.to_vec1::<f32>()?);
            }
            Ok((actions, loss.to_scalar::<f32>()?, g, params))
        };
        let (a32, l32, g32, _) = run(Precision::F32)?;
        let mut seen = Vec::new();
        for precision in [Precision::Bf16, Precision::Bf16Compute] {
            let (a16, l16, g16, p16) = run(precision)?;
            for (name, t) in p16.tensors() {
                let want = if t.dims().len() >= 2 && !is_action_expert_param(name) { DType::BF16 } else { DType::F32 };
                assert_eq!(t.dtype(), want, "{name} {:?}", t.dims());
            }
            let da = max_abs_diff(&a32, &a16)?;
            let dl = ((l32 - l16) / l32).abs();
            let dot: f64 = g32.iter().zip(&g16).map(|(&x, &y)| x as f64 * y as f64).sum();
            let n = |v: &[f32]| v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
            let rel: f64 = n(&g32.iter().zip(&g16).map(|(x, y)| x - y).collect::<Vec<_>>()) / n(&g32);
            let what = format!("{} {}", cfg.variant_name(), precision.name());
            println!("{what}: max|Δa| {da:.2e}, |ΔL|/L {dl:.2e}, ‖Δg‖/‖g‖ {rel:.2e}, cos {:.6}", dot / (n(&g32) * n(&g16)));
            assert!(da > 0.0, "{what} changed nothing: were the weights converted?");
            assert!(da < TOL_ACTIONS, "{what}: actions moved by {da}");
            assert!(dl < TOL_LOSS, "{what}: loss moved by {dl} (relative)");
            assert!(rel < TOL_GRAD, "{what}: gradient moved by {rel} (relative L2)");
            seen.push(a16);
        }
        // bf16 compute is a different computation from bf16 storage, not the same one relabelled.
        assert!(max_abs_diff(&seen[0], &seen[1])? > 0.0, "{}: bf16-compute ran the f32 products", cfg.variant_name());
    }
    Ok(())
}

// Measured by this test (its printout), random tiny weights, bf16 storage: max|Δa| 1.1e-2 (π0) / 1.2e-3 (π0.5)
// on actions of order 1, |ΔL|/L 5.5e-4 / 8.8e-5, ‖Δg‖/‖g‖ 8.8e-3 / 2.1e-3 (cosine ≥ 0.99996); bf16 compute:
// max|Δa| 1.9e-2 / 1.0e-3, |ΔL|/L 1.4e-3 / 1.3e-5, ‖Δg‖/‖g‖ 1.3e-2 / 2.7e-3 (cosine ≥ 0.99991). Each bound is
// about 4× the largest of the four.
const TOL_ACTIONS: f32 = 0.075;
const TOL_LOSS: f32 = 6e-3;
const TOL_GRAD: f64 = 0.055;
