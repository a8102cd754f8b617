//! ReinFlow's Robomimic FlowMLP (`policies/flow_mlp.rs`): gradients of every block against finite differences,
//! the network's size at ReinFlow's settings, its time features and activation, and the flow convention.

use super::common::*;
use robofft_rl::policies::flow_mlp::{mish, sinusoidal, Activation, FlowMlpConfig, FlowMlpPolicy};

fn state_obs(b: usize, d: usize, seed: u64) -> R<Observation> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    Ok(Observation {
        images: Tensor::zeros((b, 0, 3, 0, 0), DType::F32, &dev())?,
        image_masks: vec![vec![]; b],
        tokens: Tensor::zeros((b, 0), DType::U32, &dev())?,
        token_masks: vec![vec![]; b],
        state: gaussian(&mut rng, &[b, d], &dev())?.tanh()?,
    })
}

/// d(Σ w ⊙ flow-matching error)/dθ by backprop against central differences (ε = 1e-2 in f32, tolerance 2 %
/// of the larger magnitude, floored at 0.1: f32 rounding of a loss of order 10 over a step of 1e-2), for three
/// elements of every weight and bias: both time-embedding layers, the input layer, both layers of each residual
/// block and the read-out. Mish everywhere (smooth; ReLU's kink would make differences meaningless at 0).
#[test]
fn flow_mlp_gradient_matches_finite_differences() -> R<()> {
    let cfg = FlowMlpConfig { obs_dim: 5, action_horizon: 3, action_dim: 2, time_dim: 8, width: 16, blocks: 2, activation: Activation::Mish, cond_mlp: vec![] };
    let mut params = cfg.random_params(5, &dev())?;
    let vars = params.make_trainable(|_| true)?;
    let o = state_obs(3, 5, 4)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(6);
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let actions = gaussian(&mut rng, &[3, h, a], &dev())?.tanh()?;
    let noise = gaussian(&mut rng, &[6, h, a], &dev())?;
    let t = [0.1f32, 0.35, 0.5, 0.62, 0.8, 1.0];
    let w = gaussian(&mut rng, &[h, a], &dev())?;
    let loss = |p: &Params| -> R<Tensor> {
        let m = FlowMlpPolicy::new(&cfg, p, &dev())?;
        let c = m.condition(&o)?;
        Ok(m.flow_matching_error(&c, &o.state, &actions, &t, &noise)?.broadcast_mul(&w)?.sum_all()?)
    };
    let checked = check_gradients(&vars, &params, &loss, 1e-2, 2e-2, 1e-1)?;
    assert_eq!(checked, 3 * 2 * (2 + 1 + 2 * 2 + 1), "every layer's weight and bias checked");
    Ok(())
}

/// ReinFlow's Lift network: [1024]×3 residual is ONE pre-activation block (DPPO's ResidualMLP uses dim_list[1]
/// and len − 3 hidden layers), so 2 time layers + input + 2 block layers + read-out; the count by hand:
/// time 32·64+64 + 64·32+32, input (28+32+19)·1024+1024, block 2·(1024²+1024), read-out 1024·28+28.
#[test]
fn reinflows_lift_network_has_its_size_and_time_features() -> R<()> {
    let cfg = FlowMlpConfig::reinflow(19, 4, 7);
    let params = cfg.random_params(0, &dev())?;
    let total: usize = params.tensors().values().map(|t| t.elem_count()).sum();
    assert_eq!(total, (32 * 64 + 64 + 64 * 32 + 32) + (79 * 1024 + 1024) + 2 * (1024 * 1024 + 1024) + (1024 * 28 + 28));
    assert_eq!(params.tensors().len(), 12, "six linear layers");
    // SinusoidalPosEmb: sin then cos of t·exp(−i·ln 10000/(half − 1)); exact to f32 rounding (1e-6).
    let e = sinusoidal(&[0.3], 8, &dev())?.flatten_all()?.to_vec1::<f32>()?;
    for i in 0..4 {
        let f = (-(i as f64) * (10000f64).ln() / 3.0).exp();
        assert!((e[i] as f64 - (0.3 * f).sin()).abs() < 1e-6 && (e[4 + i] as f64 - (0.3 * f).cos()).abs() < 1e-6, "{e:?}");
    }
    // Mish = x·tanh(ln(1 + eˣ)), finite and exact at large |x| (tolerance: f32 rounding, 1e-6 relative).
    let xs = [-30.0f32, -2.0, -0.5, 0.0, 0.7, 3.0, 30.0];
    let m = mish(&Tensor::new(&xs, &dev())?)?.to_vec1::<f32>()?;
    for (x, y) in xs.iter().zip(m) {
        let want = (*x as f64) * ((*x as f64).exp().ln_1p()).tanh();
        assert!((y as f64 - want).abs() <= 1e-6 * want.abs().max(1.0), "mish({x}) = {y}, want {want}");
    }
    Ok(())
}

