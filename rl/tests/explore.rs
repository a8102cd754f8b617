use candle_core::Device;
use robofft_rl::builtin::*;
use robofft_rl::pretrain::PretrainConfig;
use robofft_rl::config::*;
use robofft_rl::RlConfig;
use robofft_model::{Pi0, Pi0Config, Params};
use robofft_model::weights::{self, Layout};

#[test]
fn explore_bc() {
    let dev = Device::Cpu;
    let cfg = Pi0Config::tiny();
    let steps: usize = std::env::var("BC_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(800);
    let bs: usize = std::env::var("BC_BS").ok().and_then(|s| s.parse().ok()).unwrap_or(64);
    let lr: f64 = std::env::var("BC_LR").ok().and_then(|s| s.parse().ok()).unwrap_or(1e-3);
    let t0 = std::time::Instant::now();
    let pw: f64 = std::env::var("PWRONG").ok().and_then(|s| s.parse().ok()).unwrap_or(0.4);
    let pre = pretrain_builtin(&cfg, &robofft_rl::arena::Demonstrator { p_wrong: pw, ..Default::default() }, 300, &PretrainConfig { steps, batch_size: bs, lr, ..Default::default() }, &dev).unwrap();
    println!("pretrain {:.1}s, loss first {:.3} last {:.3}", t0.elapsed().as_secs_f64(), pre.bc_curve[0], pre.bc_curve.iter().rev().take(50).sum::<f32>() / 50.0);
    let m = Pi0::new(&cfg, &pre.params, &dev).unwrap();
    let t1 = std::time::Instant::now();
    for k in [4, 10] {
        let sr = eval_success(&m, &pre.io, 200, k, 5, 50, 0).unwrap();
        println!("BC success K={k} {sr:.3} (eval {:.1}s)", t1.elapsed().as_secs_f64());
    }
    weights::save(pre.params.tensors(), std::path::Path::new("/tmp/bc.safetensors"), Layout::OpenpiConverted, candle_core::DType::F32).unwrap();
    pre.io.norm.to_openpi_json(std::path::Path::new("/tmp/bc_norm.json")).unwrap();
}

#[test]
fn explore_rl() {
    let dev = Device::Cpu;
    let cfg = Pi0Config::tiny();
    let w = weights::load(std::path::Path::new("/tmp/bc.safetensors"), &cfg, &dev).unwrap();
    let norm = robofft_model::norm_stats::NormStats::from_openpi_json(std::path::Path::new("/tmp/bc_norm.json")).unwrap();
    let pre = Pretrained { model_cfg: cfg.clone(), params: Params::new(w.tensors), io: tiny_io(&cfg, norm).unwrap(), bc_curve: vec![] };
    let algo = std::env::var("ALGO").unwrap_or("robofft".into());
    let mut rl = RlConfig::preset(&algo).unwrap();
    let env_f = |k: &str, d: f64| std::env::var(k).ok().and_then(|s| s.parse().ok()).unwrap_or(d);
    rl.iterations = env_f("ITERS", 20.0) as usize;
    rl.num_envs = 32;
    rl.episodes_per_env = env_f("EPE", 2.0) as usize;
    rl.minibatch_size = env_f("MB", 64.0) as usize;
    rl.micro_batch_size = rl.minibatch_size;
    rl.actor_lr = env_f("LR", 1e-4);
    rl.value_lr = 1e-3;
    rl.critic_hidden = vec![64, 64];
    rl.update_epochs = env_f("EPOCHS", 4.0) as usize;
    rl.alpha_ratio = env_f("ALPHA", 1.0);
    rl.kl_beta = env_f("KL", rl.kl_beta);
    rl.n_mc = env_f("NMC", 8.0) as usize;
    rl.gamma = 0.99;
    if let Ok(eta) = std::env::var("ETA") { rl.rollout_sampler = RolloutSampler::Sde { eta: eta.parse().unwrap() }; rl.denoise_steps = 10; }
    let m0 = Pi0::new(&cfg, &pre.params, &dev).unwrap();
    println!("start eval {:.3}", eval_success(&m0, &pre.io, 200, rl.denoise_steps, 5, 50, 0).unwrap());
    let t0 = std::time::Instant::now();
    let tr = finetune_builtin(&pre, rl.clone(), &dev, |tr, m| {
        let g = |k: &str| m.get(k).copied().unwrap_or(f64::NAN);
        let extra = if tr.iteration % 5 == 0 { format!(" eval {:.3}", eval_success(&tr.model, &pre.io, 200, tr.cfg.denoise_steps, 5, 50, 0).unwrap()) } else { String::new() };
        println!("it {} succ {:.3} len {:.1} ratio {:.3} [{:.3},{:.3}] clip {:.3} kl_ref {:.4} akl {:.4} vloss {:.4} ev {:.2} gn {:.3} t {:.1}/{:.1}{extra}",
            tr.iteration, g("env/success_once"), g("env/episode_len"), g("train/actor/ratio"), g("train/actor/ratio_min"), g("train/actor/ratio_max"), g("train/actor/clip_fraction"), g("train/actor/kl_ref"), g("train/actor/approx_kl"), g("train/critic/value_loss"), g("train/critic/explained_variance"), g("train/actor/grad_norm"), g("time/rollout_s"), g("time/update_s"));
    }).unwrap();
    println!("total {:.1}s final eval {:.3}", t0.elapsed().as_secs_f64(), eval_success(&tr.model, &pre.io, 400, rl.denoise_steps, 5, 50, 1).unwrap());
}
