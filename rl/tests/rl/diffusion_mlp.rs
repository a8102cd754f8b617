//! DPPO's diffusion MLP policy (`policies/diffusion_mlp.rs`): gradients of the denoising score-matching error
//! against finite differences, only the finetuned steps trained, the chain DPPO's PPO reads, bad settings.

use super::common::*;
use robofft_model::ddpm::DiffusionConfig;
use robofft_model::flow_mlp::BASE_PREFIX;
use robofft_rl::policies::diffusion_mlp::{DdpmNoise, DiffusionMlpConfig, DiffusionMlpPolicy};
use robofft_rl::policies::flow_mlp::{Activation, FlowMlpConfig};

fn tiny(t: usize, k: usize) -> DiffusionMlpConfig {
    tiny_with(t, k, vec![])
}

/// `tiny` with DPPO's Square-style state encoder of these widths.
fn tiny_with(t: usize, k: usize, cond_mlp: Vec<usize>) -> DiffusionMlpConfig {
    let network = FlowMlpConfig { obs_dim: 5, action_horizon: 3, action_dim: 2, time_dim: 8, width: 16, blocks: 1, activation: Activation::Mish, cond_mlp };
    DiffusionMlpConfig { network, diffusion: DiffusionConfig { denoising_steps: t, ft_denoising_steps: k, log_snr_sigma_min: 0.05, eval_ddim_steps: None } }
}

/// A state-only observation batch of `b` rows (images and prompt empty), its state filled in by the caller.
fn empty_observation(b: usize) -> R<Observation> {
    Ok(Observation {
        images: Tensor::zeros((b, 0, 3, 0, 0), DType::F32, &dev())?,
        image_masks: vec![vec![]; b],
        tokens: Tensor::zeros((b, 0), DType::U32, &dev())?,
        token_masks: vec![vec![]; b],
        state: Tensor::zeros((b, 5), DType::F32, &dev())?,
    })
}

/// The diffusion MLP bundle of `cfg` (what the trainer builds it from).
fn bundle_of(cfg: &DiffusionMlpConfig) -> robofft_model::flow_mlp::BundleConfig {
    robofft_model::flow_mlp::BundleConfig {
        kind: robofft_model::flow_mlp::DIFFUSION_BUNDLE_TYPE.into(),
        architecture: cfg.network.clone(),
        n_action_steps: 3,
        normalization: robofft_model::norm_stats::NormMode::MinMax,
        env: None,
        diffusion: Some(cfg.diffusion.clone()),
    }
}

/// The finetuned network's tensors with a frozen copy's beside them under `base.`.
fn with_base(ft: &Params, base: &Params) -> Params {
    let mut t = ft.tensors().clone();
    t.extend(base.tensors().iter().map(|(n, v)| (format!("{BASE_PREFIX}{n}"), v.clone())));
    Params::new(t)
}

fn states(b: usize, seed: u64) -> R<Tensor> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    Ok(gaussian(&mut rng, &[b, 5], &dev())?.tanh()?)
}

/// d(Σ w ⊙ DSM error)/dθ by backprop against central differences (ε = 1e-2 in f32; tolerance 2 % of the larger
/// magnitude floored at 0.1, the flow MLP test's: f32 rounding of a loss of order 10 over a step of 1e-2), three
/// elements of every weight and bias: both time-embedding layers, the input layer, the residual block, the
/// read-out — and, with DPPO's Square state encoder (`cond_mlp`, here [7, 4]), its two layers too. Rows at different
/// denoising indices, so the per-row forward coefficients are in the graph.
#[test]
fn dsm_error_gradient_matches_finite_differences() -> R<()> {
    dsm_gradient_check(vec![], 2 + 1 + 2 + 1)?;
    dsm_gradient_check(vec![7, 4], 2 + 2 + 1 + 2 + 1)
}

fn dsm_gradient_check(cond_mlp: Vec<usize>, layers: usize) -> R<()> {
    let cfg = tiny_with(6, 6, cond_mlp);
    let mut params = cfg.network.random_params(5, &dev())?;
    let vars = params.make_trainable(|_| true)?;
    let s = states(4, 4)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(6);
    let actions = gaussian(&mut rng, &[4, 3, 2], &dev())?.tanh()?;
    let eps = gaussian(&mut rng, &[4, 3, 2], &dev())?;
    let w = gaussian(&mut rng, &[3, 2], &dev())?;
    let loss = |p: &Params| -> R<Tensor> {
        let m = DiffusionMlpPolicy::new(&cfg, p, &dev())?;
        Ok(m.dsm_error(&s, &actions, &[0, 2, 3, 5], &eps)?.broadcast_mul(&w)?.sum_all()?)
    };
    let checked = check_gradients(&vars, &params, &loss, 1e-2, 2e-2, 1e-1)?;
    assert_eq!(checked, 3 * 2 * layers, "every layer's weight and bias checked");
    Ok(())
}