/// robofft samples from t = 1 down to 0 with v = ε − a; ReinFlow integrates its network from t = 0 up to 1 with
/// v = a − ε. The policy's velocity at robofft's t is minus the network's at ReinFlow's 1 − t, and a K-step ODE
/// sample is ReinFlow's Euler chain x ← x + net(x, k/K)/K, k = 0..K−1 (its corrected grid), then clamped to
/// [−1, 1]. Tolerance 1e-6: the same f32 ops in another order.
#[test]
fn the_flow_is_reinflows_under_t_to_one_minus_t_and_samples_stay_in_range() -> R<()> {
    let cfg = FlowMlpConfig { obs_dim: 4, action_horizon: 2, action_dim: 3, time_dim: 8, width: 12, blocks: 1, activation: Activation::Relu, cond_mlp: vec![] };
    let params = cfg.random_params(1, &dev())?;
    let m = FlowMlpPolicy::new(&cfg, &params, &dev())?;
    let o = state_obs(2, 4, 2)?;
    let c = m.condition(&o)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let x = gaussian(&mut rng, &[2, 2, 3], &dev())?;
    let close = |a: &Tensor, b: &Tensor| -> R<f32> { Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?) };
    let ours = m.velocity(&c, &o.state, &x, &[0.25, 0.7])?.velocity;
    let (net, _) = m.network(&o.state, &x, &[0.75, 0.3])?;
    assert!(close(&ours, &net.neg()?)? < 1e-6, "v(t) = −net(1 − t)");
    let (wrong, _) = m.network(&o.state, &x, &[0.25, 0.7])?;
    assert!(close(&ours, &wrong.neg()?)? > 1e-3, "the time enters: net(t) is another velocity");
    // Four ODE steps against ReinFlow's chain, from a noise large enough that the clamp acts.
    let x0 = (x * 3.0)?;
    let sampled = m.sample(&c, &o.state, &x0, robofft_model::flow::Sampler::Ode { steps: 4 }, &mut rng)?;
    let mut chain = x0.clone();
    for k in 0..4 {
        let (v, _) = m.network(&o.state, &chain, &[k as f32 / 4.0; 2])?;
        chain = (chain + (v * 0.25)?)?;
    }
    let chain = chain.clamp(-1.0, 1.0)?;
    assert!(close(&sampled, &chain)? < 1e-6, "robofft's ODE sample is ReinFlow's Euler chain");
    let s = sampled.flatten_all()?.to_vec1::<f32>()?;
    assert!(s.iter().all(|v| (-1.0..=1.0).contains(v)) && s.iter().any(|v| v.abs() == 1.0), "clamped to the normalised range: {s:?}");
    // The critic reads the state itself; the noise head [time embedding, state] per action step.
    assert_eq!(m.critic_features(&c, &o.state)?.flatten_all()?.to_vec1::<f32>()?, o.state.flatten_all()?.to_vec1::<f32>()?);
    let hid = m.velocity(&c, &o.state, &x0, &[0.5, 0.5])?.action_hidden;
    assert_eq!(hid.dims(), &[2, 2, 8 + 4]);
    Ok(())
}

