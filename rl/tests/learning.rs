//! Proof that the method learns, on the built-in arena, judged by the deterministic (ODE) policy's success on
//! held-out episodes (figures asserted, never timings; printed for the record):
//! - from a 3 000-step behaviour-cloned start (~30 %), RoboFFT (two seeds) and π_RL Flow-SDE improve it;
//! - from the SFT checkpoint `checkpoints/arena_sft` (24 000 BC steps, ~83 %; the command is in its README),
//!   RoboFFT (two seeds) reaches ≥ 90 %.

use candle_core::Device;
use robofft_model::{Pi0, Pi0Config};
use robofft_rl::arena::Demonstrator;
use robofft_rl::builtin::{eval_success, finetune_builtin, pretrain_builtin, Pretrained};
use robofft_rl::pretrain::PretrainConfig;
use robofft_rl::RlConfig;
use std::path::Path;

const EVAL_EPISODES: usize = 300;

/// Finetunes `pre` with `rl` (seed `seed`) and returns the held-out ODE success.
fn run(pre: &Pretrained, mut rl: RlConfig, seed: u64, dev: &Device) -> f64 {
    rl.seed = seed;
    let t = std::time::Instant::now();
    let trainer = finetune_builtin(pre, rl.clone(), dev, |tr, m| {
        if tr.iteration % 10 == 0 {
            println!("  {:?} seed {seed} it {:>3}: rollout success {:.2}", rl.algorithm, tr.iteration, m["env/success_once"]);
        }
    })
    .unwrap();
    let sr = eval_success(&trainer.model, &pre.io, EVAL_EPISODES, rl.denoise_steps, rl.replan_steps, 50, 0).unwrap();
    println!("{:?} seed {seed}: {:.1}% after {} iterations ({:.0}s)", rl.algorithm, sr * 100.0, rl.iterations, t.elapsed().as_secs_f64());
    sr
}

#[test]
fn robofft_and_flow_sde_improve_a_bc_policy_on_the_builtin_task() {
    let dev = Device::Cpu;
    let cfg = Pi0Config::tiny();
    let t0 = std::time::Instant::now();
    let pre = pretrain_builtin(&cfg, &Demonstrator::default(), 300, &PretrainConfig::default(), &dev).unwrap();
    let k = RlConfig::arena_robofft().denoise_steps;
    let bc_model = Pi0::new(&cfg, &pre.params, &dev).unwrap();
    let bc = eval_success(&bc_model, &pre.io, EVAL_EPISODES, k, 5, 50, 0).unwrap();
    println!("BC start: {:.1}% ODE success on {EVAL_EPISODES} held-out episodes (pretrain {:.0}s, loss {:.3} → {:.3})", bc * 100.0, t0.elapsed().as_secs_f64(), pre.bc_curve[0], pre.bc_curve.last().unwrap());
    assert!((0.15..=0.65).contains(&bc), "the BC start should succeed sometimes, not always: {bc}");

    let robofft: Vec<f64> = [0, 1].iter().map(|&s| run(&pre, RlConfig::arena_robofft(), s, &dev)).collect();
    let flow_sde = run(&pre, RlConfig::arena_flow_sde(), 0, &dev);
    let mean = robofft.iter().sum::<f64>() / robofft.len() as f64;
    println!("RoboFFT mean {:.1}% (seeds {:?}), π_RL Flow-SDE {:.1}%, BC {:.1}%", mean * 100.0, robofft, flow_sde * 100.0, bc * 100.0);
    // Paired evaluation (the same held-out episodes before and after): the standard error of a difference
    // is about 3 points here, so these margins are several standard errors.
    for (s, r) in robofft.iter().enumerate() {
        assert!(*r >= bc + 0.05, "RoboFFT seed {s} did not improve clearly: {bc} → {r}");
    }
    assert!(mean >= bc + 0.07, "RoboFFT mean improvement too small: {bc} → {mean}");
    assert!(flow_sde >= bc + 0.03, "π_RL Flow-SDE did not improve: {bc} → {flow_sde}");
}

const SFT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/arena_sft");

#[test]
fn robofft_reaches_90_percent_from_an_sft_start() {
    let dev = Device::Cpu;
    let pre = Pretrained::from_checkpoint(Path::new(SFT), &dev).unwrap();
    let k = RlConfig::arena_robofft().denoise_steps;
    let bc_model = Pi0::new(&pre.model_cfg, &pre.params, &dev).unwrap();
    let bc = eval_success(&bc_model, &pre.io, EVAL_EPISODES, k, 5, 50, 0).unwrap();
    println!("SFT start: {:.1}% ODE success on {EVAL_EPISODES} held-out episodes", bc * 100.0);
    assert!((0.7..=0.88).contains(&bc), "the SFT checkpoint should be as recorded in its README (82 %): {bc}");

    let rl = RlConfig { iterations: 40, ..RlConfig::arena_robofft() };
    let robofft: Vec<f64> = [0, 1].iter().map(|&s| run(&pre, rl.clone(), s, &dev)).collect();
    let mean = robofft.iter().sum::<f64>() / robofft.len() as f64;
    println!("RoboFFT mean {:.1}% (seeds {:?}), SFT {:.1}%", mean * 100.0, robofft, bc * 100.0);
    for (s, r) in robofft.iter().enumerate() {
        assert!(*r >= bc + 0.04, "RoboFFT seed {s} did not improve: {bc} → {r}");
    }
    assert!(mean >= 0.90, "RoboFFT mean {mean} below 90 %");
}