/// Only the last K steps train: through a whole sampling chain (T = 4, K = 2) and through the transition
/// log-likelihood, gradients reach every finetuned tensor and none of the frozen network's — even with the
/// frozen tensors made `Var`s.
#[test]
fn the_frozen_early_steps_receive_no_gradient() -> R<()> {
    // With Square's state encoder, so that its layers are among the tensors checked on both sides.
    let cfg = tiny_with(4, 2, vec![7, 4]);
    let mut params = with_base(&cfg.network.random_params(1, &dev())?, &cfg.network.random_params(2, &dev())?);
    let vars = params.make_trainable(|_| true)?;
    let (base_vars, ft_vars): (Vec<_>, Vec<_>) = vars.into_iter().partition(|(n, _)| n.starts_with(BASE_PREFIX));
    assert_eq!(base_vars.len(), ft_vars.len());
    let m = DiffusionMlpPolicy::new(&cfg, &params, &dev())?;
    let s = states(3, 3)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let x_t = gaussian(&mut rng, &[3, 3, 2], &dev())?;
    let out = m.sample(&s, &x_t, DdpmNoise::Rollout { floor: 0.1 }, &mut rng)?;
    let logp = m.transition_log_prob(&s, &out.chain[0].detach(), &out.chain[1].detach(), 1, 0.1)?;
    let grads = (out.actions.sum_all()? + logp.sum_all()?)?.backward()?;
    for (name, v) in &ft_vars {
        let g = grads.get(v).ok_or_else(|| format!("finetuned {name} got no gradient"))?;
        assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0, "finetuned {name}: zero gradient");
    }
    for (name, v) in &base_vars {
        let g = grads.get(v).map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()).unwrap_or(0.0);
        assert_eq!(g, 0.0, "frozen {name} received a gradient");
    }
    Ok(())
}

/// The chain is DPPO's: x_K (after the frozen steps), then each finetuned step's output down to the action
/// (K + 1 chunks; all T + 1 when K = T). DPPO's "deterministic" DDPM evaluation still draws at every step but
/// the last (the posterior's std floored at 1e-3): reproducible for a seed, different across seeds.
#[test]
fn the_chain_and_the_noise_follow_dppo() -> R<()> {
    let cfg = tiny(5, 2);
    let p = cfg.network.random_params(3, &dev())?;
    let m = DiffusionMlpPolicy::new(&cfg, &p, &dev())?;
    let s = states(2, 1)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    let x_t = gaussian(&mut rng, &[2, 3, 2], &dev())?;
    let out = m.sample(&s, &x_t, DdpmNoise::Rollout { floor: 0.1 }, &mut rng)?;
    assert_eq!(out.chain.len(), 3);
    let diff = |a: &Tensor, b: &Tensor| -> R<f32> { Ok((a - b)?.abs()?.max_keepdim(0)?.flatten_all()?.max(0)?.to_scalar::<f32>()?) };
    assert_eq!(diff(&out.chain[2], &out.actions)?, 0.0);
    let all = DiffusionMlpPolicy::new(&tiny(5, 5), &p, &dev())?.sample(&s, &x_t, DdpmNoise::Eval, &mut rng)?;
    assert_eq!(all.chain.len(), 6);
    assert_eq!(diff(&all.chain[0], &x_t)?, 0.0, "K = T: the chain starts at the initial noise");
    let eval = |seed: u64| m.sample(&s, &x_t, DdpmNoise::Eval, &mut rand::rngs::StdRng::seed_from_u64(seed)).map(|o| o.actions);
    assert_eq!(diff(&eval(10)?, &eval(10)?)?, 0.0);
    assert!(diff(&eval(10)?, &eval(11)?)? > 0.0);
    // The transition likelihood is a Gaussian of std max(posterior std, 0.1): at its own mean, −ln σ − ½ ln 2π.
    let k = 1;
    let mean = m.schedule.ddpm_mean(k, &out.chain[0], &m.eps(&s, &out.chain[0], k)?, Some(1.0))?;
    let lp = m.transition_log_prob(&s, &out.chain[0], &mean, k, 0.1)?;
    let want = -(m.schedule.posterior_std(k).max(0.1)).ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
    assert!(lp.flatten_all()?.to_vec1::<f32>()?.iter().all(|&v| (v as f64 - want).abs() < 1e-5), "{want}");
    Ok(())
}