/// ReinFlow's chain on the flow MLP (`pi_rl::reinflow_rollout` / `reinflow_log_prob`), against its definition
/// computed here step by step: the noise net gives one σ per chunk element within [σ_min, σ_max], every mean and
/// the final action lie in ±1, the rollout's log-prob is the recomputed one (θ = θ_old: a ratio of 1), and that
/// log-prob is log N(x₀; 0, I) plus each transition's N(x_{k+1}; clamp(x_k − δ·v), σ_k), averaged over the K + 1
/// terms and the elements. Tolerance 1e-5: f32 sums in another order. Its gradient reaches the noise net.
#[test]
fn reinflows_chain_and_log_prob_follow_its_definition() -> R<()> {
    use robofft_rl::pi_rl::{gaussian_log_prob, reinflow_log_prob, reinflow_rollout, ChainStd, NoiseHead};
    let cfg = FlowMlpConfig { obs_dim: 4, action_horizon: 3, action_dim: 2, time_dim: 8, width: 16, blocks: 1, activation: Activation::Relu, cond_mlp: vec![] };
    let m = FlowMlpPolicy::new(&cfg, &cfg.random_params(7, &dev())?, &dev())?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(8);
    let head = NoiseHead::reinflow(m.feature_width(), 3, 2, [0.08, 0.14], &mut rng, &dev())?;
    let o = state_obs(2, 4, 9)?;
    let c = m.condition(&o)?;
    let noise = gaussian(&mut rng, &[2, 3, 2], &dev())?;
    let mask = Tensor::ones((3, 2), DType::F32, &dev())?;
    let s = reinflow_rollout(&m, ChainStd::Learned(&head), &c, &o.state, &noise, 4, &mask, &mut rng)?;
    assert_eq!(s.chain.len(), 5);
    let last = s.actions.flatten_all()?.to_vec1::<f32>()?;
    assert!(last.iter().all(|x| x.abs() <= 1.0), "{last:?}");
    let (lp, ent) = reinflow_log_prob(&m, &head, &c, &o.state, &s.chain, &mask)?;
    let lp = lp.to_vec1::<f32>()?;
    // By hand.
    let mut want = [0f64; 2];
    let ones = Tensor::ones((2, 3, 2), DType::F32, &dev())?;
    let mean_of = |t: &Tensor| -> R<Vec<f64>> { Ok(t.flatten_from(1)?.mean(1)?.to_vec1::<f32>()?.into_iter().map(f64::from).collect()) };
    for (w, x) in want.iter_mut().zip(mean_of(&gaussian_log_prob(&s.chain[0], &s.chain[0].zeros_like()?, &ones)?)?) {
        *w += x;
    }
    let mut stds = vec![];
    for k in 0..4 {
        let t = 1.0 - k as f32 / 4.0;
        let out = m.velocity(&c, &o.state, &s.chain[k], &[t, t])?;
        let mean = (&s.chain[k] - (&out.velocity * 0.25)?)?.clamp(-1.0, 1.0)?;
        let std = head.std(&out.action_hidden)?;
        stds.extend(std.flatten_all()?.to_vec1::<f32>()?);
        for (w, x) in want.iter_mut().zip(mean_of(&gaussian_log_prob(&s.chain[k + 1], &mean, &std)?)?) {
            *w += x;
        }
    }
    for i in 0..2 {
        let w = want[i] / 5.0;
        assert!((lp[i] as f64 - w).abs() < 1e-5 * w.abs().max(1.0), "recomputed {} vs by hand {w}", lp[i]);
        assert!((lp[i] - s.log_prob[i]).abs() < 1e-5 * s.log_prob[i].abs().max(1.0), "rollout {} vs recomputed {}", s.log_prob[i], lp[i]);
    }
    assert!(stds.iter().all(|&x| (0.08 - 1e-6..=0.14 + 1e-6).contains(&x)), "{stds:?}");
    let first: Vec<f32> = stds[..6].to_vec();
    assert!(first.iter().any(|&x| (x - first[0]).abs() > 1e-7), "one σ per chunk element, not one per step: {first:?}");
    let e = ent.to_vec1::<f32>()?;
    let h = |s: f32| 0.5 * (2.0 * std::f32::consts::PI * std::f32::consts::E * s * s).ln();
    assert!(e.iter().all(|&x| x >= (h(1.0) + 4.0 * h(0.08)) / 5.0 - 1e-4 && x <= (h(1.0) + 4.0 * h(0.14)) / 5.0 + 1e-4), "{e:?}");
    // The log-prob's gradient reaches the noise net (its σ) and the policy.
    let mut params = cfg.random_params(7, &dev())?;
    let vars = params.make_trainable(|_| true)?;
    let m2 = FlowMlpPolicy::new(&cfg, &params, &dev())?;
    let (lp2, _) = reinflow_log_prob(&m2, &head, &m2.condition(&o)?, &o.state, &s.chain, &mask)?;
    let g = lp2.sum_all()?.backward()?;
    assert!(head.mlp.vars.iter().all(|(_, v)| g.get(v).is_some()) && vars.iter().all(|(_, v)| g.get(v).is_some()), "every weight gets a gradient");
    Ok(())
}

