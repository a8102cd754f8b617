//! DPPO's diffusion MLP policy (`policies/diffusion_mlp.rs`): gradients of the denoising score-matching error
//! against finite differences, only the finetuned steps trained, the chain DPPO's PPO reads, bad settings.

use super::common::*;
use robofft_rl::policies::diffusion_mlp::{DdpmNoise, DiffusionMlpConfig, DiffusionMlpPolicy};
use robofft_rl::policies::flow_mlp::{Activation, FlowMlpConfig};

fn tiny(t: usize, k: usize) -> DiffusionMlpConfig {
    let network = FlowMlpConfig { obs_dim: 5, action_horizon: 3, action_dim: 2, time_dim: 8, width: 16, blocks: 1, activation: Activation::Mish };
    DiffusionMlpConfig { network, denoising_steps: t, ft_denoising_steps: k }
}

fn states(b: usize, seed: u64) -> R<Tensor> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    Ok(gaussian(&mut rng, &[b, 5], &dev())?.tanh()?)
}

/// d(Σ w ⊙ DSM error)/dθ by backprop against central differences (ε = 1e-2 in f32; tolerance 2 % of the larger
/// magnitude floored at 0.1, the flow MLP test's: f32 rounding of a loss of order 10 over a step of 1e-2), three
/// elements of every weight and bias: both time-embedding layers, the input layer, the residual block, the
/// read-out. Rows at different denoising indices, so the per-row forward coefficients are in the graph.
#[test]
fn dsm_error_gradient_matches_finite_differences() -> R<()> {
    let cfg = tiny(6, 6);
    let mut params = cfg.network.random_params(5, &dev())?;
    let vars = params.make_trainable(|_| true)?;
    let s = states(4, 4)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(6);
    let actions = gaussian(&mut rng, &[4, 3, 2], &dev())?.tanh()?;
    let eps = gaussian(&mut rng, &[4, 3, 2], &dev())?;
    let w = gaussian(&mut rng, &[3, 2], &dev())?;
    let loss = |p: &Params| -> R<Tensor> {
        let m = DiffusionMlpPolicy::new(&cfg, p, p, &dev())?;
        Ok(m.dsm_error(&s, &actions, &[0, 2, 3, 5], &eps)?.broadcast_mul(&w)?.sum_all()?)
    };
    let checked = check_gradients(&vars, &params, &loss, 1e-2, 2e-2, 1e-1)?;
    assert_eq!(checked, 3 * 2 * (2 + 1 + 2 + 1), "every layer's weight and bias checked");
    Ok(())
}

/// Only the last K steps train: through a whole sampling chain (T = 4, K = 2) and through the transition
/// log-likelihood, gradients reach every finetuned tensor and none of the frozen network's — even with the
/// frozen tensors made `Var`s.
#[test]
fn the_frozen_early_steps_receive_no_gradient() -> R<()> {
    let cfg = tiny(4, 2);
    let mut ft = cfg.network.random_params(1, &dev())?;
    let mut base = cfg.network.random_params(2, &dev())?;
    let ft_vars = ft.make_trainable(|_| true)?;
    let base_vars = base.make_trainable(|_| true)?;
    let m = DiffusionMlpPolicy::new(&cfg, &ft, &base, &dev())?;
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
    let m = DiffusionMlpPolicy::new(&cfg, &p, &p, &dev())?;
    let s = states(2, 1)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    let x_t = gaussian(&mut rng, &[2, 3, 2], &dev())?;
    let out = m.sample(&s, &x_t, DdpmNoise::Rollout { floor: 0.1 }, &mut rng)?;
    assert_eq!(out.chain.len(), 3);
    let diff = |a: &Tensor, b: &Tensor| -> R<f32> { Ok((a - b)?.abs()?.max_keepdim(0)?.flatten_all()?.max(0)?.to_scalar::<f32>()?) };
    assert_eq!(diff(&out.chain[2], &out.actions)?, 0.0);
    let all = DiffusionMlpPolicy::new(&tiny(5, 5), &p, &p, &dev())?.sample(&s, &x_t, DdpmNoise::Eval, &mut rng)?;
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

#[test]
fn bad_settings_name_the_key() -> R<()> {
    let p = tiny(4, 4).network.random_params(0, &dev())?;
    for (cfg, key) in [(tiny(4, 5), "ft_denoising_steps = 5"), (tiny(4, 0), "ft_denoising_steps = 0"), (tiny(0, 0), "denoising_steps = 0")] {
        let e = DiffusionMlpPolicy::new(&cfg, &p, &p, &dev()).err().expect("refused").to_string();
        assert!(e.contains(key), "{e}");
    }
    let m = DiffusionMlpPolicy::new(&tiny(4, 2), &p, &p, &dev())?;
    let s = states(1, 0)?;
    let x = Tensor::zeros((1, 3, 2), DType::F32, &dev())?;
    assert!(m.dsm_error(&s, &x, &[2], &x).err().unwrap().to_string().contains("finetuned steps"));
    assert!(m.transition_log_prob(&s, &x, &x, 3, 0.1).is_err());
    // DPPO's Lift network: 16-wide time features, [512]×3 residual (one block), Mish; input 28 + 16 + 19.
    let c = DiffusionMlpConfig::dppo(19, 4, 7, false);
    let total: usize = c.network.random_params(0, &dev())?.tensors().values().map(|t| t.elem_count()).sum();
    assert_eq!(total, (16 * 32 + 32 + 32 * 16 + 16) + (63 * 512 + 512) + 2 * (512 * 512 + 512) + (512 * 28 + 28));
    Ok(())
}