/// DDIM as the evaluation option (`diffusion.eval_ddim_steps`): through the model interface's evaluation sampler
/// it is exactly the schedule's η = 0 steps on DPPO's grid with ε from the frozen copy at k ≥ K and from θ below
/// (built by hand here; equal to the bit, the same ops), deterministic whatever the draws, and a different
/// sampler from the DDPM evaluation. Out-of-range step counts name the key.
#[test]
fn ddim_evaluation_is_the_schedules_deterministic_chain() -> R<()> {
    use robofft_model::flow::Sampler;
    use robofft_rl::flow_policy::{Conditioning, FlowPolicy};
    let mut cfg = tiny(8, 4);
    cfg.diffusion.eval_ddim_steps = Some(4);
    let (ft, base) = (cfg.network.random_params(1, &dev())?, cfg.network.random_params(2, &dev())?);
    let m = DiffusionMlpPolicy::new(&cfg, &with_base(&ft, &base), &dev())?;
    let (s, x_t) = (states(3, 4)?, gaussian(&mut rand::rngs::StdRng::seed_from_u64(5), &[3, 3, 2], &dev())?);
    let c = Conditioning::new(s.clone(), 3);
    let sample = |seed: u64| FlowPolicy::sample(&m, &c, &s, &x_t, Sampler::Ode { steps: 10 }, &mut rand::rngs::StdRng::seed_from_u64(seed));
    let (a, b) = (sample(0)?, sample(1)?);
    let grid = m.schedule.ddim_grid(4)?;
    assert_eq!(grid, vec![6, 4, 2, 0]);
    let (net_ft, net_base) = (
        robofft_rl::policies::flow_mlp::FlowMlpPolicy::new(&cfg.network, &ft, &dev())?,
        robofft_rl::policies::flow_mlp::FlowMlpPolicy::new(&cfg.network, &base, &dev())?,
    );
    let mut x = x_t.clone();
    for (i, &k) in grid.iter().enumerate() {
        let net = if k >= 4 { &net_base } else { &net_ft };
        let eps = net.network(&s, &x, &[k as f32; 3])?.0;
        x = m.schedule.ddim_step(&grid, i, &x, &eps, Some(1.0))?;
    }
    let diff = |a: &Tensor, b: &Tensor| -> R<f32> { Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?) };
    assert_eq!(diff(&a, &x)?, 0.0, "DDIM through the interface = the schedule's steps by hand");
    assert_eq!(diff(&a, &b)?, 0.0, "η = 0: no draw enters");
    let ddpm = DiffusionMlpPolicy::new(&tiny(8, 4), &with_base(&ft, &base), &dev())?;
    assert!(diff(&FlowPolicy::sample(&ddpm, &c, &s, &x_t, Sampler::Ode { steps: 10 }, &mut rand::rngs::StdRng::seed_from_u64(0))?, &a)? > 1e-4);
    for n in [0, 9] {
        cfg.diffusion.eval_ddim_steps = Some(n);
        let e = DiffusionMlpPolicy::new(&cfg, &ft, &dev()).err().expect("refused").to_string();
        assert!(e.contains(&format!("diffusion.eval_ddim_steps = {n} is out of range")), "{e}");
    }
    Ok(())
}