/// RoboFFT-F's SDE as its Robomimic runs implement it (`SdeForm::ReinflowChain`: ReinFlow's chain with
/// min_std = max_std = η), replayed by hand from the same generator: every step's mean clamp(x − δ·v, ±1) plus
/// η·clip(ε, ±3) (η itself, not Eq. 3's η·√δ), and the last state clamped to ±1. Exact to 1e-6 (the same f32
/// operations). Against Eq. 3 from the same draws, the chain's first step moves 1/√δ = 2 times as far from the
/// deterministic mean (4 steps) wherever no clamp acts. The preset uses this form with η 0.25, as the paper's table.
#[test]
fn the_sdes_reinflow_chain_form_is_reinflows_chain_with_a_fixed_sigma() -> R<()> {
    use robofft_rl::config::{RlConfig, RolloutSampler, SdeForm};
    use robofft_rl::pi_rl::{reinflow_rollout, ChainStd};
    let cfg = FlowMlpConfig { obs_dim: 4, action_horizon: 3, action_dim: 2, time_dim: 8, width: 16, blocks: 1, activation: Activation::Relu, cond_mlp: vec![] };
    let m = FlowMlpPolicy::new(&cfg, &cfg.random_params(11, &dev())?, &dev())?;
    let o = state_obs(3, 4, 12)?;
    let c = m.condition(&o)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(13);
    let noise = gaussian(&mut rng, &[3, 3, 2], &dev())?;
    let mask = Tensor::ones((3, 2), DType::F32, &dev())?;
    let (eta, steps) = (0.25, 4);
    let mut replay = rng.clone();
    let s = reinflow_rollout(&m, ChainStd::Fixed(eta), &c, &o.state, &noise, steps, &mask, &mut rng)?;
    let mut x = noise.clone();
    let mut first_step = None;
    for k in 0..steps {
        let t = 1.0 - k as f32 / steps as f32;
        let v = m.velocity(&c, &o.state, &x, &[t; 3])?.velocity;
        let mean = (&x - (&v * 0.25)?)?.clamp(-1.0, 1.0)?;
        let eps = gaussian(&mut replay, x.dims(), x.device())?.clamp(-3.0, 3.0)?;
        x = (&mean + (&eps * eta)?)?;
        if k + 1 == steps {
            x = x.clamp(-1.0, 1.0)?;
        }
        if k == 0 {
            first_step = Some((mean, eps));
        }
        let (got, want) = (s.chain[k + 1].flatten_all()?.to_vec1::<f32>()?, x.flatten_all()?.to_vec1::<f32>()?);
        assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6), "step {k}: {got:?} vs {want:?}");
    }
    assert_eq!(s.actions.flatten_all()?.to_vec1::<f32>()?, x.flatten_all()?.to_vec1::<f32>()?);
    // Eq. 3's step from the same mean and draw would be mean + η·√δ·ε: the chain's deviation is 2× it (δ = 1/4).
    let (mean, eps) = first_step.unwrap();
    let dev_chain = (&s.chain[1] - &mean)?.abs()?.sum_all()?.to_scalar::<f32>()?;
    let dev_eq3 = ((&eps * (eta * 0.5))?.abs()?.sum_all()?).to_scalar::<f32>()?;
    assert!((dev_chain / dev_eq3 - 2.0).abs() < 1e-4, "chain {dev_chain} vs Eq. 3 {dev_eq3}");
    // The Robomimic preset samples this way, with the paper's η; a zero σ is refused naming the key.
    assert_eq!(RlConfig::robomimic_robofft().rollout.sampler, RolloutSampler::Sde { eta: 0.25, form: SdeForm::ReinflowChain });
    let mut bad = RlConfig::robomimic_robofft();
    bad.rollout.sampler = RolloutSampler::Sde { eta: 0.0, form: SdeForm::ReinflowChain };
    let e = bad.checked().unwrap_err().to_string();
    assert!(e.contains("rl.rollout.sampler.sde.eta = 0") && e.contains("reinflow_chain"), "{e}");
    Ok(())
}