#[test]
fn bad_settings_name_the_key() -> R<()> {
    let p = tiny(4, 4).network.random_params(0, &dev())?;
    for (cfg, key) in [(tiny(4, 5), "ft_denoising_steps = 5"), (tiny(4, 0), "ft_denoising_steps = 0"), (tiny(0, 0), "denoising_steps = 0")] {
        let e = DiffusionMlpPolicy::new(&cfg, &p, &dev()).err().expect("refused").to_string();
        assert!(e.contains(key), "{e}");
    }
    let m = DiffusionMlpPolicy::new(&tiny(4, 2), &with_base(&p, &p), &dev())?;
    let s = states(1, 0)?;
    let x = Tensor::zeros((1, 3, 2), DType::F32, &dev())?;
    assert!(m.dsm_error(&s, &x, &[4], &x).err().unwrap().to_string().contains("below denoising_steps = 4"));
    assert!(m.transition_log_prob(&s, &x, &x, 3, 0.1).is_err());
    // DPPO's Lift network: 16-wide time features, [512]×3 residual (one block), Mish; input 28 + 16 + 19.
    let count = |c: &DiffusionMlpConfig| -> R<usize> { Ok(c.network.random_params(0, &dev())?.tensors().values().map(|t| t.elem_count()).sum()) };
    assert_eq!(count(&DiffusionMlpConfig::dppo("lift", 19, 4, 7))?, (16 * 32 + 32 + 32 * 16 + 16) + (63 * 512 + 512) + 2 * (512 * 512 + 512) + (512 * 28 + 28));
    // Square's: 32-wide time features, [1024]×3, the state through Linear(23, 512) → Mish → Linear(512, 64), so the
    // input layer reads 28 + 32 + 64; Transport's has no encoder (input 112 + 32 + 59).
    let square = DiffusionMlpConfig::dppo("square", 23, 4, 7);
    let wide_common = (32 * 64 + 64 + 64 * 32 + 32) + 2 * (1024 * 1024 + 1024);
    assert_eq!(count(&square)?, wide_common + (23 * 512 + 512 + 512 * 64 + 64) + (124 * 1024 + 1024) + (1024 * 28 + 28));
    assert_eq!(count(&DiffusionMlpConfig::dppo("transport", 59, 8, 14))?, wide_common + (203 * 1024 + 1024) + (1024 * 112 + 112));
    Ok(())
}

/// RoboFFT-D's surrogate through the model interface (`FlowPolicy::flow_matching_error`, what `SurrogatePpo`
/// reads): row r's t picks index ⌊t·K⌋ and its error is weighted by Δλ̃_k / 2. Checked against the policy's own
/// `dsm_error` times the weights by hand, and its gradient (the surrogate loss L_θ of two chunks × N_mc 3, with
/// the frozen copy present) against finite differences at the DSM test's tolerance.
#[test]
fn robofft_d_surrogate_is_the_weighted_dsm_error_and_its_gradient_matches_finite_differences() -> R<()> {
    use robofft_rl::flow_policy::FlowPolicy;
    let cfg = tiny(6, 4);
    let base = cfg.network.random_params(8, &dev())?;
    let mut params = with_base(&cfg.network.random_params(9, &dev())?, &base);
    let vars = params.make_trainable(|n| !n.starts_with(BASE_PREFIX))?;
    let s = states(2, 5)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let actions = gaussian(&mut rng, &[2, 3, 2], &dev())?.tanh()?;
    let noise = gaussian(&mut rng, &[6, 3, 2], &dev())?;
    let t = [0.05f32, 0.3, 0.55, 0.8, 0.99, 0.26];
    let m = DiffusionMlpPolicy::new(&cfg, &params, &dev())?;
    let ks: Vec<usize> = t.iter().map(|&t| m.surrogate_index(t)).collect();
    assert_eq!(ks, [0, 1, 2, 3, 3, 1], "⌊t·K⌋ on the finetuning grid");
    let w = cfg.diffusion.surrogate_weights(&m.schedule)?;
    assert_eq!(m.surrogate_weights(), w.as_slice());
    let obs = Observation { state: s.clone(), ..empty_observation(2)? };
    let c = m.condition(&obs)?;
    let got = m.flow_matching_error(&c, &s, &actions, &t, &noise)?;
    let a0 = robofft_model::pi0::repeat_rows(&actions, 3)?;
    let s3 = robofft_model::pi0::repeat_rows(&s, 3)?;
    let raw = m.dsm_error(&s3, &a0, &ks, &noise)?;
    let wt = Tensor::from_vec(ks.iter().map(|&k| w[k] as f32).collect::<Vec<f32>>(), (6, 1, 1), &dev())?;
    let want = raw.broadcast_mul(&wt)?;
    let err = (got - want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert!(err < 1e-6, "{err}");
    let loss = |p: &Params| -> R<Tensor> {
        let m = DiffusionMlpPolicy::new(&cfg, p, &dev())?;
        let c = m.condition(&obs)?;
        Ok(m.flow_matching_error(&c, &s, &actions, &t, &noise)?.sum_all()?)
    };
    let checked = check_gradients(&vars, &params, &loss, 1e-2, 2e-2, 1e-1)?;
    assert_eq!(checked, 3 * 2 * (2 + 1 + 2 + 1));
    Ok(())
}

/// DPPO's likelihoods of a whole chain in one pass (`DenoisingChain::chain_log_prob`) are the per-transition ones
/// (`transition_log_prob`, each at its own index K−1−i) to f32 rounding (1e-5 on values of order 1).
#[test]
fn the_batched_chain_likelihood_is_the_per_transition_one() -> R<()> {
    use robofft_rl::flow_policy::FlowPolicy;
    let cfg = tiny(6, 3);
    let p = cfg.network.random_params(4, &dev())?;
    let m = DiffusionMlpPolicy::new(&cfg, &with_base(&p, &cfg.network.random_params(5, &dev())?), &dev())?;
    let s = states(3, 2)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(4);
    let x_t = gaussian(&mut rng, &[3, 3, 2], &dev())?;
    let chain_of = m.denoising_chain().expect("a diffusion policy has a chain");
    assert_eq!(chain_of.finetuned_steps(), 3);
    let obs = Observation { state: s.clone(), ..empty_observation(3)? };
    let c = m.condition(&obs)?;
    let (actions, chain) = chain_of.sample_chain(&c, &x_t, 0.1, &mut rng)?;
    assert_eq!(chain.len(), 4);
    let d = (&chain[3] - &actions)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert_eq!(d, 0.0);
    let all = chain_of.chain_log_prob(&c, &chain, 0.1)?;
    assert_eq!(all.dims(), &[3, 3, 3, 2]);
    for i in 0..3 {
        let one = m.transition_log_prob(&s, &chain[i], &chain[i + 1], 2 - i, 0.1)?;
        let err = (all.narrow(1, i, 1)?.squeeze(1)? - one)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(err < 1e-5, "transition {i}: {err}");
    }
    Ok(())
}

/// Finetuning adds the frozen copy (`PolicyArchitecture::prepare_finetuning`) and trains only the rest; a bundle
/// that has one keeps it; the flow MLP bundle gets none. DPPO's clips run from its base at the noisiest finetuned
/// step to the PPO clip at the last, along its exponential curve.
#[test]
fn finetuning_adds_a_frozen_copy_and_dppo_clips_interpolate() -> R<()> {
    use robofft_rl::config::TrainScope;
    use robofft_rl::flow_policy::PolicyArchitecture;
    let cfg = tiny(4, 2);
    let bundle = bundle_of(&cfg);
    let mut p = cfg.network.random_params(1, &dev())?;
    let n = p.tensors().len();
    bundle.prepare_finetuning(&mut p)?;
    assert_eq!(p.tensors().len(), 2 * n);
    for (name, t) in p.tensors().clone() {
        if let Some(orig) = name.strip_prefix(BASE_PREFIX) {
            let d = (&t - &p.tensors()[orig])?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert_eq!(d, 0.0, "{name} starts as the pretrained network");
            assert!(!bundle.trains(TrainScope::Full, &name), "{name} is frozen");
        } else {
            assert!(bundle.trains(TrainScope::Full, &name), "{name} trains");
        }
    }
    bundle.prepare_finetuning(&mut p)?;
    assert_eq!(p.tensors().len(), 2 * n, "an existing copy is kept");
    let flow = robofft_model::flow_mlp::BundleConfig { kind: robofft_model::flow_mlp::BUNDLE_TYPE.into(), diffusion: None, ..bundle.clone() };
    let mut q = cfg.network.random_params(1, &dev())?;
    flow.prepare_finetuning(&mut q)?;
    assert_eq!(q.tensors().len(), n);
    let c = robofft_rl::algorithms::dppo::transition_clips(10, 1e-3, 0.01, 3.0);
    assert!((c[0] - 1e-3).abs() < 1e-15 && (c[9] - 0.01).abs() < 1e-15);
    // τ = 1/2 by hand: 1e-3 + 9e-3·(e^1.5 − 1)/(e^3 − 1).
    let mid = robofft_rl::algorithms::dppo::transition_clips(3, 1e-3, 0.01, 3.0)[1];
    assert!((mid - (1e-3 + 9e-3 * (1.5f64.exp() - 1.0) / (3f64.exp() - 1.0))).abs() < 1e-15);
    assert!(c.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(robofft_rl::algorithms::dppo::transition_clips(1, 1e-3, 0.01, 3.0), vec![0.01]);
    Ok(())
}

/// RoboFFT-D's best-evaluation anchor in the trainer: the pretrained policy at first, refreshed to θ by an
/// evaluation no worse than the best (ties included), kept by a worse one, and carried exactly through a
/// training state's save and load.
#[test]
fn the_anchor_follows_the_best_evaluation_and_survives_a_resume() -> R<()> {
    use robofft_rl::trainer::Trainer;
    let cfg = tiny(4, 2);
    let bundle = bundle_of(&cfg);
    let mut rl = robofft_rl::RlConfig::robomimic_robofft_d();
    rl.rollout.replan_steps = 3;
    rl.surrogate.anchor_weight = 0.05;
    let params = cfg.network.random_params(2, &dev())?;
    let mut tr = Trainer::new(rl.clone().checked()?, &bundle, params.clone(), &dev())?;
    let anchor_of = |tr: &Trainer, name: &str| -> R<Vec<f32>> { Ok(tr.anchor.as_ref().unwrap().params.tensors()[name].flatten_all()?.to_vec1::<f32>()?) };
    let (name, var) = tr.actor_vars[0].clone();
    let start = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
    assert_eq!(anchor_of(&tr, &name)?, start, "the anchor starts at the pretrained policy");
    assert_eq!(tr.record_evaluation(0.5)?, Some(true));
    var.set(&(var.as_tensor() + 1.0)?)?;
    assert_eq!(tr.record_evaluation(0.4)?, Some(false));
    assert_eq!(anchor_of(&tr, &name)?, start, "a worse evaluation keeps the anchor");
    assert_eq!(tr.record_evaluation(0.5)?, Some(true), "a tie refreshes it");
    let moved = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
    assert_eq!(anchor_of(&tr, &name)?, moved);
    var.set(&(var.as_tensor() + 1.0)?)?;
    let root = robofft_policy::scratch::temp_dir("test-anchor")?;
    let dir = root.join("state");
    tr.save_training_state(&dir, 0)?;
    let mut back = Trainer::new(rl.checked()?, &bundle, params, &dev())?;
    back.load_training_state(&dir, &dev())?;
    assert_eq!(anchor_of(&back, &name)?, moved, "the anchor's weights come back");
    assert_eq!(back.anchor.as_ref().unwrap().best, 0.5);
    assert_eq!(back.record_evaluation(0.45)?, Some(false), "and so does its best");
    std::fs::remove_dir_all(&root)?;

    // The anchor term: λ_anchor times θ's surrogate loss on the anchor's samples, beside the clipped objective, with
    // a gradient to θ. The same micro-batch and draws without it give the clipped objective alone.
    use robofft_rl::algorithm::{objective, MicroBatch, Models};
    let m = back.model.as_ref();
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let obs = Observation { state: states(4, 8)?, ..empty_observation(4)? };
    let mb = MicroBatch {
        actions: gaussian(&mut rng, &[4, 3, 2], &dev())?.tanh()?,
        advantages: gaussian(&mut rng, &[4], &dev())?,
        records: vec![Default::default(); 4],
        env_dims: 2,
        samples: (0..4).collect(),
        obs,
    };
    let mut rl = robofft_rl::RlConfig::robomimic_robofft_d();
    rl.rollout.replan_steps = 3;
    /// (loss, extra metrics, whether θ's first tensor got a gradient).
    type Outcome = (f64, Vec<(String, f64)>, bool);
    let loss_with = |weight: f64| -> R<Outcome> {
        let mut c = rl.clone();
        c.surrogate.anchor_weight = weight;
        let models = Models {
            theta: m,
            old: back.reference.as_ref(),
            reference: back.reference.as_ref(),
            noise_head: None,
            anchor: back.anchor.as_ref().map(|a| a.model.as_ref()),
            theta_is_old: false,
            prefix_trains: true,
        };
        let cache = models.theta_cache(&mb.obs)?;
        let obj = objective(c.algorithm);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let mut state = obj.begin_update(&c, 4, &mut rng)?;
        let pl = obj.policy_loss(&c, &models, &cache, &mb, &mut state, &mut rng)?;
        let grads = pl.loss.backward()?;
        Ok((pl.loss.to_scalar::<f32>()? as f64, pl.extra, grads.get(&back.actor_vars[0].1).is_some()))
    };
    let (plain, extra, _) = loss_with(0.0)?;
    assert!(!extra.iter().any(|(k, _)| k == "train/actor/anchor_loss"));
    let (with, extra, has_grad) = loss_with(0.05)?;
    let l_anchor = extra.iter().find(|(k, _)| k == "train/actor/anchor_loss").map(|(_, v)| *v).expect("the anchor term is reported");
    assert!(l_anchor > 0.0 && has_grad);
    assert!((with - (plain + 0.05 * l_anchor)).abs() < 1e-5 * (1.0 + with.abs()), "{with} vs {plain} + 0.05·{l_anchor}");
    Ok(())
}
